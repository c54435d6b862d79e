"""The wire contract: messages round-trip, bad payloads are refused, exports are current."""

import json

import msgspec
import pytest
from taskpref.schemas import jsonschema as export_schemas
from taskpref.schemas import keys
from taskpref.schemas.messages import (
    ALL_MESSAGES,
    ActionObserved,
    AnswerGiven,
    NoQuestion,
    QuestionAsked,
    encode,
    now_ns,
)


def _action(**over):
    fields = dict(session="s1", seq=0, stamp_ns=now_ns(), demo=0, step=0, action="bread")
    return ActionObserved(**(fields | over))


def test_every_message_type_has_a_channel_and_a_unique_tag():
    tags = [t.__struct_config__.tag for t in ALL_MESSAGES]
    assert len(set(tags)) == len(tags)
    on_channels = {t for types in keys.MESSAGES_BY_CHANNEL.values() for t in types}
    assert on_channels == set(ALL_MESSAGES)


def test_round_trip_through_the_channel_decoder():
    m = _action()
    assert keys.decoder_for("action").decode(encode(m)) == m
    q = NoQuestion(session="s1", seq=3, stamp_ns=1, demo=0, step=2, reason="threshold",
                   line="This passage is clear, please continue.")
    assert keys.decoder_for("question").decode(encode(q)) == q


@pytest.mark.parametrize(
    ("channel", "payload", "where"),
    [
        ("action", b"\x00\xffgarbage", "malformed"),
        ("action", encode(AnswerGiven(session="s", seq=0, stamp_ns=1, question_id="q0",
                                      answer="yes")), "$.type"),
        ("action", encode(_action()).replace(b'"seq":0', b'"seq":-4'), "$.seq"),
        ("action", encode(_action()).replace(b'"action":"bread"', b'"action":""'), "$.action"),
        ("answer", b'{"type":"answer_given","session":"s","seq":0,"stamp_ns":1}', "question_id"),
    ],
)
def test_bad_payloads_are_refused_naming_the_field(channel, payload, where):
    with pytest.raises((msgspec.ValidationError, msgspec.DecodeError)) as info:
        keys.decoder_for(channel).decode(payload)
    assert where in str(info.value)


def test_unknown_fields_from_newer_writers_are_ignored():
    data = json.loads(encode(_action()))
    data["confidence"] = 0.9
    assert keys.decoder_for("action").decode(json.dumps(data)) == _action(
        stamp_ns=data["stamp_ns"])


def test_question_asked_defaults_keep_old_payloads_decodable():
    minimal = {"type": "question_asked", "session": "s", "seq": 0, "stamp_ns": 1,
               "question_id": "q0", "demo": 0, "step": 1, "kind": "FFQ",
               "text": "After adding ham, do you always add cheese?",
               "options": [{"answer": "yes", "text": "Yes"}]}
    q = keys.decoder_for("question").decode(json.dumps(minimal))
    assert isinstance(q, QuestionAsked) and q.pool == [] and q.tau is None


def test_keys_and_names():
    k = keys.SessionKeys("nemo", "study-3")
    assert k.action == "taskpref/nemo/study-3/action"
    assert keys.parse_channel_key(k.model) == ("nemo", "study-3", "model")
    assert keys.channel_key("nemo", "*", "answer") == "taskpref/nemo/*/answer"
    assert keys.alive_key("nemo", "learner") == "taskpref/nemo/alive/learner"
    for bad in ("", "a/b", "x*", "..", "with space"):
        with pytest.raises(ValueError, match="name"):
            keys.check_name("session", bad)
    with pytest.raises(ValueError, match="not a taskpref channel key"):
        keys.parse_channel_key("taskpref/nemo/s1/nonsense")


def test_exported_json_schemas_are_current():
    stale = export_schemas.stale_files()
    assert not stale, f"run `taskpref schemas`: stale {stale}"


def test_every_schema_root_is_an_object():
    for name, text in export_schemas.expected_files().items():
        schema = json.loads(text)
        assert schema["type"] == "object", name
        assert schema["$schema"].startswith("https://json-schema.org/"), name


def test_schema_export_check_fails_on_a_stale_directory(tmp_path, capsys):
    from taskpref.tools.cli import main

    assert main(["schemas", "--out", str(tmp_path)]) == 0
    assert main(["schemas", "--check", "--out", str(tmp_path)]) == 0
    (tmp_path / "action_observed.schema.json").write_text("{}\n")
    assert main(["schemas", "--check", "--out", str(tmp_path)]) == 1
    assert "action_observed.schema.json" in capsys.readouterr().out
