"""The learner service's logic on the in-memory bus: scripted sessions, no threads, no network.

A `Rig` is a LearnerService on a MemoryBus with an Inbox in front of it (what run_service
does, minus the thread), a capture writer and a dialogue writer. Every test publishes encoded
messages, drains the inbox into the service and reads back what the learner published.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
from contextlib import nullcontext

import msgspec
import numpy as np
import pytest
from helpers import NotingBus
from taskpref.schemas import keys
from taskpref.schemas.files import (
    default_task_path,
    default_user_paths,
    load_task,
    load_users,
    parse_task,
)
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    SessionConfigured,
    SessionEnded,
    TurnEnded,
    encode,
)
from taskpref.schemas.questions import read_question
from taskpref.services.core import (
    ExactEngine,
    Learner,
    LearnerOptions,
    Strategy,
    Task,
    answer_options,
    word_question,
)
from taskpref.services.core.explain import explain_lines, observed_counts
from taskpref.services.core.selection import TIE
from taskpref.services.kit.bus import MemoryBus, MessageWriter
from taskpref.services.kit.process import serve_process
from taskpref.services.kit.signals import StopSignal
from taskpref.services.kit.worker import Inbox
from taskpref.services.learner import main as learner_main
from taskpref.services.learner import service as service_module
from taskpref.services.learner.config import new_learner
from taskpref.services.learner.service import (
    OUTPUT_CHANNELS,
    LearnerConfig,
    LearnerService,
    session_generators,
)
from taskpref.services.learner.snapshot import read_snapshot, snapshot_path
from taskpref.services.sim import DeterministicTeacher
from taskpref.services.sim.experiment import ground_truth, run_session

ROBOT = "nemo"
TASK = load_task(default_task_path())
USERS = {u.name: u for u in load_users(default_user_paths(), TASK)}
LOGGER = "taskpref.learner"


class FakeClock:
    def __init__(self, now: float = 1000.0):
        self.now = now

    def __call__(self) -> float:
        return self.now


def decode(key: str, payload: bytes) -> Message:
    return keys.decoder_for(key.rsplit("/", 1)[1]).decode(payload)


class Rig:
    """A learner service on a MemoryBus, fed through an Inbox; capture and dialogue writers."""

    def __init__(self, *, bus: MemoryBus | None = None, task: Task = TASK, clock=None,
                 sources: bool = False, **config):
        self.bus = bus or MemoryBus()
        self.clock = clock or FakeClock()
        self.task = task
        self.config = LearnerConfig(robot=ROBOT, **config)
        self.sources = sources  # as over Zenoh: each writer a process of its own, named
        if sources:
            self.capture = MessageWriter(self.bus.client("capture-1"), publisher="capture")
            self.dialogue = MessageWriter(self.bus.client("dialogue-1"), publisher="dialogue")
        else:
            self.capture = MessageWriter(self.bus)
            self.dialogue = MessageWriter(self.bus)
        self.teacher: DeterministicTeacher | None = None
        self.configured: list[SessionConfigured] = []  # kept apart from the other outputs
        self.turn_ends: list[TurnEnded] = []  # kept apart too (tested on their own)
        self.all_outputs: list[Message] = []
        self.start_service()

    def start_service(self) -> LearnerService:
        """A (re)started learner on the same bus; an old one is left deaf."""
        self.service = LearnerService(self.bus, self.task, self.config, clock=self.clock)
        self.inbox = Inbox()
        for key_expr in self.service.subscriptions:
            self.bus.subscribe(key_expr, self.inbox.put, sources=self.sources)
        self.service.serve()
        self._mark = len(self.bus.published)
        return self.service

    # -- inputs ---------------------------------------------------------------------------

    def key(self, session: str, channel: str) -> str:
        return keys.channel_key(ROBOT, session, channel)

    def demo(self, session: str, demo: int, *, ends: bool = False) -> list[Message]:
        message = DemoEnded if ends else DemoStarted
        self.capture.send(self.key(session, "demo"), message, session, demo=demo)
        return self.drain()

    def act(self, session: str, demo: int, step: int, action: str) -> list[Message]:
        self.capture.send(self.key(session, "action"), ActionObserved, session,
                          demo=demo, step=step, action=action)
        return self.drain()

    def answer(self, session: str, question_id: str, answer: str) -> list[Message]:
        self.dialogue.send(self.key(session, "answer"), AnswerGiven, session,
                           question_id=question_id, answer=answer)
        return self.drain()

    def raw(self, key: str, payload: bytes) -> list[Message]:
        self.inbox.put(key, payload)
        return self.drain()

    def drain(self) -> list[Message]:
        """Handle everything queued; return what the learner published meanwhile."""
        self.inbox.drain(self.service)
        return self.new_outputs()

    def new_outputs(self) -> list[Message]:
        """What the learner published since the last call, SessionConfigured and TurnEnded
        put aside (`all_outputs` keeps them)."""
        fresh = self.bus.published[self._mark:]
        self._mark = len(self.bus.published)
        out = [decode(k, p) for k, p in fresh if k.rsplit("/", 1)[1] in OUTPUT_CHANNELS]
        self.all_outputs += out
        self.configured += [m for m in out if isinstance(m, SessionConfigured)]
        self.turn_ends += [m for m in out if isinstance(m, TurnEnded)]
        return [m for m in out if not isinstance(m, SessionConfigured | TurnEnded)]

    # -- a virtual teacher answering over the bus -----------------------------------------

    def teach(self, session: str, teacher: DeterministicTeacher) -> None:
        self.teacher = teacher

        def on_question(key: str, payload: bytes) -> None:
            m = decode(key, payload)
            if isinstance(m, QuestionAsked) and self.teacher is not None:
                self.reply(m)

        self.bus.subscribe(self.key(session, "question"), on_question)

    def reply(self, m: QuestionAsked) -> None:
        answer = self.teacher.answer(read_question(self.task, m))
        self.dialogue.send(self.key(m.session, "answer"), AnswerGiven, m.session,
                           question_id=m.question_id, answer=answer, source="virtual")

    def play(self, session: str, demos: list[list[int]], first_demo: int = 0) -> list[Message]:
        out = []
        for d, demo in enumerate(demos, first_demo):
            out += self.demo(session, d)
            for step, action in enumerate(demo):
                out += self.act(session, d, step, self.task.ids[action])
            out += self.demo(session, d, ends=True)
        return out

    def alphas(self, session: str) -> tuple[np.ndarray, np.ndarray]:
        m = self.service.model(session)
        return m.start, m.transitions


def of(messages, *types):
    return [m for m in messages if isinstance(m, types)]


def warnings_of(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]


def truth_and_demos(user: str, n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    truth = ground_truth(TASK, USERS[user], 200, rng)
    return truth, [USERS[user].demonstrate(TASK, rng) for _ in range(n)]


# -- one question (or none) per action, after the model --------------------------------------


@pytest.mark.parametrize("strategy", ["P", "A", "R", "T"])
def test_each_action_gives_the_model_then_exactly_one_question_or_none(strategy):
    rig = Rig(strategy=strategy, tau=-0.28)
    _, (demo,) = truth_and_demos("classic", 1)
    assert rig.demo("s1", 0) == []
    asked_ids = []
    for step, action in enumerate(demo):
        pending = rig.service.pending_question("s1")
        out = rig.act("s1", 0, step, TASK.ids[action])
        if pending is not None:  # nobody answers here: the new action withdraws it first
            assert isinstance(out[0], QuestionExpired)
            assert (out[0].question_id, out[0].reason) == (pending, "new_action")
            out = out[1:]
        assert [type(m) for m in out[:1]] == [ModelUpdated]
        assert out[0].cause == "action" and (out[0].demo, out[0].step) == (0, step)
        assert len(out) == 2 and isinstance(out[1], QuestionAsked | NoQuestion)
        q = out[1]
        if TASK.is_end(action):
            assert isinstance(q, NoQuestion) and q.reason == "end"
        elif strategy == "P":
            assert isinstance(q, NoQuestion) and q.reason == "passive" and q.pool == []
        elif strategy in ("A", "R"):
            assert isinstance(q, QuestionAsked)
        if isinstance(q, NoQuestion) and q.reason == "threshold":
            assert q.best_score > q.tau == -0.28 and q.line and len(q.pool) > 0
        if isinstance(q, QuestionAsked):
            asked_ids.append(q.question_id)
            core_q = read_question(TASK, q)
            assert q.text == word_question(TASK, core_q)
            assert [(o.answer, o.text) for o in q.options] == answer_options(TASK, core_q)
            assert q.expected == max(q.probabilities, key=q.probabilities.get)
            assert abs(sum(q.probabilities.values()) - 1) < 1e-9
            assert out[0].questions_asked == len(asked_ids)
            assert (q.tau is not None) == (strategy == "T")
            assert (len(q.pool) > 0) == (strategy != "R")
            if q.pool:  # the lowest score, or one tied with it (symmetric questions)
                low = min(s.score for s in q.pool)
                assert q.score in {s.score for s in q.pool}
                assert low <= q.score <= low + TIE * max(1.0, abs(low))
    assert asked_ids == [f"q{n}" for n in range(1, len(asked_ids) + 1)]
    if strategy in ("A", "R"):
        assert len(asked_ids) == len(demo) - 1  # everything but the end action


# -- the bus session is the in-process session, bit for bit ----------------------------------


@pytest.mark.parametrize(
    ("strategy", "user", "alternate"),
    [("A", "classic", False), ("R", "deli", False), ("T", "garden", True), ("A", "stacked", True)],
)
def test_a_session_over_the_bus_equals_run_session(strategy, user, alternate):
    truth, demos = truth_and_demos(user, 3)
    seed, session = 11, "equal-1"
    learner_rng, _ = session_generators(seed, session)
    reference = Learner(TASK, ExactEngine(TASK.memberships), strategy=strategy, tau=-0.28,
                        alternate_families=alternate, options=LearnerOptions.watching(),
                        rng=learner_rng)
    run_session(TASK, truth, demos, reference, DeterministicTeacher(truth, TASK.memberships))

    rig = Rig(strategy=strategy, tau=-0.28, alternate_families=alternate, seed=seed)
    rig.teach(session, DeterministicTeacher(truth, TASK.memberships))
    out = rig.play(session, demos)

    assert of(out, ErrorReported) == [] and of(out, QuestionExpired) == []
    answered = [m for m in of(out, ModelUpdated) if m.cause == "answer"]
    assert len(of(out, QuestionAsked)) == reference.questions_asked
    assert len(answered) == reference.questions_asked  # every answer moved the model
    last = of(out, ModelUpdated)[-1]
    assert np.array_equal(np.array(last.start_alpha), reference.model.start)
    assert np.array_equal(np.array(last.transition_alpha), reference.model.transitions)
    start, transitions = rig.alphas(session)
    assert np.array_equal(start, reference.model.start)
    assert np.array_equal(transitions, reference.model.transitions)
    assert last.questions_asked == reference.questions_asked


def test_session_streams_depend_only_on_the_seed_and_the_session_name():
    a1, e1 = session_generators(5, "s1")
    a2, e2 = session_generators(5, "s1")
    assert a1.integers(1 << 60) == a2.integers(1 << 60)
    assert e1.integers(1 << 60) == e2.integers(1 << 60)
    draws = {(seed, name): session_generators(seed, name)[0].integers(1 << 60)
             for seed in (5, 6) for name in ("s1", "s2", "s", "s10")}
    assert len(set(draws.values())) == len(draws)
    with pytest.raises(ValueError, match="session name"):
        session_generators(5, "bad name")


# -- expiry ------------------------------------------------------------------------------------


def test_a_new_action_expires_the_pending_question_and_its_late_answer_is_refused(caplog):
    rig = Rig(strategy="A")
    rig.demo("s1", 0)
    (q1,) = of(rig.act("s1", 0, 0, "bread"), QuestionAsked)
    out = rig.act("s1", 0, 1, "butter")
    assert [type(m) for m in out] == [QuestionExpired, ModelUpdated, QuestionAsked]
    assert (out[0].question_id, out[0].reason) == (q1.question_id, "new_action")
    assert out[2].question_id == "q2"
    before = rig.alphas("s1")
    (error,) = rig.answer("s1", "q1", q1.expected)
    assert isinstance(error, ErrorReported) and "expired (new_action)" in error.reason
    assert len(warnings_of(caplog)) == 1
    assert all(np.array_equal(a, b) for a, b in zip(before, rig.alphas("s1"), strict=True))
    assert rig.service.pending_question("s1") == "q2"


def test_the_end_of_a_demonstration_expires_the_pending_question():
    rig = Rig(strategy="A")
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    rig.act("s1", 0, 1, "butter")
    out = rig.demo("s1", 0, ends=True)
    assert [(type(m), getattr(m, "question_id", None), m.reason) for m in out] == [
        (QuestionExpired, "q2", "demo_ended"), (NoQuestion, None, "enough")
    ]  # the question phase, which this learner's options leave empty
    assert out[1].phase == "review" and (out[1].demo, out[1].step) == (0, 2)
    assert rig.service.pending_question("s1") is None
    # The interrupted demonstration is not continued: the next action is a start again.
    start_before = rig.alphas("s1")[0].copy()
    rig.demo("s1", 1)
    rig.act("s1", 1, 0, "mayo")
    assert rig.alphas("s1")[0][TASK.index("mayo")] == start_before[TASK.index("mayo")] + 1
    # A new demonstration while a question is pending also withdraws it.
    out = rig.demo("s1", 2)
    assert [(type(m), m.reason) for m in out] == [(QuestionExpired, "demo_ended")]


def test_an_unanswered_question_expires_after_the_timeout():
    clock = FakeClock(1000.0)
    rig = Rig(strategy="A", question_timeout_s=60, clock=clock)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    rig.service.tick(1059.9)
    assert rig.new_outputs() == []
    rig.service.tick(1060.0)
    out = rig.new_outputs()
    assert [(type(m), m.question_id, m.reason) for m in out] == [(QuestionExpired, "q1", "timeout")]
    rig.service.tick(5000.0)
    assert rig.new_outputs() == []
    (error,) = rig.answer("s1", "q1", "either")
    assert isinstance(error, ErrorReported) and "expired (timeout)" in error.reason


def test_a_zero_timeout_never_expires():
    rig = Rig(strategy="A", question_timeout_s=0)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    rig.service.tick(1e12)
    assert rig.new_outputs() == [] and rig.service.pending_question("s1") == "q1"


# -- bad input: one ErrorReported, one warning, nothing changed, the session goes on ----------


def _bad_inputs(rig: Rig, ham_action: tuple[str, bytes], q3: QuestionAsked):
    """name -> (key, payload, error session, words in the reason)."""
    k = rig.key
    capture, dialogue = rig.capture.epoch, rig.dialogue.epoch
    good = ActionObserved(session="s1", seq=99, stamp_ns=1, epoch=capture, demo=0, step=3,
                          action="cheese")
    wrong_answer = next(a for a in ("yes", "either") if a not in {o.answer for o in q3.options})
    return {
        "garbage": (k("s1", "action"), b"\x00\xffgarbage", "s1", "malformed"),
        "not json object": (k("s1", "answer"), b"[1, 2]", "s1", "AnswerGiven"),
        "wrong type for the key": (
            k("s1", "action"),
            encode(AnswerGiven(session="s1", seq=99, stamp_ns=1, epoch=dialogue,
                               question_id="q3", answer="no")),
            "s1", "$.type",
        ),
        "action on the demo key": (k("s1", "demo"), encode(good), "s1", "$.type"),
        "out of range step": (
            k("s1", "action"), encode(good).replace(b'"step":3', b'"step":-1'), "s1", "$.step",
        ),
        "out of range seq": (
            k("s1", "action"), encode(good).replace(b'"seq":99', b'"seq":-5'), "s1", "$.seq",
        ),
        "empty action": (
            k("s1", "action"), encode(good).replace(b'"cheese"', b'""'), "s1", "$.action",
        ),
        "unknown action": (
            k("s1", "action"), encode(good).replace(b'"cheese"', b'"pickles"'), "s1", "pickles",
        ),
        "session differs from the key": (
            k("s1", "action"), encode(good).replace(b'"s1"', b'"s2"'), "s1", "'s2'",
        ),
        "answer the question does not accept": (
            k("s1", "answer"),
            encode(AnswerGiven(session="s1", seq=99, stamp_ns=1, epoch=dialogue, question_id="q3",
                               answer=wrong_answer)),
            "s1", f"got {wrong_answer!r}",
        ),
        "unknown question": (
            k("s1", "answer"),
            encode(AnswerGiven(session="s1", seq=99, stamp_ns=1, epoch=dialogue,
                               question_id="q77", answer="no")),
            "s1", "unknown question 'q77'",
        ),
        "expired question": (
            k("s1", "answer"),
            encode(AnswerGiven(session="s1", seq=99, stamp_ns=1, epoch=dialogue, question_id="q1",
                               answer="either")),
            "s1", "'q1' has expired",
        ),
        "already answered question": (
            k("s1", "answer"),
            encode(AnswerGiven(session="s1", seq=99, stamp_ns=1, epoch=dialogue, question_id="q2",
                               answer="either")),
            "s1", "'q2' was already answered",
        ),
        "duplicate message": (*ham_action, "s1", "duplicate"),
        "replayed older message": (
            k("s1", "action"), encode(good).replace(b'"seq":99', b'"seq":0'), "s1", "duplicate",
        ),
        "a channel the learner does not take": (
            k("s1", "speech"), b'{"type":"utterance"}', "s1", "not 'speech'",
        ),
        "not a channel key": ("taskpref/nemo/s1/extra/action", encode(good), "unknown",
                              "not a taskpref channel key"),
        "bad session chunk": ("taskpref/nemo/bad session/action", encode(good), "unknown",
                              "session name"),
        "another robot": ("taskpref/other/s1/action", encode(good), "unknown", "robot 'other'"),
    }


def _setup_for_bad_inputs(rig: Rig):
    """q1 expired, q2 answered, q3 pending after "ham"."""
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    (q2,) = of(rig.act("s1", 0, 1, "butter"), QuestionAsked)
    assert of(rig.answer("s1", "q2", q2.expected), ModelUpdated)
    (q3,) = of(rig.act("s1", 0, 2, "ham"), QuestionAsked)
    ham = next((k, p) for k, p in reversed(rig.bus.published) if k.endswith("/action"))
    return ham, q3


BAD_INPUTS = [
    "garbage", "not json object", "wrong type for the key", "action on the demo key",
    "out of range step", "out of range seq", "empty action", "unknown action",
    "session differs from the key", "answer the question does not accept", "unknown question",
    "expired question", "already answered question", "duplicate message",
    "replayed older message", "a channel the learner does not take", "not a channel key",
    "bad session chunk", "another robot",
]


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_is_reported_once_changes_nothing_and_the_session_goes_on(case, caplog):
    rig = Rig(strategy="A")
    ham, q3 = _setup_for_bad_inputs(rig)
    cases = _bad_inputs(rig, ham, q3)
    assert sorted(cases) == sorted(BAD_INPUTS)
    key, payload, error_session, words = cases[case]
    before = rig.alphas("s1")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger=LOGGER):
        out = rig.raw(key, payload)

    assert [type(m) for m in out] == [ErrorReported], out
    (error,) = out
    assert error.key == key and error.service == "learner" and words in error.reason
    assert error.session == error_session
    assert rig.bus.published[-1][0] == keys.channel_key(ROBOT, error_session, "error")
    (warning,) = warnings_of(caplog)
    assert key in warning.getMessage()
    after = rig.alphas("s1")
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert rig.service.pending_question("s1") == "q3"

    # The session completes: q3 is still answerable, and the demonstration goes to its end.
    caplog.clear()
    out = rig.answer("s1", "q3", q3.expected)
    out += rig.act("s1", 0, 3, "cheese")
    out += rig.act("s1", 0, 4, "serve")
    out += rig.demo("s1", 0, ends=True)
    assert of(out, ErrorReported) == [] and warnings_of(caplog) == []
    assert [m.cause for m in of(out, ModelUpdated)][:1] == ["answer"]
    ends = [(m.reason, m.phase) for m in of(out, NoQuestion)]
    assert ends[-2:] == [("end", "watching"), ("enough", "review")]


def test_an_internal_failure_rolls_the_session_back_and_is_reported_once(monkeypatch, caplog):
    rig = Rig(strategy="A")
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    before = rig.alphas("s1")
    learner = rig.service._sessions["s1"].learner

    def broken_selection(*args, **kwargs):
        raise FloatingPointError("the engine broke")

    monkeypatch.setattr("taskpref.services.core.learner.score_pool", broken_selection)
    out = rig.act("s1", 0, 1, "butter")
    assert [type(m) for m in out] == [ErrorReported] and "the engine broke" in out[0].reason
    assert out[0].session == "s1" and out[0].key == rig.key("s1", "action")
    after = rig.alphas("s1")
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert rig.service.pending_question("s1") == "q1"  # the failed action did not expire it
    assert rig.service._sessions["s1"].learner is not learner  # rebuilt from the checkpoint
    monkeypatch.undo()
    out = rig.act("s1", 0, 1, "butter")
    assert [type(m) for m in out] == [QuestionExpired, ModelUpdated, QuestionAsked]


# -- snapshots and restarts --------------------------------------------------------------------


@pytest.mark.parametrize(("strategy", "engine"), [("A", "exact"), ("R", "exact"),
                                                  ("R", "montecarlo")])
def test_a_restarted_learner_resumes_its_sessions_bit_for_bit(tmp_path, strategy, engine):
    truth, demos = truth_and_demos("deli", 3, seed=8)
    options = dict(strategy=strategy, seed=4, engine=engine, samples=4000)
    reference = Rig(**options)
    reference.teach("s1", DeterministicTeacher(truth, TASK.memberships))
    reference.play("s1", demos)

    rig = Rig(**options, snapshot_dir=tmp_path)
    rig.teach("s1", DeterministicTeacher(truth, TASK.memberships))
    rig.play("s1", demos[:1])
    # Crash in the middle of demonstration 1, while a question waits for its answer.
    rig.demo("s1", 1)
    for step, action in enumerate(demos[1][:2]):
        rig.act("s1", 1, step, TASK.ids[action])
    rig.teacher = None
    (pending,) = of(rig.act("s1", 1, 2, TASK.ids[demos[1][2]]), QuestionAsked)
    last_model = rig.service._sessions["s1"].last_model
    last_out = rig.bus.published[-2:]  # that action's model and question
    before = rig.alphas("s1")

    rig.start_service()
    rig.service.start()
    # The last outbox again, byte for byte (it may have died in the transport's queue), then
    # the announcement.
    assert rig.bus.published[rig._mark:rig._mark + 2] == last_out
    again_model, again_question, restored = rig.new_outputs()
    assert (again_model, again_question) == (last_model, pending)
    assert isinstance(restored, ModelUpdated) and restored.cause == "restore"
    assert restored.seq == last_model.seq + 1  # the restarted learner carries on numbering
    assert np.array_equal(np.array(restored.transition_alpha), before[1])
    assert rig.service.pending_question("s1") == pending.question_id
    rig.service.start()
    assert rig.new_outputs() == []  # announced once
    # The restarted process says how it learns, once, carrying on the config key's numbers.
    assert [m.seq for m in rig.configured] == [0, 1]

    rig.teacher = DeterministicTeacher(truth, TASK.memberships)
    rig.reply(pending)  # the person answers the question asked before the restart
    assert [m.cause for m in of(rig.drain(), ModelUpdated)] == ["answer"]
    for step, action in enumerate(demos[1][3:], 3):
        rig.act("s1", 1, step, TASK.ids[action])
    rig.demo("s1", 1, ends=True)
    rig.play("s1", demos[2:], first_demo=2)

    for a, b in zip(rig.alphas("s1"), reference.alphas("s1"), strict=True):
        assert np.array_equal(a, b)
    assert (rig.service._sessions["s1"].learner.questions_asked
            == reference.service._sessions["s1"].learner.questions_asked)
    # what it says it saw survives the restart too (the snapshot keeps the counts)
    key = f"taskpref/{ROBOT}/rpc/explain"
    said, reference_said = (json.loads(r.service.query_explain(key, "session=s1"))
                            for r in (rig, reference))
    assert said == reference_said and said["text"].startswith("You started by")


def test_a_restarted_learner_says_where_the_turn_stands_though_nothing_reached_anyone(tmp_path):
    """rpc/session after a restart gives the last turn end and the pending question as they
    were published, from the snapshot: a capture waiting for a turn whose TurnEnded died
    with the process (handed to the transport, never sent) learns from it that it ended."""
    truth, demos = truth_and_demos("deli", 1, seed=8)
    rig = Rig(strategy="A", seed=4, snapshot_dir=tmp_path)
    rig.teach("s1", DeterministicTeacher(truth, TASK.memberships))
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, TASK.ids[demos[0][0]])  # asked and answered: the turn is over
    ended = rig.turn_ends[-1]
    rig.teacher = None
    (pending,) = of(rig.act("s1", 0, 1, TASK.ids[demos[0][1]]), QuestionAsked)
    key = f"taskpref/{ROBOT}/rpc/session"

    def state():
        return json.loads(rig.service.query_session(key, "session=s1"))

    before = state()
    rig.start_service()  # nothing published by the old one is taken into account
    after = state()
    assert after["turn_end"] == before["turn_end"] == json.loads(encode(ended))
    assert after["question"] == before["question"] == json.loads(encode(pending))
    assert after["turn_open"] and (after["demo"], after["step"]) == (0, 1)


def test_each_session_first_says_how_it_is_learned(tmp_path):
    text = default_task_path().read_text()
    rig = Rig(strategy="T", seed=5)
    rig.service.task_toml = text
    rig.act("s1", 0, 0, TASK.ids[0])
    rig.act("s1", 0, 1, TASK.ids[1])
    rig.act("s2", 0, 0, TASK.ids[0])
    first_keys = [k for k, _ in rig.bus.published if k.endswith("/config")]
    assert first_keys == [keys.channel_key(ROBOT, "s1", "config"),
                          keys.channel_key(ROBOT, "s2", "config")]
    s1 = [k for k, _ in rig.bus.published if "/s1/" in k and not k.endswith("/action")]
    assert s1[0].endswith("/config")  # before the session's first model
    (c1, c2) = rig.configured
    assert (c1.session, c1.seq, c2.session, c2.seq) == ("s1", 0, "s2", 0)
    assert c1.config == rig.config.describe() and c1.config["seed"] == 5
    assert c1.config_fingerprint == rig.config.fingerprint()
    assert c1.task == TASK.name and c1.task_toml == text
    assert parse_task(c1.task_toml).ids == TASK.ids
    assert c1.versions["python"] and c1.versions["numpy"] == np.__version__
    # What chose the numeric kernels, for relearning elsewhere (docs/numerics.md).
    assert c1.versions["numba"] and {"cpu", "blas", "numpy_simd", "compiled_for"} <= set(
        c1.machine) and c1.machine["arch"] == platform.machine()


def test_duplicates_are_still_detected_after_a_restart(tmp_path, caplog):
    rig = Rig(strategy="A", snapshot_dir=tmp_path)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    bread = next((k, p) for k, p in reversed(rig.bus.published) if k.endswith("/action"))
    before = rig.alphas("s1")
    rig.start_service()
    out = rig.raw(*bread)
    # the last outbox again (bread's model and question), restore; the duplicate is what a
    # publisher's cache hands a restarted learner: counted, not taken, not reported
    assert [type(m) for m in out] == [ModelUpdated, QuestionAsked, ModelUpdated]
    assert [m.cause for m in of(out, ModelUpdated)] == ["action", "restore"]
    assert rig.service.redelivered == 1
    assert np.array_equal(rig.alphas("s1")[0], before[0])
    rig.clock.now += service_module.REDELIVERY_S + 1  # later, a duplicate is a fault
    (error,) = rig.raw(*bread)
    assert "duplicate" in error.reason and error.key == bread[0]


def test_a_snapshot_holds_the_session_and_is_written_atomically(tmp_path):
    rig = Rig(strategy="A", snapshot_dir=tmp_path, seed=9)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    path = snapshot_path(tmp_path, "s1")
    snap = read_snapshot(path, TASK)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s1.json"]  # no temporary left
    assert snap.session == "s1" and snap.task == "sandwich" and snap.previous == "bread"
    assert snap.pending.question_id == "q1" and snap.questions_asked == 1
    epoch = rig.capture.epoch
    assert snap.windows == {"demo": {"": (epoch, 0)}, "action": {"": (epoch, 0)}}
    assert snap.sent == {"config": 1, "question": 1, "model": 1, "error": 0}
    assert snap.turn_open and snap.demo_open and snap.actions == 1  # q1 is pending
    assert snap.start_alpha[TASK.index("bread")] == 2.0
    assert snap.config["seed"] == 9 and snap.rng.spawn_key[-1] == 0


def test_an_unusable_snapshot_is_reported_once_and_the_session_starts_fresh(tmp_path, caplog):
    (tmp_path / "s1.json").write_bytes(b"{not json")
    with caplog.at_level(logging.INFO, logger=LOGGER):
        rig = Rig(strategy="A", snapshot_dir=tmp_path)
    (record,) = [r for r in caplog.records if r.levelno >= logging.ERROR]
    message = record.getMessage()
    assert str(tmp_path / "s1.json") in message and "starts fresh" in message
    assert rig.service.sessions == []
    assert (tmp_path / "s1.json.unusable").read_bytes() == b"{not json"  # kept for a look
    rig.demo("s1", 0)
    out = rig.act("s1", 0, 0, "bread")
    assert of(out, ModelUpdated)[0].start_alpha[TASK.index("bread")] == 2.0
    assert read_snapshot(tmp_path / "s1.json", TASK).questions_asked == 1


def test_a_snapshot_of_another_task_is_refused(tmp_path, caplog):
    other = Rig(task=Task.synthetic(5), strategy="A", snapshot_dir=tmp_path)
    other.demo("s1", 0)
    other.act("s1", 0, 0, "a0")
    with caplog.at_level(logging.INFO, logger=LOGGER):
        rig = Rig(strategy="A", snapshot_dir=tmp_path)
    (record,) = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert "s1.json" in record.getMessage() and "synthetic-5" in record.getMessage()
    assert rig.service.sessions == []


def test_a_snapshot_with_a_bad_value_is_refused_naming_the_field(tmp_path, caplog):
    rig = Rig(strategy="A", snapshot_dir=tmp_path)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    data = json.loads((tmp_path / "s1.json").read_text())
    data["start_alpha"][0] = -1.0
    (tmp_path / "s1.json").write_text(json.dumps(data))
    with caplog.at_level(logging.INFO, logger=LOGGER):
        Rig(strategy="A", snapshot_dir=tmp_path)
    (record,) = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert "$.start_alpha[0]" in record.getMessage()


# -- queryables ----------------------------------------------------------------------------------


def _query(rig: Rig, selector: str) -> bytes:
    (reply,) = rig.bus.query(selector)
    return reply[1]


def test_the_model_queryable_answers_the_latest_model_or_an_error():
    rig = Rig(strategy="A")
    rig.demo("s1", 0)
    (q1,) = of(rig.act("s1", 0, 0, "bread"), QuestionAsked)
    rig.answer("s1", q1.question_id, q1.expected)
    latest = decode(*rig.bus.messages(rig.key("s1", "model"))[-1])
    reply = msgspec.json.decode(_query(rig, "taskpref/nemo/rpc/model?session=s1"),
                                type=ModelUpdated)
    assert reply == latest and reply.cause == "answer"
    unknown = json.loads(_query(rig, "taskpref/nemo/rpc/model?session=s9"))
    assert "unknown session 's9'" in unknown["error"] and unknown["sessions"] == ["s1"]
    missing = json.loads(_query(rig, "taskpref/nemo/rpc/model"))
    assert "session=<name>" in missing["error"]
    rig.demo("s2", 0)
    assert "no model update yet" in json.loads(
        _query(rig, "taskpref/nemo/rpc/model?session=s2"))["error"]


def test_the_explain_and_status_queryables_answer():
    clock = FakeClock(50.0)
    rig = Rig(strategy="A", clock=clock)
    truth, demos = truth_and_demos("classic", 4)
    rig.teach("s1", DeterministicTeacher(truth, TASK.memberships))
    rig.play("s1", demos)
    rig.teacher = None
    rig.demo("s1", 4)
    (pending,) = of(rig.act("s1", 4, 0, "bread"), QuestionAsked)
    asked = rig.service._sessions["s1"].learner.questions_asked
    assert pending.question_id == f"q{asked}"
    clock.now = 62.5
    explained = json.loads(_query(rig, "taskpref/nemo/rpc/explain?session=s1"))
    assert explained["session"] == "s1"
    # the observed counts, not the posterior mean: 4 demonstrations and this one's start
    assert explained["text"].startswith(
        "You started by taking the bread every time so far (5 of 5).")
    counts = observed_counts(TASK, [*demos, [TASK.index("bread")]])
    assert explained["lines"] == explain_lines(TASK, rig.service.model("s1"), counts)
    assert "error" in json.loads(_query(rig, "taskpref/nemo/rpc/explain?session=nope"))

    status = json.loads(_query(rig, "taskpref/nemo/rpc/status"))
    assert status["service"] == "learner" and status["robot"] == ROBOT
    assert status["uptime_s"] == 12.5
    (s1,) = status["sessions"]
    assert s1 == {"session": "s1", "demo": 4, "step": 0, "questions_asked": asked,
                  "pending": pending.question_id, "finished": False}
    assert status["questions_asked"] == asked
    assert status["pending_questions"] == [{"session": "s1", "question_id": pending.question_id,
                                            "age_s": 12.5}]
    assert status["config"]["strategy"] == "A"


# -- configuration and the process ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("strategy", "X", "strategy"),
        ("criterion", "kl", "criterion"),
        ("engine", "gpu", "engine"),
        ("tau", float("nan"), "tau"),
        ("samples", 1, "samples"),
        ("question_timeout_s", -1.0, "question_timeout_s"),
        ("seed", -3, "seed"),
        ("robot", "two words", "robot name"),
        ("learner_options", "mine",
         "learner_options must be one of default, paper, vocabulary, review, got 'mine'"),
        ("max_live_sessions", True, "max_live_sessions must be an integer >= 1, got True"),
        ("idle_archive_s", float("inf"), "idle_archive_s must be a finite number of seconds"),
        ("finished_archive_s", -1, "finished_archive_s must be a finite number of seconds"),
        ("instance", "", "instance name"),
    ],
)
def test_the_configuration_is_validated_once(field, value, words):
    with pytest.raises(ValueError, match=words):
        LearnerConfig(**{field: value})


def test_the_configuration_keeps_its_values_in_their_plain_form(tmp_path):
    config = LearnerConfig(strategy=Strategy.ACTIVE, tau=-1, question_timeout_s=5,
                           alternate_families=1, snapshot_dir=str(tmp_path), idle_archive_s=60)
    assert (config.strategy, config.tau, config.question_timeout_s) == ("A", -1.0, 5.0)
    assert type(config.tau) is float and config.alternate_families is True
    assert config.snapshot_dir == tmp_path and config.idle_archive_s == 60


def test_command_line_options_become_a_config(tmp_path):
    parser = argparse.ArgumentParser()
    learner_main.add_learner_arguments(parser)
    args = parser.parse_args(["--strategy", "A", "--tau", "-0.5", "--alternate",
                              "--question-timeout", "0", "--snapshot-dir", str(tmp_path),
                              "--seed", "7", "--engine", "montecarlo", "--samples", "5000"])
    config = learner_main.learner_config(args, "robo")
    assert (config.robot, config.strategy, config.tau, config.alternate_families) == (
        "robo", "A", -0.5, True)
    assert (config.question_timeout_s, config.snapshot_dir, config.seed) == (0.0, tmp_path, 7)
    assert (config.engine, config.samples) == ("montecarlo", 5000)
    off = learner_main.learner_config(parser.parse_args(["--no-snapshots"]), "robo")
    assert off.snapshot_dir is None and off.strategy == "T"
    assert off.learner_options == "default"
    wide = learner_main.learner_config(parser.parse_args(["--learner-options", "vocabulary"]),
                                       "robo")
    assert wide.describe()["learner_options"] == "vocabulary"
    options = new_learner(load_task(default_task_path()), wide, "s").options
    assert (options.how_often, options.again, options.review_questions) == (
        True, "repeatable", 0)
    assert options.plausibility_floor > 0 and options.denial_risk < 1
    assert not new_learner(load_task(default_task_path()), off, "s").options.how_often
    with pytest.raises(SystemExit):
        parser.parse_args(["--learner-options", "wide"])
    with pytest.raises(ValueError, match="learner options: samples"):
        learner_main.learner_config(parser.parse_args(["--samples", "1"]), "robo")


def test_the_process_announces_itself_only_after_subscribing(tmp_path):
    bus = NotingBus()
    stop = StopSignal()
    stop.set()  # it stops at once, once it has announced itself
    config = LearnerConfig(robot=ROBOT, snapshot_dir=tmp_path)
    assert serve_process("learner", ROBOT, nullcontext(bus),
                         lambda bus, s, r: learner_main.plan(bus, TASK, config), stop=stop) == 0
    kinds = [kind for kind, _ in bus.calls]
    assert kinds == ["subscribe"] * 3 + ["serve"] * 4 + ["alive"]
    assert bus.tokens == {"taskpref/nemo/alive/learner"}
    assert {k for kind, k in bus.calls if kind == "subscribe"} == {
        "taskpref/nemo/*/demo", "taskpref/nemo/*/action", "taskpref/nemo/*/answer"}


# -- the contract: every turn ends with one TurnEnded; streams; sessions that end -------------


def _turns(messages: list[Message], *, complete: bool = True) -> list[list[Message]]:
    """The learner's outputs cut after each TurnEnded (complete: no turn left open)."""
    turns, current = [], []
    for m in messages:
        current.append(m)
        if isinstance(m, TurnEnded):
            turns.append(current)
            current = []
    if complete:
        assert all(isinstance(m, SessionConfigured) for m in current), current
    return turns


