"""The question phase after a demonstration, in the learner's session machine (no bus).

After DemoEnded the learner asks about any step of the demonstration just seen, one question
per turn, numbered on from its actions; the phase ends with a turn that asks nothing (or
whose question expires). The session must learn exactly what the core learner learns when
`simulate` drives it (observe, answer, review, answer, next demonstration), survive a
snapshot in the middle of the phase, and end the phase at once for a learner whose options
ask nothing after a demonstration.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_user
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    TurnEnded,
)
from taskpref.services.capture.sources import demonstrations
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.learner.config import LearnerConfig, new_learner
from taskpref.services.learner.session import LearnerSession
from taskpref.services.learner.snapshot import SessionSnapshot
from taskpref.services.learner.store import from_snapshot, to_snapshot
from taskpref.services.sim.experiment import run_session

SESSION = "phase"


@pytest.fixture(scope="module")
def task():
    return load_task(default_task_path())


@pytest.fixture(scope="module")
def user(task):
    return load_user(default_user_paths()[0], task)


class Person:
    """A capture and a virtual person talking to one LearnerSession: every output kept."""

    def __init__(self, task, user, config: dict, seed: int = 3):
        self.config = LearnerConfig(robot="r", **config)
        self.session = LearnerSession(SESSION, new_learner(task, self.config, SESSION))
        self.teacher = VirtualTeacher(task, user, seed)
        self.task = task
        self.seq = {"demo": 0, "action": 0, "answer": 0}
        self.out: list = []
        self.now = 0.0

    def send(self, channel: str, kind, **fields) -> list:
        message = kind(session=SESSION, seq=self.seq[channel], stamp_ns=1, publisher=channel,
                       epoch=1, **fields)
        tau = self.config.tau if self.config.strategy == "T" else None
        out = self.session.take(channel, message, self.now, tau=tau, criterion="entropy")
        self.seq[channel] += 1
        self.out += out
        return out

    def answer_all(self, out: list) -> None:
        """Answer every question the outputs ask, and the ones the answers ask in turn."""
        while asked := [f for _, kind, f in out if kind is QuestionAsked]:
            q = self.session.pending.question
            out = self.send("answer", AnswerGiven, question_id=asked[-1]["question_id"],
                            answer=self.teacher.answer(q), source="virtual")

    def demonstrate(self, demo: int, actions: list[int], *, end: bool = True) -> None:
        self.send("demo", DemoStarted, demo=demo)
        for step, a in enumerate(actions):
            self.answer_all(self.send("action", ActionObserved, demo=demo, step=step,
                                      action=self.task.ids[a]))
        if end:
            self.answer_all(self.send("demo", DemoEnded, demo=demo, actions=len(actions)))


def _simulated(task, user, config: dict, demos: list[list[int]], seed: int = 3):
    """The core learner driven as `simulate` drives it (run_session), answered by the same
    teacher; the next demonstration begun, as the session does when a phase ends."""
    learner = new_learner(task, LearnerConfig(robot="r", **config), SESSION)
    teacher = VirtualTeacher(task, user, seed)
    run_session(task, teacher.truth, demos, learner, teacher)
    learner.begin_demonstration()
    return learner


def _of(out, *kinds):
    return [(kind, f) for _, kind, f in out if kind in kinds]


@pytest.mark.parametrize("strategy", ["A", "T", "R"])
def test_the_live_phase_learns_what_simulate_learns(task, user, strategy):
    config = dict(strategy=strategy, learner_options="review", tau=-0.05)
    demos = demonstrations(task, user, 5, 3)
    person = Person(task, user, config)
    for n, demo in enumerate(demos):
        person.demonstrate(n, demo)
    core = _simulated(task, user, config, demos)
    assert np.array_equal(person.session.learner.model.transitions, core.model.transitions)
    assert np.array_equal(person.session.learner.model.start, core.model.start)
    assert person.session.learner.questions_asked == core.questions_asked
    phase = [f for kind, f in _of(person.out, QuestionAsked) if f.get("phase") == "review"]
    if strategy != "T":
        assert phase, "the learner asked nothing after its demonstrations"


def test_the_phase_turns_follow_the_demonstration_and_end_with_no_question(task, user):
    person = Person(task, user, dict(strategy="A", learner_options="review"))
    demo = demonstrations(task, user, 5, 1)[0]
    person.demonstrate(0, demo, end=False)
    out = person.send("demo", DemoEnded, demo=0, actions=len(demo))
    (asked,) = [f for kind, f in _of(out, QuestionAsked)]
    assert (asked["demo"], asked["step"], asked["phase"]) == (0, len(demo), "review")
    assert person.session.describe()["review"] == len(demo)
    assert person.session.turn_open and not person.session.demo_open
    person.answer_all(out)
    turns = [f for kind, f in _of(person.out, TurnEnded) if f.get("phase") == "review"]
    assert [t["step"] for t in turns] == list(range(len(demo), len(demo) + len(turns)))
    assert [t["outcome"] for t in turns[:-1]] == ["answered"] * (len(turns) - 1)
    assert turns[-1]["outcome"] == "no_question"
    (end,) = [f for kind, f in _of(person.out, NoQuestion) if f.get("phase") == "review"]
    assert end["step"] == turns[-1]["step"] and end["reason"] in ("enough", "empty_pool")
    assert len(turns) - 1 <= person.session.learner.options.review_questions
    assert person.session.describe()["review"] is None and not person.session.turn_open
    # the next demonstration starts a chain: its first action is a start
    before = person.session.learner.model.start.sum()
    person.send("demo", DemoStarted, demo=1)
    person.send("action", ActionObserved, demo=1, step=0, action=task.ids[demo[0]])
    assert person.session.learner.model.start.sum() == before + 1


@pytest.mark.parametrize("options", ["default", "paper", "vocabulary"])
def test_a_learner_asking_nothing_after_a_demonstration_ends_the_phase_at_once(
        task, user, options):
    person = Person(task, user, dict(strategy="A", learner_options=options))
    demo = demonstrations(task, user, 5, 1)[0]
    person.demonstrate(0, demo, end=False)
    out = person.send("demo", DemoEnded, demo=0, actions=len(demo))
    kinds = [(kind, f.get("phase"), f.get("outcome"), f.get("reason")) for kind, f in
             _of(out, QuestionAsked, NoQuestion, TurnEnded)]
    assert kinds == [(NoQuestion, "review", None, "enough"),
                     (TurnEnded, "review", "no_question", None)]


def test_a_phase_question_left_unanswered_expires_and_ends_the_phase(task, user):
    person = Person(task, user, dict(strategy="A", learner_options="review"))
    demo = demonstrations(task, user, 5, 1)[0]
    person.demonstrate(0, demo, end=False)
    out = person.send("demo", DemoEnded, demo=0, actions=len(demo))
    (asked,) = [f for kind, f in _of(out, QuestionAsked)]
    assert person.session.expire_if_due(10.0, 60.0) == []
    out = person.session.expire_if_due(100.0, 60.0)
    assert [k for _, k, _ in out] == [QuestionExpired, TurnEnded]
    assert out[1][2]["outcome"] == "expired" and out[1][2]["phase"] == "review"
    assert out[1][2]["step"] == asked["step"]
    assert person.session.pending is None and person.session.learner.previous is None


def test_an_action_during_the_phase_withdraws_its_question(task, user):
    """A capture that does not wait for the phase (`--no-wait`) goes on: the phase ends."""
    person = Person(task, user, dict(strategy="A", learner_options="review"))
    demos = demonstrations(task, user, 5, 2)
    person.demonstrate(0, demos[0], end=False)
    person.send("demo", DemoEnded, demo=0, actions=len(demos[0]))
    out = person.send("action", ActionObserved, demo=1, step=0, action=task.ids[demos[1][0]])
    expired = [f for kind, f in _of(out, TurnEnded)][0]
    assert (expired["outcome"], expired["phase"], expired["demo"]) == ("expired", "review", 0)
    assert [f["cause"] for kind, f in _of(out, ModelUpdated)] == ["action"]


def test_a_session_restored_in_the_middle_of_the_phase_goes_on_as_if_never_stopped(task, user):
    config = dict(strategy="A", learner_options="review")
    demos = demonstrations(task, user, 5, 2)
    straight, restored = Person(task, user, config), Person(task, user, config)
    for person in (straight, restored):
        person.demonstrate(0, demos[0], end=False)
        person.send("demo", DemoEnded, demo=0, actions=len(demos[0]))
    # both now wait for the answer to the phase's first question
    snap = to_snapshot(restored.session, task_fingerprint="t", config_fingerprint="c",
                       config={}, sent={}, saved_ns=1)
    snap = msgspec.json.decode(msgspec.json.encode(snap), type=SessionSnapshot)
    assert snap.pending is not None and snap.pending.review
    restored.session = from_snapshot(snap, new_learner(task, restored.config, SESSION), 0.0)
    for person in (straight, restored):
        person.answer_all([("question", QuestionAsked, {"question_id": person.session.pending
                                                         .question_id})])
        person.demonstrate(1, demos[1])
    a, b = straight.session.learner.model, restored.session.learner.model
    assert np.array_equal(a.transitions, b.transitions) and np.array_equal(a.start, b.start)
    phase = lambda p: [(f["step"], f["outcome"]) for kind, f in _of(p.out, TurnEnded)  # noqa: E731
                       if f.get("phase") == "review"]
    assert phase(restored)[-3:] == phase(straight)[-3:]
