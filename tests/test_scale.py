"""Several learner processes sharing a robot's sessions, as real processes on loopback.

1. Sessions land on the learner their name gives (rendezvous hashing over the live
   learners), each is answered for by that learner alone, and each ends with exactly the
   in-process learner's model.
2. A learner killed with SIGKILL mid-session: its sessions go on at the other learner, from
   the snapshots in the shared directory, and end bit-identical; no question is spoken twice.
3. A learner added mid-session: running sessions stay where they are (ownership is sticky)
   and end bit-identical; a new session whose name goes to the new learner lands there.
4. Learners sharing no storage (each its own snapshot folder, or none): the one killed with
   SIGKILL mid-turn has told the other its session's state (services/learner/replicas.py),
   and the other goes on with it: bit-identical, no question spoken twice, and the recording
   holds every message and learns again to the same model updates.
"""

from __future__ import annotations

import json
import signal

import pytest
from system_support import (
    ChannelLog,
    KillAfterActions,
    Proc,
    System,
    assert_same_model,
    in_process_session,
    start_recorder,
    wait_until_recorded,
)
from taskpref.schemas.keys import decoder_for, rpc_key
from taskpref.schemas.messages import ModelUpdated
from taskpref.services.learner.ring import member_key, owner
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.recordings.relearn import group_sessions, relearn_session

SEED = 2
DEMOS = 3
SESSION_TIMEOUT_S = 120.0
KILL_AT_ACTION = 5


def names_for(owners: dict[str, int], among: set[str], prefix: str) -> list[str]:
    """Session names: owners[i] of them going to instance i among `among`, in the order of
    `owners`."""
    found: dict[str, list[str]] = {i: [] for i in owners}
    n = 0
    while any(len(found[i]) < k for i, k in owners.items()):
        name = f"{prefix}{n}"
        n += 1
        o = owner(name, among)
        if o in found and len(found[o]) < owners[o]:
            found[o].append(name)
    return [name for names in found.values() for name in names]


def start_instance(s: System, snapshots, instance: str, *extra: str) -> Proc:
    proc = s.start_learner(snapshots, SEED, "--instance", instance, *extra, wait=False)
    try:
        s.bus.wait_for_liveliness(member_key(s.robot, instance), 20.0)
    except TimeoutError as exc:
        raise AssertionError(f"{exc}\n{proc.tail()}") from None
    return proc


def holder(s: System, session: str) -> str:
    """The instance answering rpc/session for the session: exactly one answers."""
    replies = s.bus.query(f"{rpc_key(s.robot, 'session')}?session={session}", timeout_s=5.0)
    assert len(replies) == 1, f"rpc/session?session={session}: {len(replies)} replies"
    data = json.loads(replies[0][1])
    assert "error" not in data, data
    return data["instance"]


def only_model(s: System, session: str) -> ModelUpdated:
    """rpc/model of the session: one reply, from the learner that has it."""
    replies = s.bus.query(f"{rpc_key(s.robot, 'model')}?session={session}", timeout_s=5.0)
    assert len(replies) == 1, f"rpc/model?session={session}: {len(replies)} replies"
    return decoder_for("model").decode(replies[0][1])


def finish(s: System, captures: list[Proc]) -> None:
    for c in captures:
        code = c.wait(SESSION_TIMEOUT_S)
        assert code == 0, f"capture {c.args} exited with {code}\n{s.logs()}"


def questions_spoken(s: System, session: str):
    speech = s.collect(session, "speech")
    return lambda: [u.question_id for u in speech.messages if u.role == "question"]


def test_sessions_land_on_the_learner_their_name_gives_and_learn_exactly(system, tmp_path):
    s = system
    snapshots = tmp_path / "snapshots"
    start_instance(s, snapshots, "main")
    start_instance(s, snapshots, "b")
    s.start_dialogue(SEED)
    sessions = names_for({"main": 2, "b": 2}, {"main", "b"}, "land-")
    errors = [s.collect(name, "error") for name in sessions]

    finish(s, [s.start_capture(name, SEED, DEMOS) for name in sessions])

    for name in sessions:
        assert holder(s, name) == owner(name, {"main", "b"})
        assert_same_model(only_model(s, name), in_process_session(name, SEED, DEMOS))
    folder = {"main": snapshots, "b": snapshots / "learners" / "b"}
    for name in sessions:  # each snapshot in its learner's folder only
        paths = [p for p in snapshots.rglob(f"{name}.json")]
        assert [p.parent.name if p.parent.name == "archive" else "" for p in paths] in (
            [""], ["archive"]), paths
        assert folder[owner(name, {"main", "b"})] in (paths[0].parent, paths[0].parent.parent)
    unknown = s.bus.query(f"{rpc_key(s.robot, 'session')}?session=never-seen", timeout_s=5.0)
    assert len(unknown) == 1 and "error" in json.loads(unknown[0][1])  # one learner says so
    assert all(e.messages == [] for e in errors), [e.messages for e in errors]