@pytest.mark.parametrize("strategy", ["P", "A", "T"])
def test_every_turn_ends_with_one_turn_end_saying_how(strategy):
    rig = Rig(strategy=strategy, tau=-0.28)
    teacher_answers = {"n": 0}
    _, demos = truth_and_demos("deli", 2)

    def on_question(key, payload):
        m = decode(key, payload)
        if isinstance(m, QuestionAsked):  # answer "I don't know" to every third question
            teacher_answers["n"] += 1
            answer = "dont_know" if teacher_answers["n"] % 3 == 0 else m.expected
            rig.dialogue.send(rig.key("s1", "answer"), AnswerGiven, "s1",
                              question_id=m.question_id, answer=answer)

    rig.bus.subscribe(rig.key("s1", "question"), on_question)
    rig.play("s1", demos)
    rig.drain()
    turns = _turns(rig.all_outputs)
    # one per action, in order, and one to end each demonstration's question phase
    actions = [(d, s) for d, demo in enumerate(demos) for s in range(len(demo) + 1)]
    assert [(t[-1].demo, t[-1].step) for t in turns] == actions
    assert [t[-1].phase for t in turns] == [
        "review" if s == len(demo) else "watching" for demo in demos for s in range(len(demo) + 1)]
    for turn in turns:
        end = turn[-1]
        asked = of(turn, QuestionAsked)
        if not asked:
            assert end.outcome == "no_question" and of(turn, NoQuestion)
            continue
        (q,) = asked
        assert end.question_id == q.question_id
        answers = [m for m in turn if isinstance(m, ModelUpdated) and m.cause == "answer"]
        if end.outcome == "answered":
            assert [m.question_id for m in answers] == [q.question_id]
            assert end.expected == (end.answer == q.expected)
        else:
            assert end.outcome == "dont_know" and answers == []
    if strategy == "P":
        assert {t[-1].outcome for t in turns} == {"no_question"}
    else:
        assert {"answered", "dont_know"} <= {t[-1].outcome for t in turns}


