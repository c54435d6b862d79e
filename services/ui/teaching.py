"""One session taught on the page: the capture, the dialogue and what the page shows.

`Teaching` is driven by one worker thread (`run_service`): it holds a `CaptureService` fed
by `WebActions` and a `DialogueService` fed by `WebAnswerer` (theirs: the capture's and the
dialogue's own sources, which never call the page back), hands each of them the messages
of its keys, and turns the commands the page sends (`commands.py`, queued by the web
server's thread) into presses and answers. After every message and tick it works out
what the page shows (`PageState`) and hands it to `show` when it changed.

What the page shows is derived, never stored on the page: where the capture stands
(demonstration, step, whether the learner's turn is open), the question the dialogue asked
and the answerer holds, the robot's lines as they come on the session's speech key, and the
learner's summary when asked. A page that reconnects gets it whole; a ui process started
again continues the session where the learner has it (the capture's and the dialogue's own
restart logic), so the page shows the same state again.
"""

from __future__ import annotations

import logging
import queue
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from taskpref.schemas.keys import SessionKeys, alive_key, decoder_for, rpc_key
from taskpref.schemas.messages import ErrorCode, Utterance
from taskpref.schemas.topology import LEARNER, PAGE, ROLES
from taskpref.services.capture import CaptureService, Press, Signal, WebActions
from taskpref.services.core.task import Task
from taskpref.services.dialogue import DialogueService, WebAnswerer
from taskpref.services.kit.bus import Bus, query_json

from .commands import Answer, Command, End, Explain, Perform, Start, Undo
from .texts import PageTexts

__all__ = ["SERVICE", "Phase", "PageState", "Teaching"]

log = logging.getLogger(__name__)

SERVICE = PAGE
LINES_SHOWN = 8  # the robot's latest lines kept for the page
DEFAULT_TEXTS = PageTexts()


class Phase:
    """What the person can do now."""

    CONNECTING = "connecting"  # waiting for the learner
    READY = "ready"  # start the next demonstration
    DEMONSTRATING = "demonstrating"  # press the next action
    THINKING = "thinking"  # the learner is taking its turn
    QUESTION = "question"  # answer the robot's question
    FINISHED = "finished"  # every demonstration is done
    STOPPED = "stopped"  # the capture stopped early (its reason in `notice`)
    # The last state, sent as the system stops (`Teaching.last_state`):
    DONE = "done"  # the session finished: this part is over
    PAUSED = "paused"  # stopped before the end: taken up again when the system comes back


@dataclass
class PageState:
    """Everything the page shows, as JSON values (sent whole on every change). Nothing in it
    names the session, its condition or its task: a participant must not learn them."""

    title: str
    opening: str  # the robot's line before it has said anything
    explain: bool  # whether "What have you learned?" is offered
    demos: int
    actions: list[dict]  # {"id", "label"} of the actions with a button of their own
    end_action: dict | None  # {"id", "label"}: the button that ends a demonstration
    phase: str = Phase.CONNECTING
    demo: int = 0  # the demonstration going on, or the next one (0-based)
    step: int = 0  # the next action's step in it
    performed: list[str] = field(default_factory=list)  # action ids done in this one
    question: dict | None = None  # {"id", "text", "options": [{"answer", "text"}]}
    lines: list[dict] = field(default_factory=list)  # {"text", "role"}, oldest first
    summary: list[str] | None = None  # the learner's "what have you learned?"
    summaries: int = 0  # how many times it was answered (the same lines again count)
    notice: str | None = None  # the latest thing the person should be told
    notices: int = 0  # how many notices so far (a new one shows again)
    can_undo: bool = False  # "That was a mistake" takes the last action back
    reviewing: bool = False  # the robot's questions about the demonstration just ended
    retracted: int = 0  # actions taken back so far


