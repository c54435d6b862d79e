"""The whole system with real processes on loopback: router, learner, dialogue and capture as
separate `taskpref` processes, a client bus of the test's own, multicast off, explicit
endpoints (one free port per module, another for `taskpref up`).

Readiness is always a liveliness token, never a sleep. Every process is stopped (SIGTERM,
then SIGKILL of its process group) when its test ends, whatever happened; each test uses its
own robot name, so nothing of one test reaches another on the shared router.

1. The services learn, bit for bit, what the core learns in-process from the same pieces.
2. A learner killed with SIGKILL in the middle of a turn and started again finishes the
   session with the same model as 1; its recording, learned again offline
   (`replay --relearn`'s code), gives every model update the two learners published.
3. Malformed input on every input key of the learner and the dialogue: one ErrorReported
   each, the model unchanged, and the session completes with the model of 1.
4. `taskpref up` stops on SIGINT with exit code 0 and leaves no child behind.
5. A dialogue started after a session is given the learner's cached messages of it (a late
   subscriber's gap is filled from the publishers' caches) and says none of its lines again.
6. A dashboard started again after a session is given the dialogue's cached answers and
   lines of it: its saved recording of the whole session is not replaced by them.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from contextlib import suppress

import msgspec
import numpy as np
import pytest
from helpers import finished_mcap, free_endpoint, free_port
from system_support import (
    TASK_PATH,
    USER_PATH,
    ChannelLog,
    Proc,
    System,
    assert_same_model,
    in_process_session,
    pids_mentioning,
    start_recorder,
    wait_until_recorded,
)
from taskpref.schemas.files import load_task, load_user
from taskpref.schemas.keys import alive_key, decoder_for, rpc_key
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    Message,
    ModelUpdated,
    QuestionAsked,
    TurnEnded,
    encode,
)
from taskpref.services.capture.service import demonstrations
from taskpref.services.kit.bus import MessageWriter
from taskpref.services.runtime import ZenohOptions, open_bus, wait_for_liveliness
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.recordings.relearn import group_sessions, relearn_session

SEED = 2
DEMOS = 3
KILL_AT_ACTION = 6  # the learner is killed once it has published its model for this action
SESSION_TIMEOUT_S = 60.0


def _finished(s: System, capture: Proc, timeout_s: float = SESSION_TIMEOUT_S) -> None:
    code = capture.wait(timeout_s)
    assert code == 0, f"capture exited with {code}\n{s.logs()}"


# -- 1. the same model as in-process ---------------------------------------------------------


def test_the_services_learn_what_the_core_learns_in_process(system, tmp_path):
    s = system
    s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED)
    errors = s.collect("it1", "error")
    questions = s.collect("it1", "question")

    _finished(s, s.start_capture("it1", SEED, DEMOS))

    expected = in_process_session("it1", SEED, DEMOS)
    model = s.model("it1")
    assert_same_model(model, expected)
    assert expected["questions_asked"] > 0  # the dialogue had to answer for this to hold
    assert sum(isinstance(m, QuestionAsked) for m in questions.messages) == model.questions_asked
    assert errors.messages == [], errors.messages


# -- 2. the learner killed in the middle of a turn, then started again ------------------------

# When to SIGKILL the learner, once it has published its model for action KILL_AT_ACTION:
# at once (it is then publishing that action's question or no-question), or when the
# dialogue's next answer appears (the learner is receiving or folding it in), or when the
# learner's next model update by an answer appears (it is writing its snapshot; the capture
# has gone on to the next action).
KILL_WHEN = {"model": "model", "answer": "answer", "update": "model"}


@pytest.mark.parametrize("when", list(KILL_WHEN))
def test_a_learner_killed_mid_session_and_restarted_ends_with_the_same_model(
    system, tmp_path, when
):
    s = system
    session = f"it2-{when}"
    snapshots = tmp_path / "snapshots"
    heard = ChannelLog(s)
    recording = tmp_path / "session.mcap"
    recorder = start_recorder(s, recording)
    learner = s.start_learner(snapshots, SEED)
    s.start_dialogue(SEED)
    killed = threading.Event()
    modelled = []  # the actions the learner published its model for

    def trigger(key: str, payload: bytes) -> None:
        channel = key.rsplit("/", 1)[1]
        m = decoder_for(channel).decode(payload)
        if isinstance(m, ModelUpdated) and m.cause == "action":
            modelled.append(m)
        if killed.is_set() or len(modelled) < KILL_AT_ACTION or channel != KILL_WHEN[when]:
            return
        if when == "model" or (when == "answer" and isinstance(m, AnswerGiven)) or (
            when == "update" and isinstance(m, ModelUpdated) and m.cause == "answer"
        ):
            learner.popen.send_signal(signal.SIGKILL)  # at once, on the transport thread
            killed.set()

    s.bus.subscribe(s.keys(session).model, trigger)
    s.bus.subscribe(s.keys(session).answer, trigger)
    capture = s.start_capture(session, SEED, DEMOS, "--turn-timeout", "40")

    assert killed.wait(SESSION_TIMEOUT_S), f"the learner was not killed ({when})\n{s.logs()}"
    assert learner.wait(5.0) == -signal.SIGKILL
    assert capture.running, f"capture did not wait for the learner\n{s.logs()}"
    restarted = s.start_learner(snapshots, SEED)
    _finished(s, capture)

    assert f"session {session} resumed from" in restarted.output()
    # The capture had a turn in flight when the learner died, and handed it over again.
    assert "the learner is back during the turn" in capture.output(), capture.tail()
    assert_same_model(s.model(session), in_process_session(session, SEED, DEMOS))

    # The recording of the interrupted session, learned again offline in one go, gives every
    # model update the two learner processes published.
    # (each message once: what the restarted learner published again is the same message)
    wait_until_recorded(recording, set(heard.items), 20.0)
    recorder.signal(signal.SIGINT)
    assert recorder.wait(20.0) == 0, recorder.tail()
    with open_recording(recording) as rec:
        comparison = relearn_session(session, group_sessions(rec.messages())[session])
    assert comparison.identical, comparison.first_difference
    assert comparison.recorded > DEMOS
    # What the restarted learner published again (its outbox) or the capture re-sent came
    # to the recorder twice: it is in the file once.
    with open_recording(recording) as rec:
        written = [(m.key, m.sequence, m.payload) for m in rec.messages()]
    assert len(written) == len(set(written))


def test_the_question_phase_runs_live_survives_a_restart_and_relearns_exactly(system, tmp_path):
    """The learner with the question phase after each demonstration (`--learner-options
    review`), killed the moment it asks its first phase question and started again: the
    session ends with the in-process model, every phase question is in the recording, and
    the recording relearns exactly."""
    s = system
    session = "it2-phase"
    snapshots = tmp_path / "snapshots"
    heard = ChannelLog(s)
    recording = tmp_path / "session.mcap"
    recorder = start_recorder(s, recording)
    options = ("--learner-options", "review")
    learner = s.start_learner(snapshots, SEED, *options)
    s.start_dialogue(SEED)
    killed = threading.Event()

    def trigger(key: str, payload: bytes) -> None:
        m = decoder_for("question").decode(payload)
        if not killed.is_set() and isinstance(m, QuestionAsked) and m.phase == "review":
            learner.popen.send_signal(signal.SIGKILL)  # at once, on the transport thread
            killed.set()

    s.bus.subscribe(s.keys(session).question, trigger)
    capture = s.start_capture(session, SEED, DEMOS, "--turn-timeout", "40")
    assert killed.wait(SESSION_TIMEOUT_S), f"no question phase\n{s.logs()}"
    assert learner.wait(5.0) == -signal.SIGKILL
    s.start_learner(snapshots, SEED, *options)
    _finished(s, capture)

    expected = in_process_session(session, SEED, DEMOS, learner_options="review")
    assert expected["reviewed"] > 0
    assert_same_model(s.model(session), expected)
    wait_until_recorded(recording, set(heard.items), 20.0)
    recorder.signal(signal.SIGINT)
    assert recorder.wait(20.0) == 0, recorder.tail()
    with open_recording(recording) as rec:
        messages = group_sessions(rec.messages())[session]
        comparison = relearn_session(session, messages)
    assert comparison.identical, comparison.first_difference
    phase = [m for m in (decoder_for("question").decode(r.payload) for r in messages
                         if r.channel == "question") if getattr(m, "phase", "") == "review"]
    asked = {m.question_id for m in phase if isinstance(m, QuestionAsked)}
    answered = {m.question_id for m in phase
                if isinstance(m, TurnEnded) and m.outcome == "answered"}
    assert asked == answered and len(asked) == expected["reviewed"]
    # one phase per demonstration, each ended by a turn that asked nothing
    ends = [m.demo for m in phase if isinstance(m, TurnEnded) and m.outcome == "no_question"]
    assert sorted(set(ends)) == list(range(DEMOS))


# -- 3. malformed input on every input key ----------------------------------------------------


class Player:
    """Plays the virtual user's demonstrations from the test's own client, as the capture
    does: after each action it waits until the learner's turn is over (its TurnEnded)."""

    def __init__(self, s: System, session: str):
        self.s = s
        self.session = session
        self.keys = s.keys(session)
        self.writer = MessageWriter(s.bus)
        changed = threading.Condition()  # any of the four wakes a wait for the turn
        self.questions = s.collect(session, "question", changed)
        self.models = s.collect(session, "model", changed)
        self.answers = s.collect(session, "answer", changed)
        self.speech = s.collect(session, "speech", changed)
        self.last: dict[str, bytes] = {}  # channel -> the last good message published

    def send(self, channel: str, message_type: type[Message], **fields) -> Message:
        m = self.writer.send(getattr(self.keys, channel), message_type, self.session, **fields)
        self.last[channel] = encode(m)
        return m

    def act(self, demo: int, step: int, action: str) -> None:
        self.send("action", ActionObserved, demo=demo, step=step, action=action)
        self.questions.wait_until(lambda _: self._turn_over(demo, step), 20.0,
                                  f"the learner's turn after demo {demo} step {step}")

    def play(self, demo: int, actions: list[str], first_step: int = 0) -> None:
        for step, action in enumerate(actions, first_step):
            self.act(demo, step, action)

    def _turn_over(self, demo: int, step: int) -> bool:
        return any(isinstance(m, TurnEnded) and (m.demo, m.step) == (demo, step)
                   for m in self.questions.messages)

    def counts(self) -> tuple[int, int, int]:
        """(model updates, answers, feedback lines) so far."""
        feedback = sum(u.role == "feedback" for u in self.speech.messages)
        return len(self.models.messages), len(self.answers.messages), feedback


