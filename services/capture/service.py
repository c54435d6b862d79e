"""The capture service's logic: the action stream of one session's demonstrations.

Produces, for one robot and session:
    taskpref/<robot>/<session>/demo     DemoStarted | DemoEnded
    taskpref/<robot>/<session>/action   ActionObserved
    taskpref/<robot>/<session>/error    ErrorReported   (an input it rejected, a learner gone quiet)
Consumes, to pace the actions by the learner's turn:
    .../question  QuestionAsked | NoQuestion | QuestionExpired   (learner)
    .../model     ModelUpdated                                  (learner)
    .../answer    AnswerGiven: an "I don't know" ends the turn (the learner updates nothing)
    .../error     ErrorReported by another service about that answer ends the turn too

After each action the learner takes its turn: NoQuestion for that step, or QuestionAsked for
it followed by ModelUpdated(cause="answer") or QuestionExpired for that question (or, after
its answer, "I don't know" or the learner's error report on the answer key). The next
action is published only when the turn is over (with `wait_for_learner`); a turn longer than
`turn_timeout_s` is reported and stops the capture. When every demonstration is done,
`finished` is set.

A turn survives a restart of the learner. The process feeds the learner's liveliness token
coming up (taskpref/<robot>/alive/learner, an empty payload) to `on_message`; if a turn is in
flight, the capture asks the learner's rpc/status which messages of the session it has
accepted and publishes again, byte for byte, what it lacks of the turn: the demo messages and
the action published since the last turn ended, and the answer the dialogue gave to the
turn's question (relayed, as received; held back until the learner has asked that question
again, so that it never arrives before the action it answers). Messages of one turn that
arrive out of order over different keys (a model update before its question) end the turn
all the same.

Actions come from an `ActionSource`: `VirtualActions` (a virtual user's demonstrations, see
`demonstrations`) or `TerminalActions` (a person types them, one per line).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol, TextIO

import numpy as np
from taskpref.schemas.keys import (
    SessionKeys,
    alive_key,
    check_name,
    parse_channel_key,
    rpc_key,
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
    encode,
)
from taskpref.services.boundary import RefusalLog, Refused, decode
from taskpref.services.bus import Bus, MessageWriter
from taskpref.services.dialogue.answerers import LineReader, seed_streams
from taskpref.services.learner.core.questions import DONT_KNOW
from taskpref.services.learner.core.task import Task
from taskpref.services.learner.core.virtual_users import VirtualUser

__all__ = [
    "SERVICE",
    "SOURCES",
    "Signal",
    "ActionSource",
    "CaptureConfig",
    "CaptureService",
    "VirtualActions",
    "TerminalActions",
    "demonstrations",
]

log = logging.getLogger(__name__)

SERVICE = "capture"
LEARNER = "learner"  # the service whose turns the capture waits for
SOURCES = ("virtual", "terminal")


def demonstrations(task: Task, user: VirtualUser, seed: int, n: int) -> list[list[int]]:
    """The user's first n demonstrations for a seed, as action indices.

    Drawn from `seed_streams(seed).demos`: the same sequences as the simulation experiment's
    for that seed and its first user, and the same wherever this is called.
    """
    rng = np.random.default_rng(seed_streams(seed).demos)
    return [user.demonstrate(task, rng) for _ in range(n)]


# -- action sources ------------------------------------------------------------------------


class Signal(StrEnum):
    END = "end"  # the demonstration is over
    QUIT = "quit"  # no more demonstrations


class ActionSource(Protocol):
    def next(self) -> int | Signal | None:
        """The next action index, END, QUIT, or None when nothing is available yet."""
        ...

    def prompt(self, demo: int, step: int) -> None:
        """The capture is ready for the action `step` of `demo` (a person may be told)."""
        ...


class VirtualActions:
    """Plays given demonstrations: their actions, END after each, then QUIT."""

    def __init__(self, demos: list[list[int]]):
        self._items: list[int | Signal] = [x for demo in demos for x in (*demo, Signal.END)]
        self._items.append(Signal.QUIT)
        self._next = 0

    def next(self) -> int | Signal:
        item = self._items[min(self._next, len(self._items) - 1)]
        self._next += 1
        return item

    def prompt(self, demo: int, step: int) -> None:
        pass


class TerminalActions:
    """A person types the actions, one per line: a number, an action id or its label.

    "end" (or the task's end action) finishes the demonstration; "end" performs the task's
    end action first if it has one, so that every demonstration ends with it as a virtual
    user's do. "quit" (or the end of input) stops. "?" shows the actions again.
    """

    def __init__(self, task: Task, lines: LineReader, out: TextIO | None = None):
        self.task = task
        self.lines = lines
        self.out = out if out is not None else sys.stdout
        self._end_next = False  # the end action was typed: END comes next
        self._performed = 0  # actions typed in this demonstration
        self._shown = False

    def next(self) -> int | Signal | None:
        if self._end_next:
            self._end_next = False
            self._performed = 0
            return Signal.END
        while (line := self.lines.get()) is not None:
            item = self.parse(line)
            if item is None:
                continue
            if item is Signal.END:
                if not self._performed:
                    self._print("nothing demonstrated yet: type an action first")
                    continue
                if self.task.end_index is None:
                    self._performed = 0
                    return Signal.END
                item = self.task.end_index
            if isinstance(item, int):
                self._performed += 1
                self._end_next = self.task.is_end(item)
            return item
        return Signal.QUIT if self.lines.eof else None

    def parse(self, line: str) -> int | Signal | None:
        text = line.strip().casefold()
        if not text:
            return None
        if text in ("?", "help"):
            self.show_actions()
            return None
        if text in ("quit", "q"):
            return Signal.QUIT
        if text == "end":
            return Signal.END
        if text.isdigit() and 1 <= int(text) <= self.task.k:
            return int(text) - 1
        for n, a in enumerate(self.task.actions):
            if text in (a.id.casefold(), a.label.casefold()):
                return n
        self._print(f"{line.strip()!r} is not an action; type 1-{self.task.k}, 'end' or 'quit'")
        return None

    def prompt(self, demo: int, step: int) -> None:
        if not self._shown:
            self._shown = True
            self.show_actions()
        self._print(f"demonstration {demo + 1}, action {step + 1}: ", end="")

    def show_actions(self) -> None:
        rows = [f"  {n}. {a.label} ({a.id})" for n, a in enumerate(self.task.actions, 1)]
        rows.append("  end: finish the demonstration   quit: stop")
        self._print(f"actions of {self.task.name}:\n" + "\n".join(rows))

    def _print(self, text: str, end: str = "\n") -> None:
        print(text, end=end, file=self.out, flush=True)


# -- the service ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CaptureConfig:
    """Validated once, at construction.

    source: "virtual" (`user`'s demonstrations drawn from `seed`) or "terminal".
    demonstrations: how many demonstrations the session has.
    wait_for_learner: publish the next action only after the learner's turn is over.
    turn_timeout_s: longest a turn may take before the capture reports it and stops.
    """

    robot: str
    session: str
    task: Task
    source: str = "virtual"
    user: VirtualUser | None = None
    seed: int = 0
    demonstrations: int = 3
    wait_for_learner: bool = True
    turn_timeout_s: float = 30.0

    def __post_init__(self):
        check_name("robot", self.robot)
        check_name("session", self.session)
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.source == "virtual":
            if self.user is None:
                raise ValueError("the virtual source needs a virtual user")
            self.user.check(self.task)
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.demonstrations < 1:
            raise ValueError(f"demonstrations must be >= 1, got {self.demonstrations}")
        if not self.turn_timeout_s > 0:
            raise ValueError(f"turn_timeout_s must be > 0, got {self.turn_timeout_s}")

    def describe(self) -> str:
        """One line for the log."""
        who = "typed at the terminal"
        if self.source == "virtual":
            who = f"of virtual user {self.user.name!r}, seed {self.seed}"
        pace = (
            f"waiting up to {self.turn_timeout_s:g} s for the learner's turn"
            if self.wait_for_learner else "not waiting for the learner"
        )
        return (
            f"robot {self.robot!r}, session {self.session!r}, task {self.task.name!r},"
            f" {self.demonstrations} demonstrations {who}, {pace}"
        )


@dataclass
class _Turn:
    """The learner's turn after the action `step` of `demo`."""

    demo: int
    step: int
    deadline_s: float
    question_id: str | None = None
    answered: bool = False


class CaptureService:
    """The capture's state, driven one message at a time by one worker thread.

    `start()` publishes the first action; every incoming message (and `tick`) then decides
    whether the next one goes out. `done` when `finished` (every demonstration published)
    or `failed` (the reason it stopped early).
    actions: defaults to the virtual user's `demonstrations(...)`.
    clock:   monotonic seconds, for the turn deadline.
    """

    def __init__(
        self,
        config: CaptureConfig,
        bus: Bus,
        actions: ActionSource | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.config = config
        self.task = config.task
        self.keys = SessionKeys(config.robot, config.session)
        if actions is None:
            if config.user is None:
                raise ValueError("give the actions, or a config with a virtual user")
            actions = VirtualActions(
                demonstrations(config.task, config.user, config.seed, config.demonstrations)
            )
        self.actions = actions
        self.writer = MessageWriter(bus)
        self.errors = self.writer  # one numbering per key, errors included
        self.refusals = RefusalLog(log, SERVICE)
        self.clock = clock
        self.started = False
        self.finished = False
        self.failed: str | None = None
        self.demo = 0  # demonstrations started or done
        self.step = 0  # actions published in the current demonstration
        self._open = False  # a demonstration is started and not ended
        self._turn: _Turn | None = None
        self._prompted = False
        self.learner_alive_key = alive_key(config.robot, LEARNER)
        # What a restarted learner may lack of the turn in flight (see the module doc):
        self._in_flight: list[tuple[str, str, int, bytes]] = []  # key, channel, seq, payload
        self._answers: dict[str, tuple[str, int, bytes, str]] = {}  # qid -> key, seq, payload,
        # answer
        self._ended: set[str] = set()  # questions whose end came before their question
        self._relay_answer = False  # relay the answer once the question is asked again

    @property
    def done(self) -> bool:
        return self.finished or self.failed is not None

    @property
    def waiting(self) -> bool:
        """Waiting for the learner's turn to end."""
        return self._turn is not None

    def subscriptions(self) -> list[str]:
        return [self.keys.question, self.keys.model, self.keys.answer, self.keys.error]

    # -- the worker's entry points ----------------------------------------------------------

    def start(self) -> None:
        """Publish the first action (and with no waiting, every action available)."""
        if not self.started:
            self.started = True
            self._advance()

    def on_message(self, key: str, payload: bytes) -> None:
        if key == self.learner_alive_key:
            self._learner_back()
            return
        try:
            _, session, channel = parse_channel_key(key)
        except ValueError as exc:
            self._report(key, str(exc))
            return
        if session != self.config.session:
            return
        try:
            message = decode(channel, payload)
        except Refused as exc:
            self._report(key, f"not a {channel} message: {exc}")
            return
        if message.session != session:
            self._report(key, f"message of session {message.session!r} on this key")
            return
        if isinstance(message, AnswerGiven):
            self._answers[message.question_id] = (key, message.seq, payload, message.answer)
        if self._turn is not None and self._ends_turn(message, self._turn):
            self._turn_over()
            self._advance()

    def tick(self, now_s: float) -> None:
        if not self.started or self.done:
            return
        if self._turn is not None:
            if now_s >= self._turn.deadline_s:
                t = self._turn
                waiting_for = (
                    f"the answer to question {t.question_id!r}" if t.question_id
                    else "a question or no-question"
                )
                self._report(
                    self.keys.action,
                    f"the learner's turn after demonstration {t.demo} step {t.step} took"
                    f" over {self.config.turn_timeout_s:g} s (waiting for {waiting_for});"
                    " capture stopped",
                )
                self.failed = "the learner did not take its turn in time"
                self._turn_over()
            return
        self._advance()  # a person may have typed the next action

    # -- the turn ----------------------------------------------------------------------------

    def _ends_turn(self, message, turn: _Turn) -> bool:
        """Whether `message` ends the turn (and note the question it asks and its answer)."""
        match message:
            case NoQuestion(demo=d, step=s) if (d, s) == (turn.demo, turn.step):
                return True
            case QuestionAsked(demo=d, step=s, question_id=qid) if (d, s) == (
                turn.demo, turn.step
            ):
                turn.question_id = qid
                if self._relay_answer and qid in self._answers:
                    self._relay_answer = False
                    key, _, payload, _ = self._answers[qid]
                    log.info("%s: relaying the answer to %s to the restarted learner",
                             SERVICE, qid)
                    self.writer.bus.publish(key, payload)
                if qid in self._answers:  # the answer overtook its question
                    turn.answered = True
                    if self._answers[qid][3] == DONT_KNOW:
                        return True
                return qid in self._ended  # its end overtook it
            case ModelUpdated(cause="answer", question_id=qid) if qid is not None:
                if qid == turn.question_id:
                    return True
                self._ended.add(qid)
            case QuestionExpired(question_id=qid):
                if qid == turn.question_id:
                    return True
                self._ended.add(qid)
            case AnswerGiven(question_id=qid, answer=answer) if qid == turn.question_id:
                turn.answered = True
                return answer == DONT_KNOW
            case ErrorReported(service=service, key=key, reason=reason) if turn.answered and (
                service != SERVICE and key == self.keys.answer
            ):
                if reason.startswith("duplicate"):
                    return False  # an old answer again (a restarted learner's recovery)
                if "unknown question" in reason:
                    # A restarted learner got the answer before the action it answers: it
                    # will ask the question again, and then the answer is relayed to it.
                    self._relay_answer = True
                    return False
                return True  # the answer was rejected or not folded in: no update will come
        return False

    def _turn_over(self) -> None:
        self._turn = None
        self._in_flight.clear()
        self._answers.clear()
        self._ended.clear()
        self._relay_answer = False

    def _sent(self, key: str, channel: str, message: Message) -> None:
        self._in_flight.append((key, channel, message.seq, encode(message)))

    def _learner_back(self) -> None:
        """The learner's token came up: give it again what it lacks of the turn in flight."""
        turn = self._turn
        if turn is None or self.done:
            return
        seen = self._learner_seen()
        lacks = [(key, payload) for key, channel, seq, payload in self._in_flight
                 if seen is None or seq > seen.get(channel, -1)]
        for key, payload in lacks:
            self.writer.bus.publish(key, payload)
        answer = self._answers.get(turn.question_id) if turn.question_id else None
        relay = answer is not None and (seen is None or answer[1] > seen.get("answer", -1))
        if relay and seen is not None and not lacks:
            self.writer.bus.publish(answer[0], answer[2])  # its question is pending there
        else:
            self._relay_answer = relay  # after the learner has asked the question again
        turn.deadline_s = self.clock() + self.config.turn_timeout_s
        log.warning(
            "%s: the learner is back during the turn after demonstration %d step %d;"
            " published again %d message(s) it lacked%s", SERVICE, turn.demo, turn.step,
            len(lacks) + (relay and not self._relay_answer),
            " (its last accepted: unknown)" if seen is None else "",
        )

    def _learner_seen(self) -> dict[str, int] | None:
        """The learner's last accepted sequence number per input channel of this session
        (rpc/status "seen"; {} for a session it does not know), None if it does not say."""
        try:
            replies = self.writer.bus.query(rpc_key(self.config.robot, "status"), timeout_s=2.0)
        except Exception as exc:  # no reply: every message in flight goes again
            log.warning("%s: rpc/status: %s", SERVICE, exc)
            return None
        for _, payload in replies:
            try:
                seen = json.loads(payload).get("seen")
            except (ValueError, AttributeError):
                continue
            if isinstance(seen, dict):
                return {str(c): int(n) for c, n in seen.get(self.config.session, {}).items()}
        return None

    def _advance(self) -> None:
        """Publish what the source has until a turn must be waited for, or nothing is left."""
        while self._turn is None and not self.done:
            if not self._prompted:
                self._prompted = True
                self.actions.prompt(self.demo, self.step)
            item = self.actions.next()
            if item is None:
                return
            self._prompted = False
            if item is Signal.END:
                self._end_demo()
            elif item is Signal.QUIT:
                if self._open:
                    self._end_demo()
                self.finished = True
            else:
                self._publish_action(item)

    def _publish_action(self, action: int) -> None:
        c, session = self.config, self.config.session
        if not self._open:
            self._open = True
            self.step = 0
            self._sent(self.keys.demo, "demo",
                       self.writer.send(self.keys.demo, DemoStarted, session, demo=self.demo))
        self._sent(self.keys.action, "action", self.writer.send(
            self.keys.action, ActionObserved, session,
            demo=self.demo, step=self.step, action=self.task.ids[action],
        ))
        if c.wait_for_learner:
            self._turn = _Turn(self.demo, self.step, self.clock() + c.turn_timeout_s)
        self.step += 1

    def _end_demo(self) -> None:
        if not self._open:
            return  # "end" with nothing demonstrated: nothing to end
        self._sent(self.keys.demo, "demo", self.writer.send(
            self.keys.demo, DemoEnded, self.config.session, demo=self.demo, actions=self.step
        ))
        log.info("demonstration %d of %d done: %d actions",
                 self.demo + 1, self.config.demonstrations, self.step)
        self._open = False
        self.demo += 1
        self.step = 0
        if self.demo >= self.config.demonstrations:
            self.finished = True

    def refuse(self, key: str, reason: str) -> None:
        """An input refused before it reached on_message (run_service: too large, ...)."""
        self._report(key, reason)

    def _report(self, key: str, reason: str) -> None:
        """The one place an error is handled: one ErrorReported, one log line (a summary
        line under a flood)."""
        self.refusals.refused(key, reason)
        self.errors.error(self.keys.error, self.config.session, SERVICE, key, reason)
