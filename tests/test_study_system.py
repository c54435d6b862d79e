"""A study end to end on a real system, and `taskpref explain` against a live learner.

1. `taskpref study FILE next --virtual`, then `run --virtual`, as processes: three
   participants, three conditions of a balanced Latin square, each condition a system of its
   own (`taskpref up`: router, recorder, learner, dialogue, capture as processes on a free
   port, a robot name of the test's own) with the participant's virtual person. The
   participants take the square's first three rows, in that order (every condition once at
   every position); the progress file says so; every session's recording carries its
   SessionMeta and its learner's configuration is the condition's. `taskpref export` of the
   recordings, read with pandas: every recorded action is a turn row, every recorded answer
   is in its question's row, the per-session rows count what the recordings hold and end
   with the last model's entropy and the KL to the virtual person's truth. A condition
   taken up again after its session's end is done at once, in a second recording.
2. `taskpref explain --session S` prints the learner's own rpc/explain lines; for a session
   the learner does not have, it says so and exits 1; without a learner, it says so.
3. A real participant (no --virtual): consent and the note reach the recording, and the
   capture command the study prints runs the session.
4. Under the secure profile (`--secure DIR`), the study's client in the role `study`.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import free_endpoint, robot_name
from system_support import TASK_PATH, System
from taskpref.schemas.files import DEPLOY_DIR, load_task, load_user
from taskpref.schemas.keys import decoder_for, rpc_key
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    ModelUpdated,
    QuestionAsked,
    SessionConfigured,
    SessionMeta,
)
from taskpref.services.core import TaskModel
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.study.counterbalance import balanced_latin_square

USERS = DEPLOY_DIR / "users"
CONDITIONS = [("passive", "P", None, False), ("active", "A", None, True),
              ("threshold", "T", -0.29, False)]
PARTICIPANTS = [("p1", "classic", 3), ("p2", "deli", 4), ("p3", "garden", 5)]
DEMOS = 2
STUDY_TIMEOUT_S = 900.0
RETAKEN = "active"  # p3's last condition, taken up again after its end


def _study_text() -> str:
    lines = ['name = "sys"', f'task = "{TASK_PATH}"', f"demos = {DEMOS}",
             'counterbalance = "latin_square"']
    for cid, strategy, tau, alternate in CONDITIONS:
        lines += ["", "[[conditions]]", f'id = "{cid}"', f'strategy = "{strategy}"']
        lines += [f"tau = {tau}"] if tau is not None else []
        lines += ["alternate = true"] if alternate else []
    for pid, user, seed in PARTICIPANTS:
        lines += ["", "[[participants]]", f'id = "{pid}"', f'user = "{USERS / user}.toml"',
                  f"seed = {seed}"]
    return "\n".join(lines) + "\n"


def _decoded(messages, channel: str):
    """The channel's messages, each once (a message in two files of a session counts once)."""
    unique = {(m.key, m.sequence, m.payload): m for m in messages if m.channel == channel}
    return [decoder_for(channel).decode(m.payload) for m in unique.values()]


