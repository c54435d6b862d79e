"""The person's page, its logic on the in-memory bus with the real learner service.

`Teaching` holds the real capture and dialogue services fed by the page's presses
(their `WebActions`, `WebAnswerer`); the learner is the real `LearnerService`. The page itself, in
a real browser against real processes, is tests/test_ui_browser.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from taskpref.schemas.keys import SessionKeys, channel_key, decoder_for
from taskpref.schemas.messages import (
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    Message,
    SessionEnded,
    Utterance,
)
from taskpref.services.capture import CaptureConfig, CaptureService, Press, Signal, WebActions
from taskpref.services.core.explain import explain_lines
from taskpref.services.dialogue import DialogueConfig, DialogueService, WebAnswerer
from taskpref.services.dialogue.speech import SilentSpeaker
from taskpref.services.dialogue.voice import AtOnce
from taskpref.services.kit.bus import MemoryBus
from taskpref.services.kit.worker import Inbox
from taskpref.services.learner.service import LearnerConfig, LearnerService
from taskpref.services.ui.commands import (
    Answer,
    CommandError,
    End,
    Explain,
    Perform,
    Start,
    Undo,
    decode_command,
)
from taskpref.services.ui.teaching import Phase, Teaching
from taskpref.services.ui.texts import PageTexts

ROBOT = "r1"
SESSION = "s1"
KEYS = SessionKeys(ROBOT, SESSION)


class Rig:
    """The learner service and a Teaching on one in-memory bus; `settle` does what the
    workers would until nothing is left to do."""

    def __init__(self, task, bus: MemoryBus | None = None, learner=None, demos: int = 2,
                 texts: PageTexts | None = None):
        self.task = task
        self.bus = bus or MemoryBus()
        if learner is None:
            learner = LearnerService(self.bus, task, LearnerConfig(robot=ROBOT, strategy="A"))
            learner.serve()
            learner_inbox = Inbox()
            for key_expr in learner.subscriptions:
                self.bus.subscribe(key_expr, learner_inbox.put)
            learner = (learner, learner_inbox)
        self.learner, self.learner_inbox = learner
        self.actions = WebActions(task)
        self.answerer = WebAnswerer()
        capture = CaptureService(
            CaptureConfig(robot=ROBOT, session=SESSION, task=task, source="web",
                          demonstrations=demos), self.bus, self.actions,
            clock=lambda: self.now)
        dialogue = DialogueService(
            DialogueConfig(robot=ROBOT, task=task, answerer="web", speech=False,
                           session=SESSION), self.bus, self.answerer, AtOnce(SilentSpeaker()))
        self.shown: list[dict] = []
        self.teaching = Teaching(task, self.bus, capture, self.actions, dialogue,
                                 self.answerer, texts or PageTexts(),
                                 show=self.shown.append)
        self.inbox = Inbox()
        for key_expr in self.teaching.subscriptions():
            self.bus.subscribe(key_expr, self.inbox.put)
        self.now = 0.0

    @property
    def page(self) -> dict:
        return self.teaching.page()

    def settle(self, *, learner: bool = True, quiet_s: float = 2.0) -> dict:
        """Tick and deliver until nothing happened for quiet_s of the capture's clock (its
        polls of the learner are a second apart)."""
        quiet = 0.0
        for _ in range(10_000):
            self.now += 0.05
            self.teaching.tick(self.now)
            n = self.inbox.drain(self.teaching)
            if learner:
                n += self.learner_inbox.drain(self.learner)
            quiet = quiet + 0.05 if n == 0 else 0.0
            if quiet >= quiet_s:
                return self.page
        raise AssertionError("never went quiet")

    def press(self, command) -> dict:
        self.teaching.commands.put(command)
        return self.settle()

    def act(self, action: str) -> dict:
        p = self.page
        return self.press(Perform(demo=p["demo"], step=p["step"], action=action))

    def answer_all(self, choose) -> dict:
        while (p := self.page)["phase"] == Phase.QUESTION:
            self.press(Answer(question_id=p["question"]["id"], answer=choose(p["question"])))
        return self.page


def decoded(bus: MemoryBus, channel: str) -> list[Message]:
    return [decoder_for(channel).decode(p) for _, p in bus.messages(channel_key(ROBOT, SESSION,
                                                                                channel))]


def first(question: dict) -> str:
    return question["options"][0]["answer"]


def test_a_session_taught_on_the_page_publishes_what_the_capture_and_dialogue_publish(task):
    rig = Rig(task)
    assert rig.page["phase"] == Phase.CONNECTING
    rig.teaching.start()
    assert rig.settle()["phase"] == Phase.READY

    p = rig.press(Start(demo=0, step=0))
    assert p["phase"] == Phase.DEMONSTRATING
    assert [type(m) for m in decoded(rig.bus, "demo")] == [DemoStarted]  # at the press
    given: list[tuple[str, str]] = []
    dont_know_once = iter(["dont_know"])

    def choose(q):
        answer = next(dont_know_once, None) or first(q)
        given.append((q["id"], answer))
        return answer

    for demo in (["bread", "butter", "ham"], ["bread", "mayo", "salami", "cheese"]):
        if rig.page["phase"] == Phase.READY:
            rig.press(Start(demo=rig.page["demo"], step=0))
        for action in demo:
            rig.act(action)
            rig.answer_all(choose)
        assert rig.page["performed"] == demo
        p = rig.page
        rig.press(End(demo=p["demo"], step=p["step"]))  # the end action, then the end
        rig.answer_all(choose)

    assert rig.page["phase"] == Phase.FINISHED
    actions = [m for m in decoded(rig.bus, "action") if isinstance(m, ActionObserved)]
    assert [(a.demo, a.step, a.action) for a in actions] == [
        (0, 0, "bread"), (0, 1, "butter"), (0, 2, "ham"), (0, 3, "serve"),
        (1, 0, "bread"), (1, 1, "mayo"), (1, 2, "salami"), (1, 3, "cheese"), (1, 4, "serve")]
    assert {a.publisher for a in actions} == {"capture"}
    demo = decoded(rig.bus, "demo")
    assert [type(m) for m in demo] == [DemoStarted, DemoEnded, DemoStarted, DemoEnded,
                                       SessionEnded]
    # One stream of the capture over both keys: order 0, 1, 2, ... with no gap.
    capture = sorted(demo + actions, key=lambda m: m.order)
    assert [m.order for m in capture] == list(range(len(capture)))
    answers = [m for m in decoded(rig.bus, "answer") if isinstance(m, AnswerGiven)]
    assert len(given) >= 2 and given[0][1] == "dont_know"
    assert [(a.question_id, a.answer, a.source, a.publisher) for a in answers] == [
        (qid, answer, "web", "dialogue") for qid, answer in given]
    assert rig.learner.session(SESSION).finished

    lines = rig.press(Explain())["summary"]
    s = rig.learner.session(SESSION)
    assert lines == explain_lines(task, s.learner.model, s.counts) and lines
    said = [u for u in decoded(rig.bus, "speech") if isinstance(u, Utterance)]
    assert [u.text for u in said if u.role == "summary"] == lines
    assert rig.page["lines"][-1] == {"text": lines[-1], "role": "summary"}
    last = rig.teaching.last_state()  # the system stops
    assert last["phase"] == Phase.DONE and rig.teaching.page() == last


def test_a_system_stopped_before_the_sessions_end_leaves_the_page_paused(task):
    rig = Rig(task)
    rig.teaching.start()
    rig.settle()
    rig.press(Start(demo=0, step=0))
    rig.act("bread")
    last = rig.teaching.last_state()
    assert (last["phase"], last["question"], last["demo"]) == (Phase.PAUSED, None, 0)
    assert rig.teaching.page() == last


def test_the_page_shows_thinking_while_the_learner_takes_its_turn(task):
    rig = Rig(task)
    rig.teaching.start()
    rig.settle()
    rig.press(Start(demo=0, step=0))
    rig.teaching.commands.put(Perform(demo=0, step=0, action="bread"))
    assert rig.settle(learner=False)["phase"] == Phase.THINKING  # the learner holds its turn
    assert rig.settle()["phase"] in (Phase.QUESTION, Phase.DEMONSTRATING)
    phases = [s["phase"] for s in rig.shown]
    assert phases[phases.index(Phase.THINKING) - 1] == Phase.DEMONSTRATING


def test_a_press_after_the_session_moved_on_is_refused_and_told(task):
    rig = Rig(task)
    rig.teaching.start()
    rig.settle()
    rig.press(Start(demo=0, step=0))
    assert rig.press(End(demo=0, step=0))["notice"].startswith("nothing demonstrated yet")
    rig.teaching.commands.put(Perform(demo=0, step=0, action="bread"))
    rig.teaching.commands.put(Perform(demo=0, step=0, action="bread"))  # a second tap
    p = rig.settle()
    rig.answer_all(first)
    p = rig.page
    assert [a.action for a in decoded(rig.bus, "action")] == ["bread"]
    assert "came after the robot had moved on" in p["notice"] and p["step"] == 1
    notices = p["notices"]
    assert rig.press(Answer(question_id="q-none", answer="yes"))["notices"] == notices + 1
    assert "after its question was closed" in rig.page["notice"]
    assert rig.press(Perform(demo=0, step=1, action="toast"))["notice"] == (
        "'toast' is not an action of sandwich")
    assert [a.action for a in decoded(rig.bus, "action")] == ["bread"]


def test_a_restarted_page_process_continues_the_session_and_its_question(task):
    """A new Teaching (the ui process started again) on the same learner: the capture
    resumes where the learner has the session, the dialogue asks the pending question."""
    rig = Rig(task)
    rig.teaching.start()
    rig.settle()
    rig.press(Start(demo=0, step=0))
    for action in ("bread", "butter", "ham", "cheese"):
        if rig.act(action)["phase"] == Phase.QUESTION:
            break
    before = rig.page
    assert before["phase"] == Phase.QUESTION

    # The old process is gone: nothing drains its inbox any more.
    again = Rig(task, rig.bus, (rig.learner, rig.learner_inbox))
    again.teaching.start()
    p = again.settle()
    assert (p["phase"], p["demo"], p["step"]) == (Phase.QUESTION, 0, before["step"])
    assert p["question"] == before["question"]
    again.answer_all(first)
    p = again.page
    again.press(End(demo=p["demo"], step=p["step"]))
    assert again.page["demo"] == 1 and again.page["phase"] == Phase.READY
    orders = [m.order for m in decoded(rig.bus, "action") + decoded(rig.bus, "demo")
              if m.epoch == again.teaching.capture.writer.epoch]
    assert sorted(orders) == list(range(len(orders)))  # the new stream starts at 0


def test_web_actions_take_a_press_only_where_the_capture_stands(task):
    source = WebActions(task)
    source.prompt(0, 0)
    source.press(Press(Signal.START, 0, 0))
    assert source.next() is Signal.START and source.ready_at is None
    source.prompt(0, 0)
    source.press(Press(task.index("ham"), 0, 1))  # ahead of the capture
    assert source.next() is None and "moved on" in source.notices[-1]
    source.press(Press(task.index("ham"), 0, 0))
    assert source.next() == task.index("ham") and source.performed == ["ham"]
    source.prompt(0, 1)
    source.press(Press(Signal.END, 0, 1))
    assert source.next() == task.end_index and source.next() is Signal.END
    assert source.performed == []


@pytest.mark.parametrize("data, names", [
    ('{"type": "action", "demo": 0, "step": 1}', "action"),
    ('{"type": "action", "demo": -1, "step": 0, "action": "ham"}', "demo"),
    ('{"type": "answer", "question_id": "q1"}', "answer"),
    ('{"type": "launch"}', "launch"),
    ('{"type": "start", "demo": 0, "step": 0, "extra": 1}', "extra"),
    ("not json", "JSON"),
    ("[1, 2]", "object"),
])
def test_a_message_from_the_page_that_is_not_a_command_names_what_is_wrong(data, names):
    with pytest.raises(CommandError, match=names):
        decode_command(data)


def test_commands_decode_to_their_structs():
    assert decode_command('{"type": "explain"}') == Explain()
    assert decode_command('{"type": "answer", "question_id": "q1", "answer": "yes"}') == (
        Answer(question_id="q1", answer="yes"))
    with pytest.raises(CommandError, match="at most"):
        decode_command('{"type": "explain", "x": "' + "a" * 5000 + '"}')


def test_the_page_assets_are_package_data_and_fetch_nothing_from_elsewhere():
    import fnmatch
    import tomllib
    from importlib import resources
    from pathlib import Path

    from taskpref.services.ui.server import ASSETS

    pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
    with open(pyproject, "rb") as f:
        data = tomllib.load(f)["tool"]["setuptools"]["package-data"]
    patterns = [f"static/{p}" for p in data.get("taskpref.services.ui.static", [])]
    patterns += data.get("taskpref.services.ui", [])
    for name in ASSETS:
        assert any(fnmatch.fnmatch(f"static/{name}", p) for p in patterns), name
        text = resources.files("taskpref.services.ui").joinpath("static", name).read_text()
        assert "http://" not in text and "https://" not in text, name  # no CDN, no fonts


def test_the_page_names_no_session_and_refuses_an_explain_not_offered(task):
    rig = Rig(task, texts=PageTexts(title="Help me", opening="Show me.", explain=False))
    page = rig.settle()
    assert (page["title"], page["opening"], page["explain"]) == ("Help me", "Show me.", False)
    assert SESSION not in str(page) and "session" not in page
    notices = page["notices"]
    page = rig.press(Explain())
    assert page["notices"] == notices + 1 and "offers no" in page["notice"]
    assert page["summaries"] == 0


def _taught(task, script) -> tuple[Rig, list]:
    """A demonstration on the page: each item an action (its questions answered with the
    first answer), ("undo-asked", action) the action then "That was a mistake" while its
    question is shown, ("undo-answered", action) the same after its answer."""
    rig = Rig(task, demos=1)
    rig.teaching.start()
    rig.settle()
    rig.press(Start(demo=0, step=0))
    pages = []
    for item in script:
        how, action = item if isinstance(item, tuple) else (None, item)
        rig.act(action)
        if how == "undo-asked":
            assert rig.page["phase"] == Phase.QUESTION and rig.page["can_undo"]
        else:
            rig.answer_all(first)
        if how is not None:
            p = rig.page
            pages.append(rig.press(Undo(demo=p["demo"], step=p["step"])))
    return rig, pages


def test_that_was_a_mistake_takes_the_action_back_before_or_after_its_answer(task):
    clean, _ = _taught(task, ["bread", "butter", "ham", "cheese"])
    undone, pages = _taught(task, ["bread", ("undo-asked", "ham"), "butter",
                                   ("undo-answered", "mayo"), "ham", "cheese"])
    for page, performed in zip(pages, (["bread"], ["bread", "butter"]), strict=True):
        assert page["phase"] == Phase.DEMONSTRATING and page["question"] is None
        assert page["performed"] == performed and page["step"] == len(performed)
        assert not page["can_undo"]  # once: the action before was folded in with it seen
    a, b = (r.learner.session(SESSION).learner for r in (clean, undone))
    assert np.array_equal(a.model.start, b.model.start)
    assert np.array_equal(a.model.transitions, b.model.transitions)
    assert a.questions_asked == b.questions_asked
    retracted = [m for m in decoded(undone.bus, "action") if isinstance(m, ActionRetracted)]
    assert [(m.demo, m.step, m.action, m.by) for m in retracted] == [
        (0, 1, "ham", "person"), (0, 2, "mayo", "person")]
    actions = [(m.step, m.action) for m in decoded(undone.bus, "action")
               if isinstance(m, ActionObserved)]
    assert actions == [(0, "bread"), (1, "ham"), (1, "butter"), (2, "mayo"), (2, "ham"),
                       (3, "cheese")]
    late = undone.press(Undo(demo=0, step=1))  # a press from before the page moved on
    assert "moved on" in late["notice"] and late["retracted"] == 2