def test_an_expired_question_ends_its_turn_before_the_next_action():
    rig = Rig(strategy="A")
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    rig.act("s1", 0, 1, "butter")
    (first,) = _turns(rig.all_outputs, complete=False)
    assert (first[-1].outcome, first[-1].question_id, first[-1].reason) == (
        "expired", "q1", "new_action")
    assert (first[-1].demo, first[-1].step) == (0, 0)
    assert isinstance(first[-2], QuestionExpired)


def test_rejections_carry_a_machine_readable_code():
    rig = Rig(strategy="A")
    ham, q3 = _setup_for_bad_inputs(rig)
    cases = _bad_inputs(rig, ham, q3)
    codes = {
        "garbage": "malformed", "wrong type for the key": "malformed",
        "session differs from the key": "session_mismatch", "unknown action": "unknown_action",
        "answer the question does not accept": "invalid_answer",
        "unknown question": "unknown_question", "expired question": "question_closed",
        "already answered question": "question_closed", "duplicate message": "duplicate",
        "a channel the learner does not take": "bad_key", "another robot": "bad_key",
    }
    for case, code in codes.items():
        (error,) = rig.raw(*cases[case][:2])
        assert error.code == code, case


def test_a_far_ahead_or_superseded_message_is_refused_and_moves_nothing():
    rig = Rig(strategy="P")
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    far = ActionObserved(session="s1", seq=2**32 - 1, stamp_ns=1, epoch=rig.capture.epoch, demo=0,
                         step=1, action="butter")
    (error,) = rig.raw(rig.key("s1", "action"), encode(far))
    assert error.code == "out_of_window"
    old = ActionObserved(session="s1", seq=5, stamp_ns=1, epoch=rig.capture.epoch - 1, demo=0,
                         step=1, action="butter")
    (error,) = rig.raw(rig.key("s1", "action"), encode(old))
    assert error.code == "superseded"
    stranger = ActionObserved(session="s1", seq=5000, stamp_ns=1, publisher="x", demo=0,
                              step=1, action="butter")
    (error,) = rig.raw(rig.key("s1", "action"), encode(stranger))
    assert error.code == "out_of_window"
    out = rig.act("s1", 0, 1, "butter")  # the real capture goes on: nothing moved
    assert [type(m) for m in out] == [ModelUpdated, NoQuestion]


