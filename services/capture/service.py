"""The capture service's logic: the action stream of one session's demonstrations.

Produces, for one robot and session:
    taskpref/<robot>/<session>/demo     DemoStarted | DemoEnded | SessionEnded
    taskpref/<robot>/<session>/action   ActionObserved | ActionRetracted
    taskpref/<robot>/<session>/error    ErrorReported   (an input it rejected)
Consumes, to pace the actions by the learner's turns:
    .../question  TurnEnded (and QuestionAsked, for the log)             (learner)

After each action the learner takes its turn, and ends it with TurnEnded for that demo and
step; with `wait_for_learner` the next action goes out only then. After each demonstration
the learner's question phase (docs/architecture.md, "The question phase"): turns numbered
on from the demonstration's actions, each ending with TurnEnded(phase "review"); one that
asked nothing or whose question expired ends the phase, and only then does the next
demonstration (or the end of the session) go out. Waiting has no time limit
by default (a person may think as long as they like; `turn_timeout_s` sets one). When every
demonstration is published the capture says SessionEnded and waits, a few seconds at most,
for the learner to have taken it; then `finished` is set.

Restarts, on either side. A capture started for a session the learner knows continues it
where it stands (rpc/session: the demonstration, the step, whether a turn is open): a
virtual user's demonstrations are skipped up to there, so the session comes out as if the
capture had never stopped, and a session that already has its demonstrations is done at
once. While it waits, the capture asks the learner where the session stands when the
learner's liveliness token comes up again (a restart) and every `poll_s` seconds (a lost
message): it takes a TurnEnded it missed from the reply, and publishes again, byte for byte,
what the learner lacks of what it sent since the last turn ended (the learner says the last
sequence number it took from this capture per channel).

The last action of a demonstration going on may be taken back (`retract`, the page's "That
was a mistake", `undo` typed at the terminal, `taskpref undo` from the experimenter's):
ActionRetracted, and the capture waits for the learner's TurnEnded(retracted) of that step;
the next action has the retracted one's step.

Actions come from an `ActionSource`: `VirtualActions` (a virtual user's demonstrations, see
`demonstrations`), `TerminalActions` (a person types them, one per line), `WebActions` (the
presses of `taskpref ui`'s page, handed in by the page; web.py) or `GivenActions` (bare
action ids another program gives: on standard input, on the session's `observed` key, on a
ROS 2 topic; given.py); all but the first are `PersonActions`. What a source refused
(`errors()`) the capture reports, one ErrorReported each.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from taskpref.schemas.keys import (
    SessionKeys,
    alive_key,
    check_name,
    parse_channel_key,
    rpc_key,
)
from taskpref.schemas.messages import (
    PHASE_GOES_ON,
    ActionObserved,
    ActionRetracted,
    DemoEnded,
    DemoStarted,
    ErrorCode,
    Message,
    QuestionAsked,
    SessionEnded,
    TurnEnded,
    encode,
)
from taskpref.schemas.topology import CAPTURE, LEARNER, ROLES
from taskpref.services.core.task import Task
from taskpref.services.kit.boundary import Malformed, RefusalLog, decode
from taskpref.services.kit.bus import Bus, MessageWriter, query_json
from taskpref.services.kit.liveliness import LearnerWatch
from taskpref.services.sim.virtual_users import VirtualUser

from .sources import (
    ActionSource,
    PersonActions,
    Signal,
    TerminalActions,
    VirtualActions,
    demonstrations,
)

__all__ = [
    "SERVICE",
    "SOURCES",
    "Signal",
    "ActionSource",
    "CaptureConfig",
    "CaptureService",
    "VirtualActions",
    "PersonActions",
    "TerminalActions",
    "demonstrations",
]

log = logging.getLogger(__name__)

SERVICE = CAPTURE  # LEARNER: the service whose turns the capture waits for
# web: the page of `taskpref ui`; stdin: bare action ids, one per line; zenoh: on the
# session's `observed` key; ros2: `taskpref ros2`'s action topic (docs/robots.md)
SOURCES = ("virtual", "terminal", "web", "stdin", "zenoh", "ros2")


# -- the service ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CaptureConfig:
    """Validated once, at construction.

    source: "virtual" (`user`'s demonstrations drawn from `seed`), "terminal", "web",
            "stdin", "zenoh" or "ros2" (SOURCES).
    demonstrations: how many demonstrations the session has.
    wait_for_learner: publish the next action only after the learner's turn is over.
    turn_timeout_s: longest a turn may take before the capture reports it and stops; 0 (the
                    default) waits as long as it takes.
    poll_s: while waiting, how often to ask the learner where the session stands.
    end_wait_s: how long to wait at the end for the learner to have taken SessionEnded.
    """

    robot: str
    session: str
    task: Task
    source: str = "virtual"
    user: VirtualUser | None = None
    seed: int = 0
    demonstrations: int = 3
    wait_for_learner: bool = True
    turn_timeout_s: float = 0.0
    poll_s: float = 5.0
    end_wait_s: float = 10.0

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
        if not self.turn_timeout_s >= 0:
            raise ValueError(f"turn_timeout_s must be >= 0 (0: no limit), got"
                             f" {self.turn_timeout_s}")
        for name in ("poll_s", "end_wait_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    def describe(self) -> str:
        """One line for the log."""
        who = {"web": "given on the page", "terminal": "typed at the terminal",
               "stdin": "given as action ids on standard input",
               "zenoh": f"given as action ids on {SessionKeys(self.robot, self.session).observed}",
               "ros2": "given as action ids on a ROS 2 topic"}.get(self.source)
        if self.source == "virtual":
            who = f"of virtual user {self.user.name!r}, seed {self.seed}"
        limit = f"up to {self.turn_timeout_s:g} s" if self.turn_timeout_s else "without a limit"
        pace = (f"waiting {limit} for the learner's turns" if self.wait_for_learner
                else "not waiting for the learner")
        return (
            f"robot {self.robot!r}, session {self.session!r}, task {self.task.name!r},"
            f" {self.demonstrations} demonstrations {who}, {pace}"
        )


@dataclass
class _Turn:
    """The learner's turn after the action `step` of `demo`."""

    demo: int
    step: int
    since_s: float
    question_id: str | None = None
    retraction: bool = False  # the turn of a retraction: it ends with TurnEnded(retracted)
    review: bool = False  # a turn of the question phase after demonstration `demo`


class CaptureService:
    """The capture's state, driven one message at a time by one worker thread.

    `start()` resumes the session where the learner has it and publishes the first action;
    every incoming message (and `tick`) then decides whether the next one goes out. `done`
    when `finished` (every demonstration published and the end taken) or `failed` (the
    reason it stopped early).
    actions: defaults to the virtual user's `demonstrations(...)`.
    clock:   monotonic seconds, for the turn deadline and the polls.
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
        self.writer = MessageWriter(bus, publisher=SERVICE)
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
        self._ending_since: float | None = None  # SessionEnded published, not yet confirmed
        self._polled_s = 0.0
        self._missing: list[tuple[str, bytes]] = []  # what the last poll found the learner lacks
        self._learners = LearnerWatch(config.robot)
        self.learner_alive_key = alive_key(config.robot, LEARNER)
        # What the learner may lack: everything sent since its last TurnEnded.
        self._in_flight: list[tuple[str, str, int, bytes]] = []  # key, channel, seq, payload
        self._last: str | None = None  # the last action of the demonstration, retractable
        self._quit = False  # the person quit: the session ends once the phase is over
        self.retractions = 0  # actions this capture took back

    @property
    def done(self) -> bool:
        return self.finished or self.failed is not None

    @property
    def demo_open(self) -> bool:
        """A demonstration is started and not ended."""
        return self._open

    @property
    def ending(self) -> bool:
        """SessionEnded is published and the learner has not yet confirmed it."""
        return self._ending_since is not None and not self.finished

    @property
    def can_retract(self) -> bool:
        """`retract` would take an action back now."""
        return (not self.done and self._ending_since is None and self._open
                and self._last is not None
                and not (self._turn is not None and self._turn.retraction))

    @property
    def waiting(self) -> bool:
        """Waiting for the learner's turn to end."""
        return self._turn is not None

    @property
    def reviewing(self) -> bool:
        """Waiting for the learner's question phase after the demonstration `demo - 1`."""
        return self._turn is not None and self._turn.review

    def subscriptions(self) -> list[str]:
        """What its role subscribes to (schemas/topology.py), of its session."""
        return ROLES[SERVICE].subscription_keys(self.config.robot, self.config.session)

    # -- the worker's entry points ----------------------------------------------------------

    def start(self) -> None:
        """Resume the session where the learner has it; publish the first action (and with
        no waiting, every action available)."""
        if self.started:
            return
        self.started = True
        if self.config.wait_for_learner:
            self._resume(self._learner_state())
        self._advance()

    def on_message(self, key: str, payload: bytes) -> None:
        if self._learners.is_token(key):
            if self._learners.came(payload, self.clock()):
                self._check_learner("is back")
            return
        try:
            _, session, channel = parse_channel_key(key)
        except ValueError as exc:
            self._report(key, str(exc), ErrorCode.BAD_KEY)
            return
        if session != self.config.session:
            return
        try:
            message = decode(channel, payload)
        except Malformed as exc:
            self._report(key, f"not a {channel} message: {exc}", ErrorCode.MALFORMED)
            return
        if message.session != session:
            self._report(key, f"message of session {message.session!r} on this key",
                         ErrorCode.SESSION_MISMATCH)
            return
        self._on_learner(message)

    def tick(self, now_s: float) -> None:
        self._report_refused()
        if not self.started or self.done:
            return
        if self._learners.due(now_s) and self._check_learner(None):
            self._learners.answered()
        if self._ending_since is not None:
            if now_s - self._polled_s >= 1.0:
                self._polled_s = now_s
                self._check_learner(None)
            if not self.finished and now_s - self._ending_since >= self.config.end_wait_s:
                log.warning("%s: the learner has not confirmed the end of session %s after"
                            " %g s; stopping all the same", SERVICE, self.config.session,
                            self.config.end_wait_s)
                self.finished = True
            return
        t = self._turn
        if t is None:
            self._advance()  # a person may have typed the next action
            return
        limit = self.config.turn_timeout_s
        if limit and now_s - t.since_s >= limit:
            waiting_for = (f"the answer to question {t.question_id!r}" if t.question_id
                           else "a question or no-question")
            self._report(self.keys.action,
                         f"the learner's turn after demonstration {t.demo} step {t.step} took"
                         f" over {limit:g} s (waiting for {waiting_for}); capture stopped",
                         ErrorCode.INTERNAL)
            self.failed = "the learner did not end its turn within --turn-timeout"
            self._turn = None
        elif now_s - self._polled_s >= self.config.poll_s:
            self._polled_s = now_s
            self._check_learner(None)

    # -- the turn ----------------------------------------------------------------------------

    def _on_learner(self, message: Message) -> None:
        t = self._turn
        if t is None:
            return
        match message:
            case QuestionAsked(demo=d, step=s, question_id=qid) if (d, s) == (t.demo, t.step):
                t.question_id = qid
            case TurnEnded(demo=d, step=s, outcome=outcome) if (d, s) == (t.demo, t.step) and (
                    not t.retraction or outcome == "retracted"):
                self._turn_over(outcome)
                self._advance()

    def _turn_over(self, outcome: str, step: int | None = None) -> None:
        """The turn (or, in the question phase, the turn `step`) ended with `outcome`."""
        t = self._turn
        self._turn = None
        self._in_flight.clear()
        self._missing.clear()
        if t is not None and t.review and outcome in PHASE_GOES_ON:
            self._turn = _Turn(t.demo, (t.step if step is None else step) + 1, self.clock(),
                               review=True)

    def _sent(self, channel: str, message: Message) -> None:
        self._in_flight.append((getattr(self.keys, channel), channel, message.seq,
                                encode(message)))

    def _learner_state(self) -> dict | None:
        """The learner's rpc/session reply for this session ({} if it does not know it),
        None if no learner answered."""
        selector = f"{rpc_key(self.config.robot, 'session')}?session={self.config.session}"
        state = query_json(self.writer.bus, selector, service=LEARNER)
        return state if state is None or "error" not in state else {}

    def _resume(self, state: dict | None) -> None:
        """Continue a session the learner already has (state: its rpc/session reply)."""
        if not state:
            return
        c = self.config
        if state.get("demo_open"):
            demo, step = int(state["demo"]), int(state["actions"])
        elif int(state.get("demos_ended", 0)) > 0:
            demo, step = int(state["demo"]) + 1, 0
        else:
            return  # known, but nothing demonstrated yet
        self.demo, self.step, self._open = demo, step, bool(state.get("demo_open"))
        if state.get("review") is not None:  # the question phase after demo - 1 goes on
            self._turn = _Turn(demo - 1, int(state["review"]), self.clock(), review=True)
            log.info("%s: session %s resumes in the question phase after demonstration %d",
                     SERVICE, c.session, demo)
            return
        if demo >= c.demonstrations and not self._open:
            log.info("%s: session %s already has its %d demonstrations; nothing to do",
                     SERVICE, c.session, demo)
            if state.get("finished"):
                self.finished = True
            else:
                self._end_session()  # the end itself was not taken
            return
        self.actions.skip_to(demo, step)
        if state.get("turn_open"):
            self._turn = _Turn(demo, int(state["step"]), self.clock())
            turn_end = state.get("turn_end") or {}
            if (turn_end.get("demo"), turn_end.get("step")) == (demo, int(state["step"])):
                self._turn = None
        log.info("%s: session %s resumes at demonstration %d, action %d%s", SERVICE, c.session,
                 demo + 1, step + 1, " (waiting for the learner's turn)" if self._turn else "")

    def _check_learner(self, why: str | None) -> bool:
        """Ask the learner where the session stands: take a turn end it missed, give it again
        what it lacks, notice the end of the session taken. False if no learner answered
        (True when there is nothing to ask)."""
        if self.done or (self._turn is None and self._ending_since is None):
            return True
        state = self._learner_state()
        if state is None:
            return False
        lacks = self._lacking(state.get("streams", {}))
        # A message may still be on its way (or in the learner's queue): what a poll finds
        # missing goes again only if the poll before found it missing too. A learner that
        # came back lost what it had not taken.
        resend = lacks if why is not None else [m for m in lacks if m in self._missing]
        self._missing = [m for m in lacks if m not in resend]
        for key, payload in resend:
            self.writer.bus.publish(key, payload)
        if why is not None or resend:
            where = ("at the end of the session" if self._turn is None else
                     f"during the turn after demonstration {self._turn.demo} step"
                     f" {self._turn.step}")
            log.warning("%s: the learner %s %s; published again %d message(s) it lacked",
                        SERVICE, why or "lacked messages", where, len(resend))
        if self._ending_since is not None:
            if (state.get("finished") or not state) and not lacks:
                self.finished = True  # taken (or the session is unknown: nothing to end)
            return True
        t, end = self._turn, state.get("turn_end") or {}
        if t is not None and not lacks and _ended(t, end):
            log.warning("%s: the end of the turn after demonstration %d step %d did not arrive;"
                        " taken from the learner's state", SERVICE, t.demo, t.step)
            self._turn_over(end.get("outcome", ""), int(end["step"]))
            if self._turn is not None and state.get("review") is None:
                self._turn = None  # the learner's phase is over: its last end was lost too
            self._advance()
        return True

    def recorded(self) -> bool | None:
        """Whether a recorder holds the last message this capture published on each of its
        keys (rpc/recorded); None if no recorder answers."""
        mine = {key: self.writer.next_seq(key) - 1 for key in (self.keys.demo, self.keys.action)}
        mine = {key: seq for key, seq in mine.items() if seq >= 0}
        selector = f"{rpc_key(self.config.robot, 'recorded')}?session={self.config.session}"
        try:
            replies = self.writer.bus.query(selector, timeout_s=2.0)
        except Exception as exc:
            log.warning("%s: rpc/recorded: %s", SERVICE, exc)
            return None
        answered = False
        for _, payload in replies:
            try:
                held = {(h["key"], h["publisher"], h["epoch"]): h["seq"]
                        for h in json.loads(payload)["held"]}
            except (ValueError, KeyError, TypeError):
                continue
            answered = True
            if all(held.get((key, SERVICE, self.writer.epoch), -1) >= seq
                   for key, seq in mine.items()):
                return True
        return False if answered else None

    def _lacking(self, streams: dict) -> list[tuple[str, bytes]]:
        out = []
        for key, channel, seq, payload in self._in_flight:
            taken = streams.get(channel, {}).get(SERVICE) or {}
            if taken.get("epoch") != self.writer.epoch or int(taken.get("seq", -1)) < seq:
                out.append((key, payload))
        return out

    def _advance(self) -> None:
        """Publish what the source has until a turn must be waited for, or nothing is left."""
        while self._turn is None and not self.done and self._ending_since is None:
            if not self._open and (self._quit or self.demo >= self.config.demonstrations):
                self._end_session()
                return
            if not self._prompted:
                self._prompted = True
                self.actions.prompt(self.demo, self.step)
            item = self.actions.next()
            if item is None:
                return
            self._prompted = False
            if item is Signal.START:
                self._start_demo()
            elif item is Signal.END:
                self._end_demo()
            elif item is Signal.QUIT:
                self._quit = True
                self._end_demo()
            elif item is Signal.UNDO:
                why = self.retract("person")
                if why:
                    log.info("%s: %s", SERVICE, why)
            else:
                self._publish_action(item)

    def retract(self, by: str = "person") -> str | None:
        """Take the last action of the demonstration going on back, during its turn or
        after it (ActionRetracted); why it cannot be, or None. One action, the last: then
        the one before it is not the last one (it was folded in with that one seen)."""
        if not self.can_retract:
            return ("nothing to take back: only the last action of a demonstration going on"
                    " can be, once")
        action, self._last = self._last, None
        self.retractions += 1
        self.step -= 1
        self._sent("action", self.writer.send(
            self.keys.action, ActionRetracted, self.config.session, demo=self.demo,
            step=self.step, action=action, by=by))
        log.info("%s: action %d of demonstration %d (%s) taken back by the %s", SERVICE,
                 self.step + 1, self.demo + 1, action, by)
        self.actions.retracted()
        self._prompted = False
        if self.config.wait_for_learner:
            self._turn = _Turn(self.demo, self.step, self.clock(), retraction=True)
            self._polled_s = self.clock()
        return None

    def _start_demo(self) -> None:
        if self._open:
            return  # started already (a second press)
        self._open = True
        self._last = None
        self.step = 0
        self._sent("demo", self.writer.send(self.keys.demo, DemoStarted, self.config.session,
                                            demo=self.demo))

    def _publish_action(self, action: int) -> None:
        c, session = self.config, self.config.session
        self._start_demo()
        self._sent("action", self.writer.send(
            self.keys.action, ActionObserved, session,
            demo=self.demo, step=self.step, action=self.task.ids[action],
        ))
        self._last = self.task.ids[action]
        if c.wait_for_learner:
            self._turn = _Turn(self.demo, self.step, self.clock())
            self._polled_s = self.clock()
        self.step += 1

    def _end_demo(self) -> None:
        if not self._open:
            return  # "end" with nothing demonstrated: nothing to end
        self._sent("demo", self.writer.send(
            self.keys.demo, DemoEnded, self.config.session, demo=self.demo, actions=self.step
        ))
        log.info("demonstration %d of %d done: %d actions",
                 self.demo + 1, self.config.demonstrations, self.step)
        if self.config.wait_for_learner:  # the question phase after it
            self._turn = _Turn(self.demo, self.step, self.clock(), review=True)
            self._polled_s = self.clock()
        self._open = False
        self._last = None
        self.demo += 1
        self.step = 0

    def _end_session(self) -> None:
        if self._ending_since is not None or self.finished:
            return
        self._sent("demo", self.writer.send(self.keys.demo, SessionEnded, self.config.session,
                                            demos=self.demo))
        if not self.config.wait_for_learner:
            self.finished = True
            return
        self._ending_since = self._polled_s = self.clock()
        if self._learner_state() is None:  # no learner answers: nobody to confirm the end to
            self.finished = True

    def refuse(self, key: str, reason: str, code: ErrorCode = ErrorCode.MALFORMED) -> None:
        """An input refused before it reached on_message (run_service: too large, ...)."""
        self._report(key, reason, code)

    def _report_refused(self) -> None:
        """What the source refused (an unknown action id, ...): one error each."""
        for e in self.actions.errors():
            self._report(e.where, e.reason, e.code)

    def _report(self, key: str, reason: str, code: ErrorCode) -> None:
        """The one place an error is handled: one ErrorReported, one log line (a summary
        line under a flood)."""
        self.refusals.refused(key, reason)
        self.writer.error(self.keys.error, self.config.session, SERVICE, key, reason, code)


def _ended(t: _Turn, end: dict) -> bool:
    """Whether the learner's last TurnEnded (rpc/session's turn_end) ends the turn t (in
    the question phase: t or a later turn of the same phase)."""
    if t.review:
        return (end.get("phase") == "review" and end.get("demo") == t.demo
                and int(end.get("step", -1)) >= t.step)
    return ((end.get("demo"), end.get("step")) == (t.demo, t.step)
            and (not t.retraction or end.get("outcome") == "retracted"))
