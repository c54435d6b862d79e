"""`taskpref ros2 --beside`: the node beside a capture and a dialogue (docs/robots.md, "Beside
a capture and a dialogue").

The session's capture (`--source zenoh`) and the robot's dialogue (`--answerer zenoh`) run
as usual; this node counts nothing itself. It follows the session on Zenoh and shows it on
the topics, as the node that takes their place does:

    speech    Utterance               -> say       every line, once (the robot's own voice)
    question  QuestionAsked, once the -> question  the open question, once the dialogue
    speech    dialogue has said it                 takes answers to it; closed (AnswerGiven,
    answer    AnswerGiven, TurnEnded, ...          TurnEnded, QuestionExpired): the closed line
    demo, action, question            -> status    where the capture stands, its epoch
    error     ErrorReported about the -> error     each refusal of the capture or the dialogue
              session's observed/replied            of an item put there

and it puts what the robot's topics give, byte for byte, on the input keys the capture and
the dialogue already take: /action on `.../observed`, /answer on `.../replied`. The capture
and the dialogue decide, as for any perception program: an action pinned to the status's
`demo` and `step` is taken once, whoever else gives it (a person's page, another program);
an answer pinned to its question is taken only while it is open. Items come while the
capture (or the dialogue) has no liveliness token wait here, in order, until it has (at
most QUEUE_LIMIT); a put is never made to nobody.

Started (or started again) mid-session it asks the learner where the session stands
(rpc/session: the demonstration, the step, whether a turn is open, the pending question), as
the capture does; what is stamped before it started (the publishers' caches, recovered as
it joins) it leaves alone: a line said while it was down is not said late. Nothing here
imports rclpy (the ROS side: bridge.RosSide).
"""

from __future__ import annotations

import json
import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from taskpref.schemas.keys import (
    UNKNOWN_SESSION,
    SessionKeys,
    alive_key,
    channel_key,
    parse_channel_key,
    rpc_key,
)
from taskpref.schemas.messages import (
    PHASE_GOES_ON,
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ErrorCode,
    ErrorReported,
    QuestionAsked,
    QuestionExpired,
    SessionEnded,
    TurnEnded,
    Utterance,
    now_ns,
)
from taskpref.schemas.questions import question_fields, read_question
from taskpref.schemas.topology import PERCEPTION
from taskpref.services.core.task import Task
from taskpref.services.kit.boundary import Malformed, RefusalLog, decode
from taskpref.services.kit.bus import GONE, Bus, MessageWriter, query_json

from .bridge import SERVICE, Phase, RosSide
from .topics import closed_line, error_line, question_line, status_line

__all__ = ["BesideConfig", "Beside", "ROLE", "QUEUE_LIMIT"]

log = logging.getLogger(__name__)

ROLE = PERCEPTION  # the role it runs as: a robot's own program (schemas/topology.py)
CAPTURE, DIALOGUE, LEARNER = "capture", "dialogue", "learner"
QUEUE_LIMIT = 1000  # items waiting for a capture or a dialogue, as the capture's own limit
FOLLOWED = ("demo", "action", "question", "answer", "speech", "error")


@dataclass(frozen=True)
class BesideConfig:
    robot: str
    session: str
    task: Task
    demonstrations: int

    def describe(self) -> str:
        return (f"beside the capture of session {self.session} and the dialogue of robot"
                f" {self.robot} ({self.demonstrations} demonstrations of {self.task.name})")


# How long the node goes on after the session ends (Beside.done).
LINGER_S = 1.0