def test_a_restarted_capture_is_a_new_stream_of_the_same_session():
    rig = Rig(strategy="P")
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    rig.capture = MessageWriter(rig.bus, epoch=rig.capture.epoch + 1)  # counts from 0 again
    out = rig.act("s1", 0, 1, "butter")
    assert [type(m) for m in out] == [ModelUpdated, NoQuestion]
    assert rig.service.session("s1").actions == 2


def _intruder(rig: Rig, source: str, epoch: int) -> MessageWriter:
    """Another component posing as the capture: its name, the epoch given, and the next
    sequence numbers of the real one's keys (all it can see on the bus)."""
    forger = MessageWriter(rig.bus.client(source), publisher="capture", epoch=epoch)
    for channel in ("demo", "action"):
        forger.resume(rig.key("s1", channel), rig.capture.next_seq(rig.key("s1", channel)))
    return forger


def test_a_stranger_under_the_captures_name_and_epoch_is_refused_and_moves_nothing():
    """Without it the real capture's next message would be a duplicate (the session stalls)."""
    rig, reference = Rig(strategy="P", sources=True), Rig(strategy="P", sources=True)
    for r in (rig, reference):
        r.demo("s1", 0)
        r.act("s1", 0, 0, "bread")
    forger = _intruder(rig, "intruder", rig.capture.epoch)
    forger.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    (error,) = rig.drain()
    assert error.code == "not_owner" and "Zenoh session intruder" in error.reason
    assert "Zenoh session capture-1" in error.reason
    for r in (rig, reference):
        assert [type(m) for m in r.act("s1", 0, 1, "butter")] == [ModelUpdated, NoQuestion]
    assert [a.tolist() for a in rig.alphas("s1")] == [a.tolist() for a in reference.alphas("s1")]