def test_a_study_of_three_virtual_participants_runs_and_exports(tmp_path, request):
    study = tmp_path / "sys.toml"
    study.write_text(_study_text())
    endpoint = free_endpoint()
    out = tmp_path / "out"
    common = ["--virtual", "--robot", robot_name(request), "--endpoint", endpoint,
              "--dashboard", "none", "--out", str(out)]
    progress_path = out / "sys.virtual.progress.json"  # in --out, not beside the study file
    with System(endpoint, robot_name(request), tmp_path) as system:
        # one condition, then the experimenter stops; later, the rest
        first = system.start("study-next", ["study", str(study), "next", *common])
        assert first.wait(STUDY_TIMEOUT_S) == 0, first.tail()
        progress = json.loads(progress_path.read_text())
        assert [(p, c) for p, e in progress["participants"].items()
                for c, s in e["sessions"].items() if s["state"] == "done"] == [("p1", "passive")]
        rest = system.start("study-run", ["study", str(study), "run", *common])
        assert rest.wait(STUDY_TIMEOUT_S) == 0, rest.tail()
        assert "every condition of the study is done (9 of 9 sessions" in rest.output()
        # stopped after its session's end but before it was marked done: taken up again,
        # it is done at once (nothing is demonstrated twice), in a second recording
        progress = json.loads(progress_path.read_text())
        progress["participants"]["p3"]["sessions"][RETAKEN]["state"] = "started"
        progress_path.write_text(json.dumps(progress))
        again = system.start("study-again", ["study", str(study), "next", *common])
        assert again.wait(STUDY_TIMEOUT_S) == 0, again.tail()
        status = system.start("study-status", ["study", str(study), "status", "--virtual",
                                                "--out", str(out)])
        assert status.wait(60) == 0
        assert "9 of 9 sessions done" in status.output()
        export = system.start("export", ["export", *sorted(map(str, (out / "recordings")
                                                                .glob("*.mcap"))),
                                         "--out", str(out / "tables")])
        assert export.wait(120) == 0, export.tail()

    # the orders: the Latin square's first rows, one per participant, run in that order
    ids = [c[0] for c in CONDITIONS]
    rows = balanced_latin_square(len(CONDITIONS))
    expected = {pid: [ids[c] for c in rows[n]] for n, (pid, _, _) in enumerate(PARTICIPANTS)}
    progress = json.loads(progress_path.read_text())["participants"]
    assert {p: e["order"] for p, e in progress.items()} == expected
    for position in range(len(CONDITIONS)):  # every condition once at every position
        assert sorted(order[position] for order in expected.values()) == sorted(ids)
    for pid, order in expected.items():
        started = [progress[pid]["sessions"][c]["started_ns"] for c in order]
        assert started == sorted(started), f"{pid} did not take its conditions in order"
        assert all(progress[pid]["sessions"][c]["state"] == "done" for c in order)
    assert expected["p3"][-1] == RETAKEN
    assert [Path(f).name for f in progress["p3"]["sessions"][RETAKEN]["recordings"]] == [
        f"sys-p3-{RETAKEN}.mcap", f"sys-p3-{RETAKEN}-2.mcap"]

    turns = pd.read_csv(out / "tables" / "turns.csv")
    sessions = pd.read_csv(out / "tables" / "sessions.csv").set_index("session")
    assert len(sessions) == len(PARTICIPANTS) * len(CONDITIONS)
    task = load_task(TASK_PATH)
    for pid, user_name, seed in PARTICIPANTS:
        truth = VirtualTeacher(task, load_user(USERS / f"{user_name}.toml", task), seed).truth
        for position, cid in enumerate(expected[pid]):
            name = f"sys-{pid}-{cid}"
            recordings = sorted((out / "recordings").glob(f"{name}*.mcap"))
            assert recordings, f"no recording of {name}"
            messages = []
            for path in recordings:
                with open_recording(path) as rec:
                    messages += [m for m in rec.messages() if m.session == name]
            _check_session(name, pid, cid, position, expected[pid], seed, user_name, truth,
                           messages, turns[turns["session"] == name], sessions.loc[name])