def _seq(payload: bytes, seq: int) -> bytes:
    """The same message with `seq` as its sequence number (out of range if negative)."""
    out, n = re.subn(rb'"seq":\d+', f'"seq":{seq}'.encode(), payload, count=1)
    assert n == 1
    return out


def test_malformed_input_is_one_error_each_and_changes_nothing(system, tmp_path):
    s = system
    session = "it3"
    s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED)
    errors = s.collect(session, "error")
    player = Player(s, session)
    task = load_task(TASK_PATH)
    demos = [[task.ids[a] for a in d]
             for d in demonstrations(task, load_user(USER_PATH, task), SEED, DEMOS)]

    # Demonstration 0 in full, then two actions of demonstration 1: no turn is in flight.
    player.send("demo", DemoStarted, demo=0)
    player.play(0, demos[0])
    player.send("demo", DemoEnded, demo=0, actions=len(demos[0]))
    player.send("demo", DemoStarted, demo=1)
    player.play(1, demos[1][:2])

    folded = [m for m in player.models.messages if m.cause == "answer"]
    asked = [m for m in player.questions.messages if isinstance(m, QuestionAsked)]
    assert folded and asked, "the session needs an answered question by now"
    answered = folded[-1].question_id
    qa = asked[-1]
    if qa.kind in ("PFQ", "FFQ", "SFQ"):
        unknown_question = msgspec.structs.replace(qa, question_id="q900", post="pickles")
    else:
        unknown_question = msgspec.structs.replace(qa, question_id="q900",
                                                   choices=[qa.choices[0], "pickles"])
    last_answer = player.answers.payload_of(player.answers.messages[-1])
    k = player.keys
    # From the player's own stream (a message of another stream would be refused for that).
    good_action = encode(ActionObserved(session=session, seq=900, stamp_ns=1,
                                        epoch=player.writer.epoch, demo=1, step=2,
                                        action=demos[1][2]))

    def answer(qid: str) -> bytes:
        return encode(AnswerGiven(session=session, seq=5, stamp_ns=1, epoch=player.writer.epoch,
                                  question_id=qid, answer="no"))

    # (key, payload, the service that must report it or None, words of its reason)
    bad = [
        (k.demo, b"\x00\xff garbage", "learner", "not a valid"),
        (k.demo, good_action, "learner", "$.type"),
        (k.demo, _seq(player.last["demo"], -1), "learner", "$.seq"),
        (k.demo, player.last["demo"], "learner", "duplicate"),
        (k.action, b"{not json", "learner", "not a valid"),
        (k.action, answer(answered), "learner", "$.type"),
        (k.action, _seq(good_action, -1), "learner", "$.seq"),
        (k.action, good_action.replace(demos[1][2].encode(), b"pickles"), "learner", "pickles"),
        (k.action, player.last["action"], "learner", "duplicate"),
        (k.answer, b"", "learner", "not a valid"),
        (k.answer, player.last["demo"], "learner", "$.type"),
        (k.answer, _seq(answer("q900"), -1), "learner", "$.seq"),
        (k.answer, answer("q900"), "learner", "unknown question 'q900'"),
        (k.answer, answer(answered), "learner", f"'{answered}' was already answered"),
        # The dialogue's own last answer again, from the test's Zenoh session: not its
        # stream (docs/architecture.md, "Whose stream").
        (k.answer, last_answer, "learner", "from another component"),
        # The dialogue takes a repeated question silently (a restarted learner may publish
        # one again): no error, no second answer, no second feedback. It comes before an
        # erroring message on its key, which the dialogue then handles after it: when that
        # error is in, the repeat has been handled.
        (k.question, player.questions.payload_of(qa), None, ""),
        (k.question, b"\xff\xfe", "dialogue", "not a question message"),
        (k.question, good_action, "dialogue", "$.type"),
        (k.question, _seq(player.questions.payload_of(qa), -1), "dialogue", "$.seq"),
        (k.question, encode(unknown_question), "dialogue", "pickles"),
        (k.question, b'{"type": "turn_ended"}', "dialogue", "not a question message"),
        (k.question, b"[" * 100_000 + b"]" * 100_000, "dialogue", "not a question message"),
    ]
    expected = [(key, service, words) for key, _, service, words in bad if service]
    before, counts = s.model(session), player.counts()
    # What the test itself publishes on the model and answer keys it also receives.
    mine = {c: sum(_decodes(c, p) for key, p, _, _ in bad if key == getattr(k, c))
            for c in ("model", "answer")}


    for key, payload, _, _ in bad:
        s.bus.publish(key, payload)
    got = errors.wait_until(lambda m: len(m) >= len(expected), 10.0,
                            f"{len(expected)} error reports")

    _match_errors(got, expected)
    after = s.model(session)
    assert after == before  # the same ModelUpdated, seq and all: nothing was published
    # Our own messages come back to our subscribers through the router, maybe after the
    # error reports: wait for them, then nothing more may have come.
    want = (counts[0] + mine["model"], counts[1] + mine["answer"], counts[2])
    player.models.wait_until(lambda _: player.counts()[:2] >= want[:2], 10.0,
                             "our own model and answer messages back")
    assert player.counts() == want

    # The session goes on to its end, and ends where the core ends without the bad input.
    player.play(1, demos[1][2:], first_step=2)
    player.send("demo", DemoEnded, demo=1, actions=len(demos[1]))
    player.send("demo", DemoStarted, demo=2)
    player.play(2, demos[2])
    player.send("demo", DemoEnded, demo=2, actions=len(demos[2]))
    assert_same_model(s.model(session), in_process_session(session, SEED, DEMOS))
    _match_errors(errors.messages, expected)  # and not one more