def test_a_newer_capture_from_another_component_is_refused_while_the_capture_is_there():
    rig = Rig(strategy="P", sources=True)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    forger = _intruder(rig, "intruder", rig.capture.epoch + 1)
    forger.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    forger.send(rig.key("s1", "demo"), SessionEnded, "s1", demos=1)  # it cannot end it
    errors = rig.drain()
    assert [e.code for e in errors] == ["not_owner", "not_owner"], errors
    assert "is still there" in errors[0].reason
    assert [type(m) for m in rig.act("s1", 0, 1, "butter")] == [ModelUpdated, NoQuestion]
    assert not rig.service.session("s1").finished
    # The capture restarted: its process (and Zenoh session) gone, a new one goes on.
    rig.capture.bus.close()
    rig.capture = MessageWriter(rig.bus.client("capture-2"), publisher="capture",
                                epoch=rig.capture.epoch + 2)
    assert [type(m) for m in rig.act("s1", 0, 2, "ham")] == [ModelUpdated, NoQuestion]
    assert rig.service.session("s1").owners["capture"].source == "capture-2"
    forger.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=3, action="mayo")
    assert [e.code for e in rig.drain()] == ["superseded"]  # an older epoch than the new one


def test_whose_stream_it_is_survives_a_restart_of_the_learner(tmp_path):
    rig = Rig(strategy="P", sources=True, snapshot_dir=tmp_path)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    rig.start_service()
    forger = _intruder(rig, "intruder", rig.capture.epoch)
    forger.send(rig.key("s1", "action"), ActionObserved, "s1", demo=0, step=1, action="ham")
    assert [m.code for m in of(rig.drain(), ErrorReported)] == ["not_owner"]
    assert ModelUpdated in [type(m) for m in rig.act("s1", 0, 1, "butter")]


