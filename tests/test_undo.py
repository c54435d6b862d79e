"""Taking the last action back (ActionRetracted) in the learner's session, without a bus.

The session that saw a mistaken action and then its retraction, before its question was
answered or after, must from then on be the session that never saw it: the same model bit
for bit, the same questions asked, the same next turns (learners A, R and T, the exact and
the Monte Carlo engines, so every random stream counts). What cannot be taken back is
refused with its reason, the session unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest
from taskpref.schemas.files import default_task_path, load_task
from taskpref.schemas.messages import (
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ErrorCode,
    ModelUpdated,
    QuestionAsked,
    QuestionExpired,
    TurnEnded,
)
from taskpref.services.core import TaskModel
from taskpref.services.learner.config import LearnerConfig, new_learner
from taskpref.services.learner.session import LearnerSession, Refused

SESSION = "s"
CONFIGS = [dict(strategy="A"), dict(strategy="R"), dict(strategy="T", tau=0.0),
           dict(strategy="A", engine="montecarlo", samples=200)]


@pytest.fixture(scope="module")
def task():
    return load_task(default_task_path())


class Feed:
    """A capture and a person talking to one LearnerSession: every output kept."""

    def __init__(self, task, config: dict):
        cfg = LearnerConfig(robot="r", **config)
        self.session = LearnerSession(SESSION, new_learner(task, cfg, SESSION),
                                      counts=TaskModel(np.zeros(task.k),
                                                             np.zeros((task.k, task.k))))
        self.tau = cfg.tau if cfg.strategy == "T" else None
        self.seq = {"demo": 0, "action": 0, "answer": 0}
        self.out: list = []
        self.demo, self.step = 0, 0

    def send(self, channel: str, kind, **fields):
        message = kind(session=SESSION, seq=self.seq[channel], stamp_ns=1, publisher=channel,
                       epoch=1, **fields)
        out = self.session.take(channel, message, 0.0, tau=self.tau, criterion="entropy")
        self.seq[channel] += 1
        self.out += out
        return out

    def start(self):
        self.send("demo", DemoStarted, demo=self.demo)

    def act(self, action: str, answer: str | None = None):
        out = self.send("action", ActionObserved, demo=self.demo, step=self.step, action=action)
        self.step += 1
        asked = [f for _, kind, f in out if kind is QuestionAsked]
        if asked and answer is not None:
            q = asked[0]
            chosen = answer if answer in [o.answer for o in q["options"]] else \
                q["options"][0].answer
            out += self.send("answer", AnswerGiven, question_id=q["question_id"], answer=chosen,
                             source="virtual")
        return out

    def retract(self, action: str):
        self.step -= 1
        return self.send("action", ActionRetracted, demo=self.demo, step=self.step,
                         action=action)

    def end(self):
        self.send("demo", DemoEnded, demo=self.demo, actions=self.step)
        self.demo, self.step = self.demo + 1, 0

    def model(self) -> dict:
        return self.session.model_fields("action")


def _models(out) -> list[dict]:
    return [f for _, kind, f in out if kind is ModelUpdated]


def _same_model(a: dict, b: dict) -> None:
    for key in ("start_alpha", "transition_alpha", "questions_asked", "total_entropy",
                "predicted_next", "explanation"):
        assert a[key] == b[key], key


DEMO = ["bread", "butter", "ham", "cheese", "serve"]


def _teach(feed: Feed, mistakes: dict[int, tuple[str, bool]]) -> None:
    """Two demonstrations of DEMO, answering every question; mistakes: before DEMO's action n
    the mistaken action, taken back before (False) or after (True) its question's answer."""
    for _ in range(2):
        feed.start()
        for n, action in enumerate(DEMO):
            if n in mistakes and feed.demo == 0:
                wrong, after = mistakes[n]
                feed.act(wrong, "yes" if after else None)
                feed.retract(wrong)
            feed.act(action, "yes")
        feed.end()


@pytest.mark.parametrize("config", CONFIGS, ids=[str(c) for c in CONFIGS])
def test_a_retracted_action_leaves_the_session_that_never_saw_it(task, config):
    clean, undone = Feed(task, config), Feed(task, config)
    _teach(clean, {})
    _teach(undone, {1: ("ham", False), 3: ("mayo", True)})
    _same_model(undone.model(), clean.model())
    assert any(m["cause"] == "retracted" for m in _models(undone.out))

    def second_demo(feed):  # every update and question after the mistakes, in turn
        return [(kind.__name__, f.get("cause"), f.get("step"), f.get("transition_alpha"),
                 f.get("text")) for _, kind, f in feed.out
                if kind in (ModelUpdated, QuestionAsked) and f.get("demo") == 1]

    assert second_demo(undone) == second_demo(clean) and second_demo(clean)


def test_a_retraction_withdraws_its_question_and_ends_its_turn(task):
    feed = Feed(task, dict(strategy="A"))
    feed.start()
    feed.act("bread", "yes")
    before = feed.model()
    out = feed.act("ham")  # asked, not answered
    (asked,) = [f for _, kind, f in out if kind is QuestionAsked]
    out = feed.retract("ham")
    kinds = [kind for _, kind, _ in out]
    assert kinds == [QuestionExpired, ModelUpdated, TurnEnded]
    assert out[0][2] == dict(question_id=asked["question_id"], reason="retracted")
    assert out[1][2]["cause"] == "retracted"
    _same_model(out[1][2], before)
    end = out[2][2]
    assert (end["demo"], end["step"], end["outcome"], end["question_id"]) == (
        0, 1, "retracted", asked["question_id"])
    assert feed.session.describe()["actions"] == 1 and not feed.session.turn_open
    # the next question gets an id of its own, not the withdrawn one's
    out = feed.act("butter")
    ids = [f["question_id"] for _, kind, f in out if kind is QuestionAsked]
    assert ids and ids[0] != asked["question_id"]


@pytest.mark.parametrize(("what", "why"), [
    ("twice", "nothing can be taken back now"),
    ("another", "the last action is 'butter'"),
    ("after the end", "nothing can be taken back now"),
])
def test_what_cannot_be_taken_back_is_refused_and_changes_nothing(task, what, why):
    feed = Feed(task, dict(strategy="P"))
    feed.start()
    feed.act("bread")
    feed.act("butter")
    target = "bread"  # at step 1 ("another"), at step 0 ("twice")
    if what == "twice":
        feed.retract("butter")
    elif what == "after the end":
        feed.act("serve")
        feed.end()
        feed.demo, feed.step, target = 0, 3, "serve"
    before = (feed.model(), feed.session.describe())
    with pytest.raises(Refused) as info:
        feed.retract(target)
    assert info.value.code == ErrorCode.NOT_RETRACTABLE
    assert why in info.value.reason
    after = feed.session.describe()
    assert feed.model() == before[0]
    assert {k: v for k, v in after.items() if k != "streams"} == {
        k: v for k, v in before[1].items() if k != "streams"}
    assert np.isfinite(feed.model()["total_entropy"])
