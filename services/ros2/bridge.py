"""One session of a ROS 2 robot: the capture and the dialogue, fed by the robot's topics.

`Bridge` is driven by one worker thread (`run_service`), as the page's `Teaching` is: it
holds a `CaptureService` fed by `GivenActions` (the action topic) and a `DialogueService`
fed by a `GivenAnswerer` (the answer topic), with a voice that hands every line to the say
topic. So the node publishes on Zenoh exactly what a capture and a dialogue publish, on
their keys and streams (`publisher` capture and dialogue, `AnswerGiven.source` "ros2"); a
restarted node continues the session through their own restart logic.

After every message and tick the bridge works out the open question and the session's
status and gives each to the ROS side when it changed (topics.py says what they hold).
Inputs refused (an unknown action id, an answer to no question, not UTF-8) are reported by
the capture or the dialogue on Zenoh (ErrorReported) and, through `on_refused`, on the
error topic: one error on each side.

Nothing here imports rclpy: the ROS side is anything with `publish(topic, text)` (node.py;
tests give a list).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from taskpref.schemas.messages import ErrorCode
from taskpref.schemas.questions import question_fields
from taskpref.schemas.topology import ROS2
from taskpref.services.capture import CaptureService, GivenActions
from taskpref.services.dialogue import DialogueService, GivenAnswerer, Prompt
from taskpref.services.kit.boundary import InputError

from .topics import closed_line, error_line, question_line, status_line

__all__ = ["SERVICE", "Phase", "RosSide", "RosVoice", "Bridge"]

log = logging.getLogger(__name__)

SERVICE = ROS2


class Phase:
    CONNECTING = "connecting"
    READY = "ready"
    THINKING = "thinking"
    QUESTION = "question"
    FINISHED = "finished"
    STOPPED = "stopped"


class RosSide(Protocol):
    def publish(self, topic: str, text: str) -> None:
        """A std_msgs/String on one of TOPICS (its short name: "say", ...); any thread."""
        ...


@dataclass
class RosVoice:
    """The dialogue's voice: each line goes to the say topic as it is said (the robot's own
    text-to-speech says it), and is published on Zenoh as not spoken here."""

    ros: RosSide
    unsaid: int = 0

    def __post_init__(self):
        self._said: list = []

    def say(self, line) -> None:
        self.ros.publish("say", line.text)
        self._said.append((line, False))

    def said(self) -> list:
        done, self._said = self._said, []
        return done

    def stop(self) -> list:
        return self.said()

    def close(self) -> None:
        pass


class Bridge:
    """The capture and the dialogue of one session, and what the ROS side is shown."""

    def __init__(self, capture: CaptureService, actions: GivenActions,
                 dialogue: DialogueService, answerer: GivenAnswerer, ros: RosSide,
                 topic_of: Callable[[str], str]):
        self.capture = capture
        self.actions = actions
        self.dialogue = dialogue
        self.answerer = answerer
        self.ros = ros
        self.topic_of = topic_of  # short name -> the full topic name
        self.session = capture.config.session
        self._question: tuple[str, str] | None = None  # (question_id, line) shown
        self._status: str | None = None

    def subscriptions(self) -> list[str]:
        """Every key the capture and the dialogue take, once each."""
        return list(dict.fromkeys([*self.capture.subscriptions(),
                                   *self.dialogue.subscriptions()]))

    # -- the ROS side's input (its executor's thread) -----------------------------------------

    def take_action(self, payload: bytes) -> None:
        self.actions.give(payload, self.topic_of("action"))

    def take_answer(self, payload: bytes) -> None:
        self.answerer.give(self.session, payload, self.topic_of("answer"))

    def refused(self, error: InputError) -> None:
        """An input refused (any thread): on the error topic; the capture or the dialogue
        reports it on Zenoh."""
        self.ros.publish("error", error_line(self.session, error.where, error.reason,
                                             str(error.code)))

    def refused_on_ros(self, topic: str, reason: str, code: ErrorCode) -> None:
        """A message on a topic that is not even a String (the node's raw decoding): both
        sides, as the sources' own refusals are."""
        error = InputError(self.topic_of(topic), reason, code, self.session)
        (self.actions if topic == "action" else self.answerer).refused(error)

    # -- the worker's entry points --------------------------------------------------------

    def start(self) -> None:
        self.dialogue.start()
        self.capture.start()
        self._update()

    def on_message(self, key: str, payload: bytes) -> None:
        self.capture.on_message(key, payload)
        self.dialogue.on_message(key, payload)
        self._update()

    def tick(self, now_s: float) -> None:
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

    @property
    def done(self) -> bool:
        return self.capture.done

    def finish(self) -> None:
        self.dialogue.finish()

    # -- what the ROS side is shown -------------------------------------------------------

    def phase(self) -> str:
        c = self.capture
        if c.failed:
            return Phase.STOPPED
        if c.finished:
            return Phase.FINISHED
        if not c.started:
            return Phase.CONNECTING
        if self.answerer.current(self.session) is not None:
            return Phase.QUESTION
        if c.waiting or c.ending:
            return Phase.THINKING
        return Phase.READY

    def _update(self) -> None:
        prompt = self.answerer.current(self.session)
        if prompt is not None and (self._question is None
                                   or self._question[0] != prompt.question_id):
            self._question = (prompt.question_id, self._question_line(prompt))
            self.ros.publish("question", self._question[1])
        elif prompt is None and self._question is not None and self._question[1]:
            self._question = (self._question[0], "")  # closed: said once
            self.ros.publish("question", closed_line(self.session, self._question[0]))
        c = self.capture
        status = status_line(self.session, self.phase(), c.demo, c.step,
                             c.config.demonstrations, c.writer.epoch)
        if status != self._status:
            self._status = status
            self.ros.publish("status", status)

    def _question_line(self, prompt: Prompt) -> str:
        return question_line(self.session, prompt.question_id, prompt.text,
                             options=list(prompt.options),
                             **question_fields(self.capture.task, prompt.question))