def test_rpc_session_says_where_the_session_stands():
    rig = Rig(strategy="A")
    rig.demo("s1", 0)
    (q1,) = of(rig.act("s1", 0, 0, "bread"), QuestionAsked)
    where = json.loads(_query(rig, "taskpref/nemo/rpc/session?session=s1"))
    assert (where["demo"], where["step"], where["actions"]) == (0, 0, 1)
    assert where["demo_open"] and where["turn_open"] and where["pending"] == "q1"
    assert where["question"]["question_id"] == "q1" and where["question"]["text"] == q1.text
    assert where["streams"]["action"][""] == {"epoch": rig.capture.epoch, "seq": 0}
    rig.answer("s1", "q1", q1.expected)
    where = json.loads(_query(rig, "taskpref/nemo/rpc/session?session=s1"))
    assert not where["turn_open"] and where["question"] is None
    assert where["turn_end"]["outcome"] == "answered" and where["turn_end"]["step"] == 0
    assert "error" in json.loads(_query(rig, "taskpref/nemo/rpc/session?session=nope"))


def test_a_finished_session_is_archived_not_announced_again_and_can_go_on(tmp_path):
    rig = Rig(strategy="P", snapshot_dir=tmp_path)
    _, demos = truth_and_demos("classic", 1)
    rig.play("s1", demos)
    rig.capture.send(rig.key("s1", "demo"), SessionEnded, "s1", demos=1)
    rig.drain()
    said = json.loads(rig.service.query_explain("", "session=s1"))["lines"]
    rig.start_service()  # a restart: the finished session goes to the archive, unannounced
    rig.service.start()
    assert rig.new_outputs() == [] and rig.service.sessions == []
    assert (tmp_path / "archive" / "s1.json").is_file() and not (tmp_path / "s1.json").exists()
    explained = json.loads(rig.service.query_explain("", "session=s1"))  # the new learner's
    assert explained["lines"] == said  # read from the archive
    out = rig.play("s1", demos, first_demo=1)  # resumed another day: more demonstrations
    assert of(out, ModelUpdated) and rig.service.session("s1").demos_ended == 2
    assert (tmp_path / "s1.json").is_file() and not (tmp_path / "archive" / "s1.json").exists()