class Teaching:
    """The capture and the dialogue of one session, and the page's state.

    texts: the page's title, opening line and whether it offers "What have you learned?".
    show: called with the PageState as a dict whenever it changed (on this thread).
    """

    def __init__(self, task: Task, bus: Bus, capture: CaptureService, actions: WebActions,
                 dialogue: DialogueService, answerer: WebAnswerer,
                 texts: PageTexts = DEFAULT_TEXTS,
                 show: Callable[[dict], None] = lambda state: None):
        self.task = task
        self.bus = bus
        self.capture = capture
        self.actions = actions
        self.dialogue = dialogue
        self.answerer = answerer
        self.show = show
        self.robot, self.session = capture.config.robot, capture.config.session
        self.keys = SessionKeys(self.robot, self.session)
        self.learner_alive_key = alive_key(self.robot, LEARNER)
        self.commands: queue.Queue[Command] = queue.Queue()
        end = task.end_index
        self.state = PageState(
            title=texts.title, opening=texts.opening, explain=texts.explain,
            demos=capture.config.demonstrations,
            actions=[{"id": a.id, "label": a.label} for n, a in enumerate(task.actions)
                     if n != end],
            end_action=None if end is None else {"id": task.ids[end],
                                                 "label": task.actions[end].label},
        )
        self._lines: deque[dict] = deque(maxlen=LINES_SHOWN)
        self._shown: dict | None = None

    def subscriptions(self) -> list[str]:
        """What its role subscribes to (schemas/topology.py: the capture's and the
        dialogue's keys, and the robot's lines), of its session."""
        return ROLES[SERVICE].subscription_keys(self.robot, self.session)

    def start(self) -> None:
        """The dialogue asks what is pending; the capture resumes the session."""
        self.dialogue.start()
        self.capture.start()
        self._update()

    # -- the worker's entry points ----------------------------------------------------------

    def on_message(self, key: str, payload: bytes) -> None:
        if key == self.keys.speech:
            self._on_speech(payload)
        else:  # the learner's token, or the session's question key: both take them
            self.capture.on_message(key, payload)
            self.dialogue.on_message(key, payload)
        self._update()

    def tick(self, now_s: float) -> None:
        while True:
            try:
                command = self.commands.get_nowait()
            except queue.Empty:
                break
            self._take(command)
        self.capture.tick(now_s)
        self.dialogue.tick(now_s)
        self.dialogue.refusals.tick(now_s)  # run_service ticks the capture's (`refusals`)
        self._update()

    def refuse(self, key: str, reason: str, code: ErrorCode = ErrorCode.MALFORMED) -> None:
        """An input refused before it reached on_message: reported by the capture, which
        owns the session's error key here."""
        self.capture.refuse(key, reason, code)

    @property
    def refusals(self):
        return self.capture.refusals

    def page(self) -> dict:
        """The page's state now (what `show` was last given)."""
        return self._shown if self._shown is not None else asdict(self.state)

    def last_state(self) -> dict:
        """The system stops (the worker has): the page's state from now on, DONE once the
        session's end is published, else PAUSED (handed to the page server's `farewell`)."""
        ended = self.capture.finished or self.capture.ending
        self.state.phase = Phase.DONE if ended else Phase.PAUSED
        self.state.question = None
        self._shown = asdict(self.state)
        return self._shown

    # -- commands --------------------------------------------------------------------------

    def _take(self, command: Command) -> None:
        match command:
            case Start(demo=demo, step=step):
                self.actions.press(Press(Signal.START, demo, step))
            case End(demo=demo, step=step):
                self.actions.press(Press(Signal.END, demo, step))
            case Perform(action=action, demo=demo, step=step):
                try:
                    index = self.task.index(action)
                except KeyError:
                    self._notice(f"{action!r} is not an action of {self.task.name}")
                    return
                self.actions.press(Press(index, demo, step))
            case Answer(question_id=qid, answer=answer):
                self.answerer.give(qid, answer)
            case Undo(demo=demo, step=step, by=by):
                self._undo(demo, step, by)
            case Explain() if self.state.explain:
                self._explain()
            case Explain():
                self._notice("this session offers no \"What have you learned?\"")

    def _undo(self, demo: int, step: int, by: str) -> None:
        """"That was a mistake": the last action back, if the page stood where the capture
        does (a late press is refused, like any other)."""
        c = self.capture
        if by == "person" and (demo, step) != (c.demo, c.step):
            self._notice("that press came after the robot had moved on; not taken")
            return
        why = c.retract(by)
        if why:
            self._notice(why)

    def undo_from(self, by: str = "experimenter") -> dict:
        """The experimenter's undo (rpc/undo, any thread): queued for the worker."""
        self.commands.put(Undo(demo=self.capture.demo, step=self.capture.step, by=by))
        return {"session": self.session, "asked": True}

    def _explain(self) -> None:
        """The learner's "what have you learned?" (rpc/explain), said by the robot too."""
        selector = f"{rpc_key(self.robot, 'explain')}?session={self.session}"
        reply = query_json(self.bus, selector, service=LEARNER)
        if reply is None:
            self._notice("the learner did not answer; try again in a moment")
            return
        if "error" in reply:
            lines = ["I have not seen anything yet: show me how you do it."]
        else:
            lines = [str(line) for line in reply.get("lines", [])]
        self.state.summary = lines
        self.state.summaries += 1
        for line in lines:
            self.dialogue.say(self.session, line, "summary")

    # -- what the page shows -----------------------------------------------------------------

    def _on_speech(self, payload: bytes) -> None:
        try:
            m = decoder_for("speech").decode(payload)
        except Exception as exc:  # another publisher's garbage: the page shows nothing of it
            log.debug("ui: speech message not shown: %s", exc)
            return
        if isinstance(m, Utterance) and m.session == self.session:
            self._lines.append({"text": m.text, "role": m.role})

    def _notice(self, text: str) -> None:
        log.info("ui: %s", text)
        self.state.notice = text
        self.state.notices += 1

    def _update(self) -> None:
        for source in (self.actions, self.answerer):
            while source.notices:
                self._notice(source.notices.pop(0))
        s, c = self.state, self.capture
        s.demo, s.step = c.demo, c.step
        s.performed = list(self.actions.performed)
        s.lines = list(self._lines)
        prompt = self.answerer.current
        s.question = None if prompt is None else {
            "id": prompt.question_id, "text": prompt.text,
            "options": [{"answer": a, "text": t} for a, t in prompt.options],
        }
        s.phase = self._phase()
        s.can_undo = c.can_retract
        s.reviewing = c.reviewing
        s.retracted = c.retractions
        if c.failed and s.notice != c.failed:
            self._notice(c.failed)
        state = asdict(s)
        if state != self._shown:
            self._shown = state
            self.show(state)

    def _phase(self) -> str:
        c = self.capture
        if c.failed:
            return Phase.STOPPED
        if c.finished:
            return Phase.FINISHED
        if not c.started:
            return Phase.CONNECTING
        if self.answerer.current is not None:
            return Phase.QUESTION
        if c.waiting or c.ending or self.actions.ready_at is None:
            return Phase.THINKING
        return Phase.DEMONSTRATING if c.demo_open else Phase.READY
