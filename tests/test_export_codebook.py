"""`taskpref export`'s codebook, and a recording with a tie and an action taken back exported
as the codebook says.

A learner service and the recorder on one in-process bus: a study's session (its SessionMeta
at position 0) of two demonstrations, the first with an action the experimenter takes back,
recorded into a real MCAP file and exported by the command. The codebook lists every column
of both tables in their order (both come from tools/recordings/columns.py); a cell is empty
only in a column whose codebook says when; the first action, under the uniform prior, ties
with every other one and is no hit; the action taken back is marked, and the one given in
its place has the same step; the position counts from 1; the ISO start time is the ns one.
"""

from __future__ import annotations

import csv
from datetime import datetime

from taskpref.schemas import keys
from taskpref.schemas.files import default_task_path
from taskpref.schemas.messages import ActionRetracted, SessionMeta
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.recorder.service import RecorderService, RecordingMetadata
from taskpref.tools import cli
from taskpref.tools.recordings.columns import (
    CODEBOOK_COLUMNS,
    SESSION_COLUMNS,
    SESSIONS,
    TURN_COLUMNS,
    TURNS,
)
from test_learner_service import ROBOT, TASK, Rig

SESSION = "tie-undo"
FIRST = ["bread", "salami", "butter", "ham", "serve"]  # salami: a mistake, taken back


def _record(path) -> None:
    bus = MemoryBus()
    with RecorderService(bus, path, RecordingMetadata.collect(ROBOT, TASK.name)) as recorder:
        recorder.subscribe()
        rig = Rig(bus=bus, strategy="P")
        rig.service.task_toml = default_task_path().read_text()  # as `taskpref learner` does
        MessageWriter(bus).send(keys.channel_key(ROBOT, SESSION, "meta"), SessionMeta,
                                SESSION, study="s", participant="p1", condition="c1",
                                position=0, condition_order=["c1", "c2"], strategy="P",
                                task=TASK.name, demos=2, consent="given")
        rig.demo(SESSION, 0)
        rig.act(SESSION, 0, 0, "bread")
        rig.act(SESSION, 0, 1, "salami")
        rig.capture.send(rig.key(SESSION, "action"), ActionRetracted, SESSION, demo=0, step=1,
                         action="salami", by="experimenter")
        rig.drain()
        for step, action in enumerate(["butter", "ham", "serve"], 1):
            rig.act(SESSION, 0, step, action)
        rig.demo(SESSION, 0, ends=True)
        rig.play(SESSION, [[TASK.index(a) for a in ("bread", "butter", "ham", "serve")]],
                 first_demo=1)
        recorder.drain()


def _read(path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_the_codebook_lists_every_column_and_a_tie_and_an_undo_export_as_it_says(tmp_path):
    recording, out = tmp_path / "tie-undo.mcap", tmp_path / "tables"
    _record(recording)
    assert cli.main(["export", str(recording), "--out", str(out)]) == 0

    with open(out / "codebook.csv", newline="") as f:
        assert next(csv.reader(f)) == list(CODEBOOK_COLUMNS)
    book = _read(out / "codebook.csv")
    assert [(r["table"], r["column"]) for r in book] == [
        *(("turns.csv", c) for c in TURN_COLUMNS), *(("sessions.csv", c) for c in SESSION_COLUMNS)]
    assert all(r["meaning"] and r["empty_when"] for r in book)
    assert len({(r["table"], r["column"]) for r in book}) == len(TURNS) + len(SESSIONS)
    for table in ("turns.csv", "sessions.csv"):
        with open(out / table, newline="") as f:
            header = next(csv.reader(f))
        assert header == [r["column"] for r in book if r["table"] == table]
    never_empty = {(r["table"], r["column"]) for r in book if r["empty_when"] == "never"}
    turns, (session,) = _read(out / "turns.csv"), _read(out / "sessions.csv")
    for table, rows in (("turns.csv", turns), ("sessions.csv", [session])):
        for row in rows:
            assert not [c for c, v in row.items() if v == "" and (table, c) in never_empty]

    assert [(r["demo"], r["step"], r["action"], r["retracted"], r["retracted_by"])
            for r in turns] == [
        ("0", "0", "bread", "False", ""), ("0", "1", "salami", "True", "experimenter"),
        ("0", "1", "butter", "False", ""), ("0", "2", "ham", "False", ""),
        ("0", "3", "serve", "False", ""), ("1", "0", "bread", "False", ""),
        ("1", "1", "butter", "False", ""), ("1", "2", "ham", "False", ""),
        ("1", "3", "serve", "False", "")]
    first = turns[0]
    assert first["previous"] == "" and first["predicted"] == TASK.ids[0]
    assert first["predicted_ties"] == str(len(TASK.ids) - 1)  # the uniform prior: all tie
    assert first["hit"] == "False"
    # the turn ended before its action was taken back: its own end, and `retracted`
    assert turns[1]["outcome"] == turns[2]["outcome"] == "no_question"
    # after the retraction the model is the one before salami: from bread, a uniform row
    assert turns[2]["previous"] == "bread" and turns[2]["predicted_ties"] == turns[1][
        "predicted_ties"] == str(len(TASK.ids) - 1)
    second = turns[5]  # pi has seen bread once: bread, alone
    assert (second["predicted"], second["predicted_ties"], second["hit"]) == (
        "bread", "0", "True")
    for row in turns:
        if row["predicted_ties"] != "0":
            assert row["hit"] == "False"  # a tie is never a hit

    assert (session["position"], session["order"], session["retracted"]) == ("1", "c1 c2", "1")
    assert session["turns"] == str(len(turns))
    started = datetime.fromisoformat(session["started_utc"])
    assert started.utcoffset().total_seconds() == 0
    assert abs(started.timestamp() * 1e9 - int(session["started_ns"])) < 1e3