def _check_session(name, pid, cid, position, order, seed, user_name, truth, messages,
                   rows: pd.DataFrame, row: pd.Series) -> None:
    metas = _decoded(messages, "meta")  # one per attempt at the session
    assert len(metas) == (2 if (pid, cid) == ("p3", RETAKEN) else 1)
    for meta in metas:
        assert isinstance(meta, SessionMeta)
        assert (meta.participant, meta.condition, meta.position, meta.condition_order) == (
            pid, cid, position, order)
        assert (meta.consent, meta.virtual, meta.user, meta.seed) == (
            "virtual", True, user_name, seed)
    _, strategy, tau, alternate = next(c for c in CONDITIONS if c[0] == cid)
    for configured in _decoded(messages, "config"):
        assert isinstance(configured, SessionConfigured)
        assert configured.config["strategy"] == strategy
        assert configured.config["alternate_families"] == alternate
        if tau is not None:
            assert configured.config["tau"] == tau
    actions = [m for m in _decoded(messages, "action") if isinstance(m, ActionObserved)]
    answers = [m for m in _decoded(messages, "answer") if isinstance(m, AnswerGiven)]
    questions = [m for m in _decoded(messages, "question") if isinstance(m, QuestionAsked)]
    models = [m for m in _decoded(messages, "model") if isinstance(m, ModelUpdated)
              and m.cause != "restore"]
    assert len(actions) > DEMOS  # a demonstration is at least an action and the end
    # every recorded action is a row, and every row a recorded action
    assert Counter(zip(rows["demo"], rows["step"], rows["action"], strict=True)) == Counter(
        (a.demo, a.step, a.action) for a in actions)
    # every recorded answer is in its question's row
    answered = rows.dropna(subset=["answer"])
    assert Counter(zip(answered["question_id"], answered["answer"], strict=True)) == Counter(
        (a.question_id, a.answer) for a in answers)
    assert rows["answers_given"].sum() == len(answers)
    texts = {q.question_id: (q.text, q.kind) for q in questions}
    for qid, text, kind in zip(rows["question_id"], rows["question_text"],
                               rows["question_kind"], strict=True):
        if isinstance(qid, str):
            assert texts[qid] == (text, kind)
    assert (strategy == "P") == (len(questions) == 0)
    assert (rows[["participant", "condition", "position"]].drop_duplicates().values.tolist()
            == [[pid, cid, position + 1]])  # the tables count positions from 1
    # each row's prediction is the one its action's model update published
    by_turn = {(m.demo, m.step): m for m in models if m.cause == "action"}
    for demo, step, hit, loss in zip(rows["demo"], rows["step"], rows["hit"],
                                     rows["log_loss"], strict=True):
        prediction = by_turn[(demo, step)].prediction
        assert (bool(hit), float(loss)) == (prediction.hit, prediction.log_loss)
    # the session's row
    assert (row["participant"], row["condition"], row["position"]) == (pid, cid, position + 1)
    assert row["order"] == " ".join(order)
    assert (row["turns"], row["questions"], row["answers"]) == (
        len(actions), len(questions), len(answers))
    assert row["demos"] == DEMOS and bool(row["complete"])
    assert row["strategy"] == strategy
    assert row["final_entropy"] == models[-1].total_entropy
    last = models[-1]
    order_ix = [last.actions.index(a) for a in truth_actions()]
    kl = TaskModel(np.asarray(last.start_alpha)[order_ix],
                   np.asarray(last.transition_alpha)[np.ix_(order_ix, order_ix)]).kl_from(truth)
    assert row["final_kl"] == pytest.approx(kl, rel=1e-12)
    assert rows["kl_after_turn"].iloc[-1] == pytest.approx(kl, rel=1e-12)


def truth_actions() -> list[str]:
    return list(load_task(TASK_PATH).ids)


def test_explain_prints_the_learners_summary(tmp_path, request):
    robot = robot_name(request)
    endpoint = free_endpoint()
    session = "explained"
    with System(endpoint, robot, tmp_path) as system:
        system.start_router()
        system.start_learner(tmp_path / "snapshots", 1)
        system.start_dialogue(1)
        capture = system.start_capture(session, 1, 2)
        assert capture.wait(120) == 0, capture.tail()
        replies = system.bus.query(f"{rpc_key(robot, 'explain')}?session={session}",
                                   timeout_s=5.0)
        lines = json.loads(replies[0][1])["lines"]
        assert len(lines) >= 2
        explain = system.start("explain", ["explain", "--session", session,
                                           *system.connect_args()])
        assert explain.wait(60) == 0, explain.tail()
        assert explain.output().strip().splitlines() == lines
        unknown = system.start("explain", ["explain", "--session", "nobody",
                                           *system.connect_args()])
        assert unknown.wait(60) == 1
        assert "nobody" in unknown.output() and "learner" in unknown.output()


