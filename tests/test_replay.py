"""`taskpref replay`: reading recordings, renaming, pacing, relearning, republishing on Zenoh.

One `taskpref demo` (real processes, recorder included) makes the recording the tests share.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from helpers import free_endpoint
from mcap.reader import make_reader
from mcap.writer import Writer
from system_support import (
    STARTUP_S,
    USER_PATH,
    Collector,
    Proc,
    System,
    in_process_session,
)
from taskpref.schemas import keys
from taskpref.schemas.messages import ActionObserved, ModelUpdated, QuestionAsked, encode
from taskpref.services.kit.versions import machine, software_versions
from taskpref.tools.cli import main as cli
from taskpref.tools.recordings.recording import RecordedMessage, RecordingError, open_recording
from taskpref.tools.recordings.relearn import (
    TOLERANCE,
    cause_of_difference,
    group_sessions,
    relearn_session,
)
from taskpref.tools.recordings.replay import Renaming, replay

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "replayer"
SESSION = "recorded"
SEED = 6
DEMOS = 3


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A `taskpref demo` recording: strategy T, exact engine, 3 demonstrations."""
    d = tmp_path_factory.mktemp("demo")
    out = d / "demo.mcap"
    proc = Proc("demo", ["demo", "--endpoint", free_endpoint(), "--robot", ROBOT,
                         "--session", SESSION, "--demos", str(DEMOS), "--seed", str(SEED),
                         "--record", str(out), "--snapshot-dir", str(d / "snapshots"),
                         "--user", str(USER_PATH), "--dashboard", "none"],
                d / "demo.log")
    try:
        assert proc.wait(120) == 0, proc.tail()
    finally:
        proc.stop()
    return out


def messages_of(path: Path) -> list[RecordedMessage]:
    with open_recording(path) as rec:
        return list(rec.messages())


def copy_mcap(src: Path, dst: Path, edit) -> None:
    """dst: src's schemas, channels and messages; edit(topic, data) -> the payloads to write
    in its place (none: dropped, two: repeated)."""
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start()
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding,
                                                            schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id])
            for data in edit(channel.topic, message.data):
                writer.add_message(channels[channel.id], message.log_time, data,
                                   message.publish_time, message.sequence)
        writer.finish()


# -- reading -------------------------------------------------------------------------------


def test_a_recording_is_read_with_its_sessions_and_in_log_time_order(recording):
    with open_recording(recording) as rec:
        assert set(rec.sessions) == {SESSION} and rec.robots == {ROBOT}
        assert rec.metadata["taskpref"]["robot"] == ROBOT
        messages = list(rec.messages())
        assert len(messages) == rec.message_count > 0
        assert {m.channel for m in messages} >= {"config", "demo", "action", "model", "question"}
        times = [m.log_time_ns for m in messages]
        assert times == sorted(times)
        only = list(rec.messages({"action"}))
        assert only and {m.channel for m in only} == {"action"}
        assert rec.count() == len(messages) and rec.count({"action"}) == len(only)
        assert [m.sequence for m in only] == list(range(len(only)))


def test_files_that_are_no_usable_recording_are_refused_saying_why(tmp_path, recording):
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[: recording.stat().st_size // 2])
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/camera/image", "json", w.register_schema("x", "jsonschema",
                                                                            b"{}"))
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    cases = {text: "not an MCAP file", empty: "not an MCAP file (empty",
             cut: "taskpref recover", other: "holds no taskpref channel"}
    for path, words in cases.items():
        with pytest.raises(RecordingError) as err, open_recording(path):
            pass
        assert str(path) in str(err.value) and words in str(err.value), err.value
    with pytest.raises(RecordingError, match="cannot open"), open_recording(tmp_path / "none"):
        pass