class Beside:
    """The worker of `taskpref ros2 --beside` (run_service's on_message and tick)."""

    def __init__(self, config: BesideConfig, bus: Bus, ros: RosSide,
                 topic_of: Callable[[str], str]):
        self.config = config
        self.keys = SessionKeys(config.robot, config.session)
        self.session = config.session
        self.bus, self.ros, self.topic_of = bus, ros, topic_of
        self.writer = MessageWriter(bus, publisher=SERVICE)
        self.refusals = RefusalLog(log, SERVICE)
        self.wake: Callable[[], None] | None = None  # told when the robot gives an item
        self._inputs = {"action": self.keys.observed, "answer": self.keys.replied}
        self._given: deque[tuple[str, bytes]] = deque()  # (topic, bytes) from the executor
        self._lock = threading.Lock()
        self._up = {CAPTURE: False, DIALOGUE: False}
        self._tokens = {alive_key(config.robot, CAPTURE): CAPTURE,
                        alive_key(config.robot, DIALOGUE): DIALOGUE}
        self.known = False  # where the session stands (the learner said, or the capture)
        self.finished = False
        self._now = 0.0  # the worker's clock at the last tick
        self._finished_s: float | None = None  # when the end was first seen there
        self.demo = self.step = 0
        self.epoch = 0  # the capture's stream's (0 until one of its messages is seen)
        self._turn: tuple[int, int] | None = None  # the action whose turn is open
        # turns ended (a TurnEnded may come first): whether the question phase goes on
        self._ended: dict[tuple[int, int], bool] = {}
        self._after_end = False  # the open turn is the task's end action's: DemoEnded next
        self._question: tuple[str, bool] | None = None  # (question id, open) shown
        self._asked: dict[str, QuestionAsked] = {}  # the learner's questions not closed
        self._voiced: set[str] = set()  # the ones the dialogue has said (asked)
        self._closed: set[str] = set()  # answered, ended or expired
        self._status: str | None = None
        self._said: set[tuple[str, int, int]] = set()  # (publisher, epoch, seq) of lines
        self._asked_s = -1.0
        # What was published before this node started is the learner's to tell (start);
        # the recovery of the publishers' caches as it joins hands it in too.
        self._since_ns = now_ns()

    def subscriptions(self) -> list[str]:
        """The session's channels it follows, and the errors of a session the dialogue has
        asked nothing of (an answer to no question is reported there)."""
        return [*(getattr(self.keys, c) for c in FOLLOWED),
                channel_key(self.config.robot, UNKNOWN_SESSION, "error")]

    def watched(self) -> list[str]:
        return list(self._tokens)

    # -- the ROS side's input (its executor's thread) ---------------------------------------

    def take_action(self, payload: bytes) -> None:
        self._give("action", payload)

    def take_answer(self, payload: bytes) -> None:
        self._give("answer", payload)

    def refused_on_ros(self, topic: str, reason: str, code: ErrorCode) -> None:
        """A message that is not even a String: reported here, on both sides."""
        with self._lock:
            self._given.append((topic, _Refusal(reason, code)))
        if self.wake is not None:
            self.wake()

    def _give(self, topic: str, payload: bytes) -> None:
        with self._lock:
            if len(self._given) >= QUEUE_LIMIT:
                refusal = _Refusal(f"{QUEUE_LIMIT} items wait already for the"
                                   f" {CAPTURE if topic == 'action' else DIALOGUE}; refused",
                                   ErrorCode.OUT_OF_WINDOW)
                self._given.append((topic, refusal))
            else:
                self._given.append((topic, payload))
        if self.wake is not None:
            self.wake()

    # -- the worker ----------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """The session is over, and LINGER_S has passed since: the dialogue's lines about
        its last turn (the feedback on the last answer of a question phase comes just as
        the capture ends the session) still reach the robot."""
        return (self.finished and self._finished_s is not None
                and self._now - self._finished_s >= LINGER_S)

    def start(self) -> None:
        self._ask_learner()
        self._update()

    def tick(self, now_s: float) -> None:
        self._now = now_s
        if self.finished and self._finished_s is None:
            self._finished_s = now_s
        self._relay()
        if not self.known and now_s - self._asked_s >= 1.0:
            self._asked_s = now_s
            self._ask_learner()
        self._update()

    def refuse(self, key: str, reason: str, code: ErrorCode = ErrorCode.MALFORMED) -> None:
        """A message refused before on_message (too large): a line in the log."""
        self.refusals.refused(key, reason)

    def finish(self) -> None:
        self._relay()

    def on_message(self, key: str, payload: bytes) -> None:
        if key in self._tokens:
            self._up[self._tokens[key]] = payload != GONE
            self._update()
            return
        try:
            _, session, channel = parse_channel_key(key)
            message = decode(channel, payload)
        except (ValueError, Malformed) as exc:
            self.refusals.refused(key, str(exc))
            return
        if message.stamp_ns < self._since_ns:
            return  # a publisher's cache, recovered as this node joins: rpc/session said it
        if isinstance(message, ErrorReported):
            self._on_error(message)
        elif session == self.session:
            self._follow(message)
        self._update()

    # -- what the capture, the learner and the dialogue say -----------------------------------

    def _follow(self, m) -> None:
        match m:
            case Utterance(text=text, role=role, question_id=qid):
                stream = (m.publisher, m.epoch, m.seq)
                if stream not in self._said:  # once, should a router deliver it again
                    self._said.add(stream)
                    self.ros.publish("say", text)
                if role == "question" and qid is not None:  # the dialogue asks it now
                    self._voiced.add(qid)
                    self._show(qid)
            case DemoStarted():
                pass  # its first action follows at once, and says where the capture is
            case ActionObserved(demo=d, step=s, action=action):
                self._at(m, d, s + 1)
                if d < self.demo:
                    return  # its DemoEnded came first: the turn is over
                if (d, s) not in self._ended:
                    self._turn = (d, s)
                task = self.config.task
                self._after_end = action in task.ids and task.is_end(task.index(action))
            case ActionRetracted(demo=d, step=s):
                self._at(m, d, s, back=True)
                self._ended.pop((d, s), None)
                self._turn = (d, s)
            case DemoEnded(demo=d, actions=n):
                self._at(m, d + 1, 0)
                if self._turn is not None and self._turn[0] <= d:
                    self._turn = None
                self._after_end = False
                self._phase_turn(d, n)
            case SessionEnded():
                self.finished = True
            case QuestionAsked(question_id=qid):
                self._asked[qid] = m
                self._show(qid)
            case TurnEnded(demo=d, step=s, question_id=qid):
                goes_on = m.phase == "review" and m.outcome in PHASE_GOES_ON
                self._ended[(d, s)] = goes_on
                if self._turn == (d, s):
                    self._turn = None
                    if goes_on:
                        self._phase_turn(d, s + 1)
                self._close(qid)
            case QuestionExpired(question_id=qid) | AnswerGiven(question_id=qid):
                self._close(qid)  # answered: the dialogue takes no other answer to it

    def _phase_turn(self, demo: int, step: int) -> None:
        """The learner's question phase after `demo` is at its turn `step`, or (where that
        turn's end came first) further on, or over."""
        while (demo, step) in self._ended:
            if not self._ended[(demo, step)]:
                return  # the phase is over
            step += 1
        self._turn = (demo, step)

    def _at(self, m, demo: int, step: int, *, back: bool = False) -> None:
        """The capture is at `step` of `demo`, or further on (its demo and action keys'
        messages may come in either order); only a retraction moves it back."""
        if m.publisher == CAPTURE:
            self.epoch = m.epoch or self.epoch
        self.known = True
        if back or (demo, step) > (self.demo, self.step):
            self.demo, self.step = demo, step

    def _show(self, question_id: str) -> None:
        """The question on the topic once the learner has asked it and the dialogue has
        said it (then it takes answers to it: one given sooner would be refused)."""
        m = self._asked.get(question_id)
        if (m is None or question_id not in self._voiced or question_id in self._closed
                or self._question == (question_id, True)):
            return
        self._question = (question_id, True)
        fields = question_fields(self.config.task, read_question(self.config.task, m))
        self.ros.publish("question", question_line(
            self.session, m.question_id, m.text,
            options=[(o.answer, o.text) for o in m.options], **fields))

    def _close(self, question_id: str | None) -> None:
        if question_id is None:
            return
        self._closed.add(question_id)  # a question or line of it that comes late: not shown
        self._asked.pop(question_id, None)
        self._voiced.discard(question_id)
        if self._question == (question_id, True):
            self._question = (question_id, False)
            self.ros.publish("question", closed_line(self.session, question_id))

    def _on_error(self, m: ErrorReported) -> None:
        topic = next((t for t, key in self._inputs.items() if key == m.key), None)
        if topic is not None and m.service != SERVICE:  # this node's own: shown already
            self.ros.publish("error", error_line(self.session, self.topic_of(topic), m.reason,
                                                 m.code))

    def _ask_learner(self) -> None:
        """Where the session stands, from the learner (rpc/session), as the capture asks."""
        selector = f"{rpc_key(self.config.robot, 'session')}?session={self.session}"
        state = query_json(self.bus, selector, service=LEARNER)
        if state is None:
            return
        self.known = True
        if "error" in state:  # a session it does not know yet: nothing demonstrated
            return
        if state.get("finished"):
            self.finished = True
        if state.get("demo_open"):
            self.demo, self.step = int(state["demo"]), int(state["actions"])
        elif int(state.get("demos_ended", 0)) > 0:
            self.demo, self.step = int(state["demo"]) + 1, 0
        if state.get("review") is not None:  # the question phase after demo - 1
            self._turn = (int(state["demo"]), int(state["review"]))
        elif state.get("turn_open"):
            turn = (self.demo, int(state["step"]))
            end = state.get("turn_end") or {}
            if (end.get("demo"), end.get("step")) != turn:
                self._turn = turn
        if state.get("question"):  # pending: the dialogue has it open (asked again)
            m = decode("question", json.dumps(state["question"]).encode())
            self._asked[m.question_id] = m
            self._voiced.add(m.question_id)
            self._show(m.question_id)

    # -- the ROS side's output -------------------------------------------------------------------

    def phase(self) -> str:
        if self.finished:
            return Phase.FINISHED
        if not (self.known and self._up[CAPTURE]):
            return Phase.CONNECTING
        if self._question is not None and self._question[1]:
            return Phase.QUESTION
        if self._turn is not None or self._after_end:
            return Phase.THINKING
        return Phase.READY

    def _update(self) -> None:
        status = status_line(self.session, self.phase(), self.demo, self.step,
                             self.config.demonstrations, self.epoch)
        if status != self._status:
            self._status = status
            self.ros.publish("status", status)

    def _relay(self) -> None:
        """What the robot gave, in order, to the input keys of those whose token is up."""
        while True:
            with self._lock:
                if not self._given:
                    return
                topic, item = self._given[0]
                if not isinstance(item, _Refusal) and not self._up[
                        CAPTURE if topic == "action" else DIALOGUE]:
                    return  # in order: what follows waits too
                self._given.popleft()
            if isinstance(item, _Refusal):
                self._report(topic, item.reason, item.code)
            else:
                self.bus.publish(self._inputs[topic], item)

    def _report(self, topic: str, reason: str, code: ErrorCode) -> None:
        """One refusal of this node's: on the error topic and one ErrorReported."""
        where = self.topic_of(topic)
        self.refusals.refused(where, reason)
        self.ros.publish("error", error_line(self.session, where, reason, str(code)))
        self.writer.error(self.keys.error, self.session, SERVICE, where, reason, code)


@dataclass(frozen=True)
class _Refusal:
    reason: str
    code: ErrorCode