def test_explain_without_a_learner_says_so(tmp_path, request):
    endpoint = free_endpoint()
    with System(endpoint, robot_name(request), tmp_path) as system:
        system.start_router()
        explain = system.start("explain", ["explain", "--session", "s1", "--timeout", "1",
                                           *system.connect_args()])
        assert explain.wait(60) == 1
        assert "no learner of robot" in explain.output()



def test_a_real_participants_consent_and_notes_are_recorded(tmp_path, request):
    """Without --virtual: the participant answers at the study's terminal (no questions
    here: a passive learner) and demonstrates through the capture command it prints, which
    the test runs (a virtual capture standing in for the person's terminal)."""
    study = tmp_path / "solo.toml"
    study.write_text(f'name = "solo"\ntask = "{TASK_PATH}"\ndemos = 1\n\n[[conditions]]\n'
                     'id = "passive"\nstrategy = "P"\n\n[[participants]]\nid = "p9"\n')
    robot = robot_name(request)
    endpoint = free_endpoint()
    out = tmp_path / "out"
    with System(endpoint, robot, tmp_path) as system:
        runner = system.start("study", [
            "study", str(study), "next", "--consent", "--note", "wears glasses", "--robot",
            robot, "--endpoint", endpoint, "--dashboard", "none", "--out", str(out)],
            typed=True)  # its terminal: the dialogue reads the participant's answers there
        printed = runner.wait_for_line("taskpref capture ", 120.0)
        command = printed.split()
        assert command[command.index("--session") + 1] == "solo-p9-passive"
        assert command[command.index("--source") + 1] == "terminal"
        capture = system.start("capture", [*command[1:command.index("--source")],
                                           "--source", "virtual", "--demos", "1"])
        assert capture.wait(120) == 0, capture.tail()
        assert runner.wait(120) == 0, runner.tail()
    progress = json.loads((out / "solo.progress.json").read_text())["participants"]["p9"]
    assert progress["consent"] == "given"
    assert progress["sessions"]["passive"]["notes"] == ["wears glasses"]
    with open_recording(out / "recordings" / "solo-p9-passive.mcap") as rec:
        (meta,) = _decoded(list(rec.messages({"meta"})), "meta")
    assert (meta.participant, meta.consent, meta.notes, meta.virtual, meta.user_toml) == (
        "p9", "given", "wears glasses", False, None)


def test_a_study_runs_under_the_secure_profile(tmp_path, request):
    """`--secure DIR`: every process with its role's certificate over mutual TLS and the
    routers' access control by role; the study's own client is the role `study`, allowed to
    publish the meta key and nothing else."""
    robot = robot_name(request)
    secure = tmp_path / "tp"
    study = tmp_path / "sec.toml"
    study.write_text(f'name = "sec"\ntask = "{TASK_PATH}"\ndemos = 1\n\n[[conditions]]\n'
                     'id = "threshold"\nstrategy = "T"\n\n[[participants]]\nid = "p1"\n')
    endpoint = free_endpoint("tls", "localhost")
    out = tmp_path / "out"
    with System(endpoint, robot, tmp_path) as system:
        init = system.start("secure", ["secure", "init", str(secure), "--robot", robot,
                                       "--hosts", "localhost"])
        assert init.wait(120) == 0, init.tail()
        runner = system.start("study", ["study", str(study), "run", "--virtual", "--secure",
                                        str(secure), "--robot", robot, "--endpoint", endpoint,
                                        "--dashboard", "none", "--out", str(out)])
        assert runner.wait(STUDY_TIMEOUT_S) == 0, runner.tail()
    with open_recording(out / "recordings" / "sec-p1-threshold.mcap") as rec:
        messages = list(rec.messages())
    (meta,) = _decoded(messages, "meta")
    assert (meta.participant, meta.condition) == ("p1", "threshold")
    assert _decoded(messages, "demo")  # the session itself went through the routers too