def test_live_sessions_are_bounded_and_the_oldest_comes_back_from_the_archive(tmp_path):
    rig = Rig(strategy="P", snapshot_dir=tmp_path, max_live_sessions=2)
    for name in ("a", "b", "c"):
        rig.demo(name, 0)
        rig.act(name, 0, 0, "bread")
    assert rig.service.sessions == ["b", "c"]
    assert (tmp_path / "archive" / "a.json").is_file()
    rig.act("a", 0, 1, "butter")  # comes back where it was
    assert rig.service.sessions == ["c", "a"]
    assert rig.service.session("a").actions == 2


def test_idle_sessions_are_archived(tmp_path):
    clock = FakeClock(0.0)
    rig = Rig(strategy="P", snapshot_dir=tmp_path, idle_archive_s=600, clock=clock)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    clock.now = 599.0
    rig.service.tick(clock.now)
    assert rig.service.sessions == ["s1"]
    clock.now = 700.0
    rig.service.tick(clock.now)
    assert rig.service.sessions == [] and (tmp_path / "archive" / "s1.json").is_file()


def test_a_flood_of_rejections_writes_no_snapshot(tmp_path, monkeypatch):
    rig = Rig(strategy="P", snapshot_dir=tmp_path)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    writes = []
    monkeypatch.setattr("taskpref.services.learner.store.write_snapshot",
                        lambda path, data: writes.append(path))
    for _ in range(200):
        rig.raw(rig.key("s1", "action"), b"garbage")
    assert writes == [] and rig.service.rejected == 200