def test_a_killed_learners_sessions_go_on_at_the_other_bit_identical(system, tmp_path):
    s = system
    snapshots = tmp_path / "snapshots"
    start_instance(s, snapshots, "main")
    doomed = start_instance(s, snapshots, "b")
    s.start_dialogue(SEED)
    moved, stays = names_for({"b": 1, "main": 1}, {"main", "b"}, "kill-")
    spoken = {name: questions_spoken(s, name) for name in (moved, stays)}
    trigger = KillAfterActions(doomed, KILL_AT_ACTION)  # mid-turn: its question on the way
    s.bus.subscribe(s.keys(moved).model, trigger)
    captures = [s.start_capture(name, SEED, DEMOS) for name in (moved, stays)]
    assert trigger.killed.wait(SESSION_TIMEOUT_S), f"learner b was not killed\n{s.logs()}"
    assert doomed.wait(5.0) == -signal.SIGKILL
    finish(s, captures)

    for name in (moved, stays):
        assert_same_model(only_model(s, name), in_process_session(name, SEED, DEMOS))
        asked = spoken[name]()
        assert len(asked) == len(set(asked)), f"{name}: a question spoken twice: {asked}"
    main_log = s.procs[0].output()
    assert f"session {moved} taken over from learner instance b" in main_log, main_log[-3000:]
    assert holder(s, moved) == holder(s, stays) == "main"
    assert not list((snapshots / "learners" / "b").glob(f"{moved}.json"))


def test_a_learner_added_mid_session_leaves_running_sessions_where_they_are(system, tmp_path):
    s = system
    snapshots = tmp_path / "snapshots"
    start_instance(s, snapshots, "main")
    s.start_dialogue(SEED)
    # Both would go to c if c were there from the start; they started before it.
    running = names_for({"c": 2}, {"main", "c"}, "add-")
    models = s.collect(running[0], "model")
    captures = [s.start_capture(name, SEED, DEMOS) for name in running]
    models.wait_until(lambda ms: sum(m.cause == "action" for m in ms) >= 4, SESSION_TIMEOUT_S,
                      "four actions of the first session")
    start_instance(s, snapshots, "c")
    late = names_for({"c": 1}, {"main", "c"}, "late-")[0]
    captures.append(s.start_capture(late, SEED, DEMOS))
    finish(s, captures)

    assert [holder(s, name) for name in [*running, late]] == ["main", "main", "c"]
    for name in [*running, late]:
        assert_same_model(only_model(s, name), in_process_session(name, SEED, DEMOS))


@pytest.mark.parametrize(("storage", "when"), [("own-folders", "model"),
                                             ("no-snapshots", "model"),
                                             ("own-folders", "answer")])
def test_a_killed_learners_session_goes_on_at_one_that_shares_no_storage(system, tmp_path,
                                                                         storage, when):
    """Killed as an action's model is out and its question on the way, or as an answer is
    out (taken or not: the dialogue gives it again to the learner that lacks it)."""
    s = system
    heard = ChannelLog(s)
    recording = tmp_path / "session.mcap"
    recorder = start_recorder(s, recording)
    extra = ("--no-snapshots",) if storage == "no-snapshots" else ()
    survivor = start_instance(s, tmp_path / "main-host", "main", *extra)
    doomed = start_instance(s, tmp_path / "b-host", "b", *extra)
    s.start_dialogue(SEED)
    moved, stays = names_for({"b": 1, "main": 1}, {"main", "b"}, "alone-")
    spoken = {name: questions_spoken(s, name) for name in (moved, stays)}
    trigger = KillAfterActions(doomed, KILL_AT_ACTION, when)
    s.bus.subscribe(s.keys(moved).model, trigger)
    s.bus.subscribe(s.keys(moved).answer, trigger)
    captures = [s.start_capture(name, SEED, DEMOS) for name in (moved, stays)]
    assert trigger.killed.wait(SESSION_TIMEOUT_S), f"learner b was not killed ({when})\n{s.logs()}"
    assert doomed.wait(5.0) == -signal.SIGKILL
    finish(s, captures)

    for name in (moved, stays):
        assert_same_model(only_model(s, name), in_process_session(name, SEED, DEMOS))
        asked = spoken[name]()
        assert len(asked) == len(set(asked)), f"{name}: a question spoken twice: {asked}"
    assert (f"session {moved} taken over from learner instance b, which is gone (from the"
            " state it told" in survivor.output()), survivor.tail()
    assert holder(s, moved) == holder(s, stays) == "main"
    if storage == "own-folders":  # the survivor keeps it in its own folder from then on
        assert list((tmp_path / "main-host").rglob(f"{moved}.json"))

    # The recording holds every message of both sessions, and learns again (in one go,
    # across the two learners) to every model update they published.
    wait_until_recorded(recording, set(heard.snapshot()), 30.0)
    recorder.signal(signal.SIGINT)
    assert recorder.wait(30.0) == 0, recorder.tail()
    with open_recording(recording) as rec:
        sessions = group_sessions(rec.messages())
    for name in (moved, stays):
        comparison = relearn_session(name, sessions[name])
        assert comparison.identical, (name, comparison.first_difference)
        assert comparison.recorded > DEMOS