def test_the_command_reports_a_bad_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_text("not mcap")
    assert cli(["replay", str(bad), "--relearn"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an MCAP file" in err[0] and str(bad) in err[0]


# -- relearning ------------------------------------------------------------------------------


def test_relearn_reproduces_the_recorded_models_exactly(recording, tmp_path, capsys):
    report = tmp_path / "relearn.json"
    assert cli(["replay", str(recording), "--relearn", "--report", str(report)]) == 0
    out = capsys.readouterr().out
    assert f"session {SESSION}:" in out and "identical" in out
    data = json.loads(report.read_text())
    (session,) = data["sessions"]
    assert data["identical"] and session["identical"] and session["final_max_abs_diff"] == 0
    assert session["max_abs_diff"] == 0 and session["cause"] is None
    assert session["recorded"] == session["relearned"] > DEMOS
    assert session["config"]["seed"] == SEED and session["config"]["engine"] == "exact"
    # The recorded final model is also the in-process learner's for the same seed.
    models = [msgspec.json.decode(m.payload, type=ModelUpdated)
              for m in messages_of(recording) if m.channel == "model"]
    expected = in_process_session(SESSION, SEED, DEMOS)
    assert np.array_equal(np.array(models[-1].transition_alpha), expected["transition_alpha"])
    assert np.array_equal(np.array(models[-1].start_alpha), expected["start_alpha"])


def test_a_recording_made_before_publisher_streams_still_relearns(tmp_path, capsys):
    """tests/data/legacy-demo.mcap: `taskpref demo` of the release before messages carried
    their publisher's stream (no publisher, epoch or order; no TurnEnded). It was made on
    another machine, which it does not name: bit for bit on the kind of CPU that made it,
    within the tolerance on any other, the reason said (docs/numerics.md)."""
    legacy = Path(__file__).parent / "data" / "legacy-demo.mcap"
    messages = messages_of(legacy)
    assert messages and all(b'"order"' not in m.payload for m in messages)
    (session,) = group_sessions(messages)
    comparison = relearn_session(session, group_sessions(messages)[session])
    assert comparison.same and comparison.recorded == comparison.relearned > 0
    assert comparison.rejected == 0
    assert comparison.identical or (
        0 < comparison.max_rel_diff <= TOLERANCE
        and "does not name its machine" in comparison.cause), comparison.verdict
    assert cli(["replay", str(legacy), "--relearn"]) == 0
    assert comparison.verdict.split(" (")[0] in capsys.readouterr().out
    out = tmp_path / "legacy.rrd"
    assert cli(["replay", str(legacy), "--rrd", str(out)]) == 0 and out.stat().st_size > 0


def test_models_a_last_bit_apart_are_within_tolerance(recording, tmp_path, capsys):
    """Every recorded alpha one unit in the last place up, as another CPU's rounding leaves
    them: the same models, within the tolerance, exit 0; the machine and versions are this
    one's, so the cause named is the recording."""
    def up(alpha: list) -> list:
        return np.nextafter(np.array(alpha), np.inf).tolist()

    def nudge(topic: str, data: bytes) -> list[bytes]:
        if not topic.endswith("/model"):
            return [data]
        m = msgspec.json.decode(data, type=ModelUpdated)
        return [encode(msgspec.structs.replace(m, start_alpha=up(m.start_alpha),
                                               transition_alpha=up(m.transition_alpha)))]

    nudged = tmp_path / "nudged.mcap"
    copy_mcap(recording, nudged, nudge)
    report = tmp_path / "report.json"
    assert cli(["replay", str(nudged), "--relearn", "--report", str(report)]) == 0
    out = capsys.readouterr().out
    assert f"session {SESSION}:" in out and "within tolerance" in out, out
    (session,) = json.loads(report.read_text())["sessions"]
    assert session["same"] and not session["identical"]
    assert 0 < session["max_rel_diff"] < 1e-15 and session["max_abs_diff"] > 0
    assert "the learner's code or the recording changed" in session["cause"]


def test_the_models_do_not_depend_on_blas_kernels_or_numpys_simd_loops(recording, tmp_path):
    """Relearned with OpenBLAS held to its most generic kernels and numpy to its baseline
    loops, as on another CPU: the same bits (an answer's update uses neither; questions are
    chosen with BLAS's products, but a flip needs two scores within a rounding of the tie
    threshold; docs/numerics.md)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__

    generic = {"x86_64": "Prescott", "aarch64": "ARMV8"}.get(platform.machine())
    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(__cpu_dispatch__),
               **({"OPENBLAS_CORETYPE": generic} if generic else {}))
    report = tmp_path / "report.json"
    done = subprocess.run(
        [sys.executable, "-m", "taskpref.tools.cli", "replay", str(recording), "--relearn",
         "--quiet", "--report", str(report)], env=env, capture_output=True, text=True,
        timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    (session,) = json.loads(report.read_text())["sessions"]
    assert session["identical"], session["verdict"]


def test_the_cause_of_a_difference_is_named():
    here_versions, here = software_versions(), machine()
    older = here_versions | {"numpy": "1.26.4"}
    other_cpu = here | {"cpu": "Intel(R) Xeon(R) Gold 6248", "blas": "openblas 0.3.27 SkylakeX"}
    assert cause_of_difference(older, here) == (
        f"recorded with other library versions: numpy 1.26.4 (here {here_versions['numpy']})")
    cause = cause_of_difference(here_versions, other_cpu)
    assert cause.startswith("recorded on another machine: cpu Intel(R) Xeon(R) Gold 6248 (here")
    assert "blas openblas 0.3.27 SkylakeX (here" in cause and "numpy" not in cause
    assert "the recording changed" in cause_of_difference(here_versions, here)
    legacy = cause_of_difference({k: v for k, v in here_versions.items() if k != "numba"}, {})
    assert "does not name its machine" in legacy and legacy.endswith("not recorded: numba")


def test_relearn_finds_a_model_that_differs(recording, tmp_path, capsys):
    last_model_seq = max(m.sequence for m in messages_of(recording) if m.channel == "model")

    def tamper(topic: str, data: bytes) -> bytes:
        if topic.endswith("/model"):
            m = msgspec.json.decode(data, type=ModelUpdated)
            if m.seq == last_model_seq:
                rows = [list(r) for r in m.transition_alpha]
                rows[0][0] += 1.0
                return [encode(msgspec.structs.replace(m, transition_alpha=rows))]
        return [data]

    tampered = tmp_path / "tampered.mcap"
    copy_mcap(recording, tampered, tamper)
    assert cli(["replay", str(tampered), "--relearn"]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out and f"seq {last_model_seq}" in out and "alphas differ by up to 1" \
        in out


def test_a_session_whose_learner_chose_among_near_equal_questions_relearns_the_same(capsys):
    """docs/terminal-session.mcap, made on another CPU: its fifth question was one of three
    that score alike (after the bread: salami or lettuce, ham or salami, ...), apart by the
    fits' residuals that rounding reorders. Relearned here, the learner follows the recorded
    choice and the models are the recorded ones, within the tolerance (or identical)."""
    assert cli(["replay", str(ROOT / "docs" / "terminal-session.mcap"), "--relearn"]) == 0
    out = "".join(capsys.readouterr())
    assert "DIFFERENT" not in out and "1 of 1 session(s) reproduce" in out, out


def test_a_relearned_question_that_is_not_the_recorded_one_is_a_difference(recording, tmp_path,
                                                                           capsys):
    """The first recorded question replaced by one about another step (so out of the pool
    the learner chooses from): the relearned question is named as the difference, exit 1."""
    done = {"first": False}

    def tamper(topic: str, data: bytes) -> list[bytes]:
        if topic.endswith("/question") and not done["first"]:
            m = msgspec.json.decode(data, type=QuestionAsked)
            done["first"] = True
            return [encode(msgspec.structs.replace(
                m, kind="FFQ", pre="serve", post="ham", adverb="always", choices=[],
                text="a question not asked"))]
        return [data]

    tampered = tmp_path / "tampered.mcap"
    copy_mcap(recording, tampered, tamper)
    assert done["first"]
    assert cli(["replay", str(tampered), "--relearn"]) == 1
    out = capsys.readouterr().out
    assert "DIFFERENT" in out and "instead of 'a question not asked'" in out, out
    assert "too far apart for rounding" in out


def test_relearn_counts_a_republished_update_once(recording, tmp_path):
    # A learner restarted mid-turn publishes its outbox again: the same messages, same seq.
    doubled = tmp_path / "doubled.mcap"
    models = [m for m in messages_of(recording) if m.channel == "model"]
    again = models[len(models) // 2].payload
    copy_mcap(recording, doubled, lambda t, d: [d, d] if d == again else [d])
    assert len([m for m in messages_of(doubled) if m.channel == "model"]) == len(models) + 1
    comparison = relearn_session(SESSION, group_sessions(messages_of(doubled))[SESSION])
    assert comparison.identical and comparison.recorded == len(models)


def test_relearn_needs_the_sessions_configuration(recording, tmp_path):
    stripped = tmp_path / "stripped.mcap"
    copy_mcap(recording, stripped, lambda t, d: [] if t.endswith("/config") else [d])
    messages = messages_of(stripped)
    with pytest.raises(RecordingError, match="no SessionConfigured"):
        relearn_session(SESSION, group_sessions(messages)[SESSION])


# -- renaming and pacing (logic) -------------------------------------------------------------


def test_renaming_rewrites_key_and_session_field(recording):
    messages = messages_of(recording)
    with open_recording(recording) as rec:
        renaming = Renaming.parse(rec, "r2", ["again"], [])
        action_key = next(k for k in rec.topics.values() if k.endswith("/action"))
        topic = Renaming.parse(rec, None, [], [f"{action_key}=lab/actions"])
        for item, words in {("--session", "x=y"): "no session 'x'",
                            ("--topic", "a/b"): "expected OLD=NEW",
                            ("--topic", "nope=a"): "no topic 'nope'",
                            ("--topic", f"{action_key}=a/*"): "not a concrete"}.items():
            sessions = [item[1]] if item[0] == "--session" else []
            topics = [item[1]] if item[0] == "--topic" else []
            with pytest.raises(ValueError, match=words):
                Renaming.parse(rec, None, sessions, topics)
    m = next(m for m in messages if m.channel == "action")
    key, payload = renaming.apply(m)
    assert key == keys.channel_key("r2", "again", "action")
    decoded = keys.decoder_for("action").decode(payload)
    original = keys.decoder_for("action").decode(m.payload)
    assert decoded.session == "again" and msgspec.structs.replace(
        decoded, session=original.session) == original
    assert Renaming().apply(m) == (m.key, m.payload)  # unchanged bytes without renaming
    assert topic.apply(m)[0] == "lab/actions"
    assert Renaming().apply(m, ".1")[0] == keys.channel_key(ROBOT, SESSION + ".1", "action")


def fake_messages(log_times_s: list[float]) -> list[RecordedMessage]:
    key = keys.channel_key(ROBOT, "s", "action")
    return [RecordedMessage(key, ROBOT, "s", "action", encode(ActionObserved(
                session="s", seq=i, stamp_ns=i, demo=0, step=i, action="bread")),
                int(t * 1e9), i, i)
            for i, t in enumerate(log_times_s)]


class FakeTime:
    def __init__(self):
        self.now = 100.0
        self.sleeps: list[float] = []

    def sleep(self, s: float) -> None:
        self.sleeps.append(round(s, 9))
        self.now += s


def test_replay_keeps_the_recorded_gaps_divided_by_the_speed():
    t, sent = FakeTime(), []
    n = replay(lambda: iter(fake_messages([5.0, 6.0, 6.0, 9.0])), lambda k, p: sent.append(
        (k, t.now)), Renaming(), speed=2.0, stop=threading.Event(), sleep=t.sleep,
        monotonic=lambda: t.now)
    assert n == 4 and t.sleeps == [0.5, 1.5]
    assert [at - 100.0 for _, at in sent] == [0.0, 0.5, 0.5, 2.0]
    t2, sent2 = FakeTime(), []
    replay(lambda: iter(fake_messages([0.0, 50.0])), lambda k, p: sent2.append(k), Renaming(),
           speed=0.0, stop=threading.Event(), sleep=t2.sleep, monotonic=lambda: t2.now)
    assert len(sent2) == 2 and t2.sleeps == []


def test_a_looping_replay_renames_each_pass_and_stops_on_request():
    stop, keys_sent = threading.Event(), []

    def publish(key: str, payload: bytes) -> None:
        keys_sent.append(key)
        if len(keys_sent) == 7:
            stop.set()

    n = replay(lambda: iter(fake_messages([0.0, 0.0, 0.0])), publish, Renaming(), speed=0.0,
               stop=stop, loop=True)
    assert n == 7
    sessions = [keys.parse_channel_key(k)[1] for k in keys_sent]
    assert sessions == ["s"] * 3 + ["s.1"] * 3 + ["s.2"]


# -- on Zenoh ----------------------------------------------------------------------------------


def test_replay_republishes_every_message_on_zenoh_renamed(recording, tmp_path):
    recorded = [m for m in messages_of(recording) if m.channel != "gap"]
    endpoint = free_endpoint()
    with System(endpoint, "lab", tmp_path) as system:
        system.start_router()
        cond = threading.Condition()
        collector = Collector("action", cond)  # decodes actions; keeps every payload
        system.bus.subscribe("taskpref/lab/**", collector.put)
        system.bus.alive(keys.alive_key("lab", "listener"))
        proc = system.start("replay", [
            "replay", str(recording), "--connect", endpoint, "--connect-timeout",
            str(STARTUP_S), "--robot", "lab", "--session", "again", "--speed", "0",
            "--wait-for", "listener"])
        assert proc.wait(60) == 0, proc.tail()
        with cond:
            cond.wait_for(lambda: len(collector.items) >= len(recorded), timeout=10)
        got = [(k, p) for k, _, p in collector.items]
        assert f"published {len(recorded)} messages" in proc.output()
    assert len(got) == len(recorded)
    expected = [Renaming("lab", {SESSION: "again"}).apply(m) for m in recorded]
    by_key: dict[str, list[bytes]] = {}
    for k, p in got:
        by_key.setdefault(k, []).append(p)
    want: dict[str, list[bytes]] = {}
    for k, p in expected:
        want.setdefault(k, []).append(p)
    assert by_key == want  # every message, bytes as renamed, in order on each key


def test_the_recorder_benchmark_loses_nothing_at_full_speed(recording, tmp_path, capsys):
    assert cli(["bench-record", "--recording", str(recording), "--messages", "400",
                "--runs", "1", "--out", str(tmp_path), "--quiet"]) == 0
    record = json.loads((tmp_path / "bench-record.json").read_text())
    (run,) = record["runs"]
    assert run["published"] == 400 and run["recorded"] == 400 and record["lost.total"] == 0
    assert record["recorder_msgs_per_s.median"] > 0 and record["publish_msgs_per_s.median"] > 0
    assert "lost 0 of 400 messages" in capsys.readouterr().out


def test_replay_writes_the_dashboard_of_a_recording_offline(recording, tmp_path, capsys):
    from test_dashboard import tensor_at_last_step

    rrd = tmp_path / "offline.rrd"
    assert cli(["replay", str(recording), "--rrd", str(rrd), "--user", str(USER_PATH)]) == 0
    assert f"logged to {rrd}" in capsys.readouterr().out
    models = [msgspec.json.decode(m.payload, type=ModelUpdated)
              for m in messages_of(recording) if m.channel == "model"]
    assert np.allclose(tensor_at_last_step(rrd), np.array(models[-1].transition_mean))


def test_a_live_dashboard_shows_a_replayed_session(recording, tmp_path):
    from test_dashboard import tensor_at_last_step

    models = [msgspec.json.decode(m.payload, type=ModelUpdated)
              for m in messages_of(recording) if m.channel == "model"]
    expected = np.array(models[-1].transition_mean)
    endpoint = free_endpoint()
    rrd = tmp_path / "dashboards" / "live.rrd"
    with System(endpoint, "lab", tmp_path) as system:
        system.start_router()
        dashboard = system.start("dashboard", ["dashboard", *system.connect_args()[:2],
                                               "--robot", "lab", "--viewer", "save",
                                               "--out", str(rrd.parent)])
        system.wait_alive("dashboard", dashboard)
        proc = system.start("replay", [
            "replay", str(recording), "--connect", endpoint, "--robot", "lab", "--session",
            "live", "--speed", "0", "--wait-for", "dashboard"])
        assert proc.wait(60) == 0, proc.tail()
        # The file grows as the dashboard logs: read it until the last model is in.
        deadline = time.monotonic() + 30
        shown = None
        while time.monotonic() < deadline:
            try:
                shown = tensor_at_last_step(rrd)
                if shown.shape == expected.shape and np.allclose(shown, expected):
                    break
            except Exception:  # not written yet, or a chunk still being written
                pass
            time.sleep(0.2)
        dashboard.signal(signal.SIGINT)
        assert dashboard.wait(20) == 0, dashboard.tail()
    assert np.allclose(tensor_at_last_step(rrd), expected), (shown, expected)