def _calls(monkeypatch, name: str) -> list:
    """What the service's `name` returns from now on, each call's result in order."""
    real, results = getattr(service_module, name), []

    def recording(*args, **kwargs):
        results.append(real(*args, **kwargs))
        return results[-1]

    monkeypatch.setattr(service_module, name, recording)
    return results


@pytest.mark.parametrize("folder", [True, False])
def test_a_change_makes_one_snapshot_encoded_once_and_a_rejection_none(tmp_path, monkeypatch,
                                                                       folder):
    """Each change of a session is snapshotted once: the snapshot is its checkpoint (what a
    failed message rolls back to) and, with a snapshot directory, encoded once into its file
    (laid out one field a line); in memory only nothing is encoded."""
    rig = Rig(strategy="A", snapshot_dir=tmp_path if folder else None)
    rig.demo("s1", 0)  # the session starts (its first checkpoint) and a demonstration
    made, encoded = _calls(monkeypatch, "to_snapshot"), _calls(monkeypatch, "encode_snapshot")
    (asked,) = of(rig.act("s1", 0, 0, "bread"), QuestionAsked)
    assert len(made) == 1 and len(encoded) == (1 if folder else 0)
    assert rig.service.session("s1").checkpoint is made[0]
    path = snapshot_path(tmp_path, "s1")
    if folder:
        assert path.read_bytes() == msgspec.json.format(encoded[0], indent=1) + b"\n"
        assert read_snapshot(path, TASK) == made[0]
    rig.raw(rig.key("s1", "action"), b"garbage")
    assert len(made) == 1  # a rejection changes nothing
    rig.answer("s1", asked.question_id, asked.expected)
    assert len(made) == 2 and len(encoded) == (2 if folder else 0)
    assert not folder or path.read_bytes() == msgspec.json.format(encoded[1], indent=1) + b"\n"


def test_new_sessions_open_at_a_bounded_rate_per_publisher_and_in_all(tmp_path):
    """A flood of new session names from one publisher: its burst opens, the rest is refused
    (too_many_sessions, counted) and leaves no session or snapshot; another publisher still
    opens one; a session that runs goes on."""
    clock = FakeClock(0.0)
    rig = Rig(strategy="P", sources=True, snapshot_dir=tmp_path, new_sessions_per_s=2.0,
              clock=clock)
    rig.demo("real", 0)
    flooder = MessageWriter(rig.bus.client("flooder"), publisher="capture")
    for i in range(40):
        flooder.send(rig.key(f"junk-{i}", "demo"), DemoStarted, f"junk-{i}", demo=0)
    errors = of(rig.drain(), ErrorReported)
    assert len(errors) == 40 - 8 and {e.code for e in errors} == {"too_many_sessions"}
    assert "at most 2 new sessions a second from one publisher" in errors[0].reason
    assert len(rig.service.sessions) == 1 + 8  # "real" and the flooder's burst of 4 s
    assert len(list(tmp_path.glob("*.json"))) == 1 + 8
    status = json.loads(rig.service.query_status("k", ""))
    assert status["new_sessions"]["refused"] == 32 and status["new_sessions"]["admitted"] == 9
    assert ModelUpdated in [type(m) for m in rig.act("real", 0, 0, "bread")]
    other = MessageWriter(rig.bus.client("other"), publisher="capture")
    other.send(rig.key("fresh", "demo"), DemoStarted, "fresh", demo=0)
    assert of(rig.drain(), ErrorReported) == [] and "fresh" in rig.service.sessions
    clock.now += 1.0  # two more a second from the flooder
    for i in range(40, 43):
        flooder.send(rig.key(f"junk-{i}", "demo"), DemoStarted, f"junk-{i}", demo=0)
    assert len(of(rig.drain(), ErrorReported)) == 1


def test_a_new_session_whose_first_message_is_refused_is_not_kept(tmp_path):
    rig = Rig(strategy="P", snapshot_dir=tmp_path)
    (error,) = of(rig.answer("nothing", "q-1", "yes"), ErrorReported)  # asked nothing
    assert error.code == "unknown_question" and error.session == "unknown"
    assert rig.service.sessions == [] and list(tmp_path.glob("*.json")) == []


def test_a_live_sessions_messages_go_ahead_of_a_flood_of_new_names():
    rig = Rig(strategy="P", sources=True)
    rig.demo("real", 0)
    lanes_inbox = Inbox(lanes=rig.service.lanes)
    flooder = MessageWriter(rig.bus.client("flooder"), publisher="capture")
    for key_expr in rig.service.subscriptions:
        rig.bus.subscribe(key_expr, lanes_inbox.put, sources=True)
    for i in range(50):
        flooder.send(rig.key(f"junk-{i}", "demo"), DemoStarted, f"junk-{i}", demo=0)
    rig.capture.send(rig.key("real", "action"), ActionObserved, "real", demo=0, step=0,
                     action="bread")
    key, payload, source = lanes_inbox.get(0.0)
    assert key == rig.key("real", "action") and source == "capture-1"
    assert all(lanes_inbox.get(0.0)[0] != rig.key("real", "action") for _ in range(50))


def test_a_malformed_query_is_one_counted_line_and_an_unknown_session_none(caplog):
    rig = Rig(strategy="P")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        no_session = json.loads(rig.service.query_model("k", "sessio=x"))
        unknown = json.loads(rig.service.query_model("k", "session=nobody"))
    assert "session=<name>" in no_session["error"] and "unknown session" in unknown["error"]
    assert len(warnings_of(caplog)) == 1 and "sessio=x" in warnings_of(caplog)[0].getMessage()
    assert json.loads(rig.service.query_status("k", ""))["malformed_queries"] == 1


def test_a_restarted_learner_takes_what_the_publishers_cached_as_such(tmp_path, caplog):
    """The capture's cache handed to a restarted learner: duplicates, not reported (counted,
    one line); a duplicate once REDELIVERY_S is over is reported again."""
    clock = FakeClock(0.0)
    rig = Rig(strategy="P", sources=True, snapshot_dir=tmp_path, clock=clock)
    rig.demo("s1", 0)
    rig.act("s1", 0, 0, "bread")
    cached = [(k, p) for k, p in rig.bus.published if k.endswith(("/demo", "/action"))]
    rig.start_service()
    with caplog.at_level(logging.INFO, logger=LOGGER):
        for key, payload in cached:
            rig.inbox.put(key, payload, "capture-1")
        assert of(rig.drain(), ErrorReported) == []
    assert json.loads(rig.service.query_status("k", ""))["redelivered_after_restart"] == 2
    assert sum("taken as such" in r.getMessage() for r in caplog.records) == 1
    clock.now += service_module.REDELIVERY_S + 1
    rig.inbox.put(*cached[-1], "capture-1")
    assert [e.code for e in of(rig.drain(), ErrorReported)] == ["duplicate"]