def _decodes(channel: str, payload: bytes) -> bool:
    try:
        decoder_for(channel).decode(payload)
    except msgspec.DecodeError:
        return False
    return True


def _match_errors(got: list[ErrorReported], expected: list[tuple[str, str, str]]) -> None:
    """Each expected (key, service, words) matched by exactly one report, none left over."""
    left = list(got)
    for key, service, words in expected:
        match = next((e for e in left if e.key == key and e.service == service
                      and words in e.reason), None)
        assert match is not None, (
            f"no report by the {service} about {key} with {words!r}; reports:\n"
            + "\n".join(f"  {e.service} {e.key}: {e.reason}" for e in got)
        )
        left.remove(match)
    assert left == [], "reports not asked for:\n" + "\n".join(
        f"  {e.service} {e.key}: {e.reason}" for e in left)


# -- 4. `taskpref up` stops on SIGINT --------------------------------------------------------


def test_up_stops_cleanly_on_sigint_and_leaves_no_child(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = "up-test"
    up = Proc("up", ["up", "--endpoint", endpoint, "--robot", robot, "--answerer", "virtual",
                     "--snapshot-dir", str(tmp_path / "snapshots"),
                     "--record", str(tmp_path / "up.mcap"),
                     "--dashboard-out", str(tmp_path / "dashboards")], tmp_path / "up.log")
    children: dict[str, int] = {}
    try:
        options = ZenohOptions(connect=(endpoint,), robot=robot, connect_timeout_s=20.0)
        with open_bus(options) as bus:
            wait_for_liveliness(bus, [alive_key(robot, s) for s in
                                      ("learner", "dialogue", "dashboard")], 30.0)
        children = {name: int(pid) for name, pid in
                    re.findall(r"started (\w+) \(pid (\d+)\)", up.output())}
        assert set(children) == {"router", "recorder", "dashboard", "learner", "dialogue"}, (
            up.tail())
        assert pids_mentioning(endpoint), "the children's command lines name the endpoint"

        up.signal(signal.SIGINT)
        code = up.wait(15.0)

        assert code == 0, up.tail()
        alive = [(n, pid) for n, pid in children.items() if _running(pid)]
        assert alive == [], f"children still running: {alive}\n{up.tail()}"
        assert pids_mentioning(endpoint) == []
        for name in children:
            assert f"{name} exited with code 0" in up.output(), up.tail()
        # The recorder was started first and finished its file on the way out.
        finished_mcap(tmp_path / "up.mcap")  # (an AssertionError without a summary)
    finally:
        up.stop()
        for pid in children.values():  # only what this test's `up` started, by pid
            if _running(pid):
                with suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


# -- 5. `taskpref demo` without its viewer --------------------------------------------------


def test_demo_goes_on_without_an_unreachable_dashboard_viewer(tmp_path):
    """The dashboard says once that its viewer is not there; the demo still ends well."""
    endpoint = free_endpoint()
    viewer = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    demo = Proc("demo", ["demo", "--endpoint", endpoint, "--robot", "dash-test", "--demos", "1",
                         "--no-record", "--snapshot-dir", str(tmp_path / "snapshots"),
                         "--dashboard", "connect", "--dashboard-url", viewer],
                tmp_path / "demo.log")
    try:
        assert demo.wait(SESSION_TIMEOUT_S) == 0, demo.tail()
    finally:
        demo.stop()
    output = demo.output()
    lines = [line for line in output.splitlines() if "no Rerun viewer" in line]
    assert len(lines) == 1, demo.tail()
    assert lines[0].endswith(f"dashboard: no Rerun viewer at {viewer}: Connection refused;"
                             " going on without a viewer")
    assert "What I have learned:" in output and "dashboard exited with code 0" in output


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_helpers_compare_models_strictly():
    """assert_same_model fails on the smallest difference (so tests 1-3 can fail)."""
    expected = in_process_session("it1", SEED, 1)
    model = ModelUpdated(
        session="it1", seq=0, stamp_ns=0, cause="action", demo=0, step=0,
        actions=["a"], start_alpha=expected["start_alpha"].tolist(),
        transition_alpha=expected["transition_alpha"].tolist(), start_mean=[1.0],
        transition_mean=[[1.0]], start_entropy=0.0, row_entropy=[0.0], total_entropy=0.0,
        questions_asked=expected["questions_asked"],
    )
    assert_same_model(model, expected)
    nudged = dict(expected, start_alpha=np.nextafter(expected["start_alpha"], np.inf))
    with pytest.raises(AssertionError, match="start alphas differ"):
        assert_same_model(model, nudged)


# -- 5. a dialogue started late ----------------------------------------------------------------


def test_a_dialogue_started_after_a_session_says_none_of_its_lines_again(system, tmp_path):
    """The learner never asks (tau far below any score): each action gets NoQuestion with a
    line, which the first dialogue says. A second dialogue, started after the session, is
    handed those NoQuestions from the learner's cache; it counts them as history (its
    rpc/status) and publishes no Utterance."""
    s = system
    task = load_task(TASK_PATH)
    (demo,) = demonstrations(task, load_user(USER_PATH, task), SEED, 1)
    lines = sum(not task.is_end(a) for a in demo)  # the end action gets no line
    s.start_learner(tmp_path / "snapshots", SEED, "--tau", "-100")
    first = s.start_dialogue(SEED)
    speech = s.collect("s1", "speech")
    _finished(s, s.start_capture("s1", SEED, 1))
    said = speech.wait_until(lambda ms: len(ms) >= lines, SESSION_TIMEOUT_S,
                             "the first dialogue's lines")
    assert {u.role for u in said} == {"no_question"}
    first.stop()
    s.start_dialogue(SEED)
    deadline = time.monotonic() + SESSION_TIMEOUT_S
    status: dict = {}
    while status.get("history", 0) < len(said):  # the cache comes within a heartbeat or so
        assert time.monotonic() < deadline, f"the late dialogue: {status}\n{s.logs()}"
        time.sleep(0.2)
        replies = s.bus.query(rpc_key(s.robot, "status"), timeout_s=2.0)
        status = next((r for r in map(msgspec.json.decode, (p for _, p in replies))
                       if r.get("service") == "dialogue"), {})
    assert speech.messages == said, "the late dialogue said a line of the session again"


# -- 6. a dashboard started again ----------------------------------------------------------


def test_a_dashboard_started_again_never_replaces_a_whole_session_with_cached_messages(
        system, tmp_path):
    """The learner closes the session's publishers after its end (--finished-archive 1);
    the dialogue keeps its own, with their caches (its answers and lines). A dashboard
    started again on the same folder is handed those: the session is joined midway, into
    a .partial file, and the first dashboard's whole recording stays as it was."""
    s, out = system, tmp_path / "dashboards"
    learner = s.start_learner(tmp_path / "snapshots", SEED, "--finished-archive", "1")
    s.start_dialogue(SEED)
    first = s.start_dashboard(out)
    answers = s.collect("s1", "answer")
    _finished(s, s.start_capture("s1", SEED, 1))
    assert answers.messages, "the learner asked nothing: no cached answers to test with"
    learner.wait_for_line("session s1 archived", SESSION_TIMEOUT_S)  # its publishers closed
    assert first.stop() == 0
    whole = (out / "s1.rrd").read_bytes()
    again = s.start_dashboard(out)
    again.wait_for_line("session s1 into", SESSION_TIMEOUT_S)  # the caches: within a heartbeat
    assert again.stop() == 0
    assert "s1 joined midway" in again.output(), again.tail()
    assert (out / "s1.rrd").read_bytes() == whole
    assert sorted(p.name for p in out.iterdir()) == ["s1.partial.rrd", "s1.rrd"]
