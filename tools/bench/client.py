"""What the cross-process benchmarks share: their child processes, and one client of the learner.

    with Harness(out / "children.log") as h:
        router = h.start("router", ["router", "--listen", endpoint, "--robot", robot])
        with open_bus(options) as bus:
            h.wait_alive(bus, [keys.alive_key(robot, "router")], [router], timeout_s=30)
            client = LearnerClient(bus, robot, channels=("question", "model"))
            sent = client.action(session, demo=0, step=0, action="bread")
            reply = client.receive(timeout_s=1.0)   # the learner's QuestionAsked, say
            latency_ms = (reply.received_ns - sent.published_ns) / 1e6

`Harness`: the router, learners and recorder a benchmark starts (`taskpref <command>`
processes, tools/run/supervisor.py), their output in one log; one that exits ends the run
with a BenchError that quotes the log's last lines. SIGTERM stops a benchmark as Ctrl-C does,
and neither cuts short the stopping of its children.

`LearnerClient`: one Zenoh session that plays capture (demonstrations, actions) and dialogue
(answers) for any number of sessions, with the services' two publisher streams. Its clock is
time.perf_counter_ns(): taken right before bus.publish of what it sends (`Sent.published_ns`)
and on entry of the subscriber callback that receives a reply (`Reply.received_ns`). A turn
(the learner's part after one action, services/learner/session.py) is answered by a
QuestionAsked or a NoQuestion (`replies_to`) and ends with its TurnEnded (`ends_turn`).
"""

from __future__ import annotations

import queue
import signal
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from taskpref.schemas import keys
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    Message,
    NoQuestion,
    QuestionAsked,
    SessionEnded,
    TurnEnded,
)
from taskpref.tools.run.supervisor import (
    Child,
    ChildExited,
    Supervisor,
    children_output_to,
    wait_alive,
)

__all__ = ["BenchError", "Harness", "LearnerClient", "Reply", "Sent", "ends_turn",
           "replies_to"]


class BenchError(RuntimeError):
    """The run cannot go on (a child died, a turn timed out, the learner rejected input)."""


# -- the children ---------------------------------------------------------------------------


class Harness:
    """A benchmark's child processes, their output in `log` (emptied first); all stopped on
    exit, the last started first."""

    def __init__(self, log: Path):
        self.log = log
        self.sup = Supervisor()
        self._interrupts = _Interrupts()

    def __enter__(self) -> Harness:
        self.log.write_bytes(b"")
        self._interrupts.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._interrupts.shield()  # Ctrl-C now waits until the children are stopped
        try:
            self.sup.stop_all()
        finally:
            self._interrupts.__exit__(*exc)

    def start(self, name: str, args: list[str]) -> Child:
        """`taskpref <args>` as a child named `name`, its output into the log."""
        with children_output_to(self.log):
            return self.sup.start(name, args)

    def stop(self, child: Child) -> int:
        """Stop one child now (SIGTERM, then SIGKILL); its exit code."""
        code = self.sup.stop(child)
        self.sup.children.remove(child)
        return code

    def check(self, children: Iterable[Child] | None = None) -> None:
        """BenchError if one of `children` (default: all) has exited."""
        dead = [c for c in (self.sup.children if children is None else children)
                if not c.running]
        if dead:
            raise BenchError(", ".join(f"{c.name} exited with code {c.process.returncode}"
                                       for c in dead) + self.tail())

    def wait_alive(self, bus, tokens: Iterable[str], children: Iterable[Child],
                   timeout_s: float) -> None:
        """Until the liveliness tokens are up; BenchError if a child exits first, or after
        timeout_s."""
        try:
            wait_alive(bus, tokens, children, timeout_s, slice_s=0.25)
        except (ChildExited, TimeoutError) as exc:
            raise BenchError(f"{exc}{self.tail()}") from None

    def tail(self, lines: int = 15) -> str:
        """The log's last lines, as the end of an error message."""
        try:
            text = self.log.read_text(errors="replace").splitlines()[-lines:]
        except OSError:
            return ""
        return f"\n-- last lines of {self.log} --\n" + "\n".join(text) if text else ""


class _Interrupts:
    """SIGTERM raises KeyboardInterrupt like Ctrl-C; after `shield()`, both are only noted,
    so that stopping the children is not cut short, and re-raised on exit."""

    def __init__(self):
        self._previous: dict[int, Any] = {}
        self.noted: int | None = None

    def __enter__(self) -> _Interrupts:
        if threading.current_thread() is threading.main_thread():
            self._previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, self._interrupt)
            self._previous[signal.SIGINT] = signal.getsignal(signal.SIGINT)
        return self

    def _interrupt(self, signum, frame) -> None:
        raise KeyboardInterrupt

    def _note(self, signum, frame) -> None:
        self.noted = signum

    def shield(self) -> None:
        for sig in self._previous:
            signal.signal(sig, self._note)

    def __exit__(self, exc_type, exc, tb) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        if self.noted is not None and exc_type is None:
            raise KeyboardInterrupt


# -- the learner's client ---------------------------------------------------------------------


@dataclass(frozen=True)
class Sent:
    """A message as published (its stamp_ns: the writer's time.time_ns()), and
    time.perf_counter_ns() right before bus.publish."""

    message: Message
    published_ns: int


@dataclass(frozen=True)
class Reply:
    """A message of the learner, decoded, with time.perf_counter_ns() on entry of the
    subscriber callback that received it."""

    received_ns: int
    session: str
    channel: str
    message: Message


def replies_to(m: Message, demo: int, step: int) -> bool:
    """The learner's reply to the action `step` of `demo`: a question, or none."""
    return isinstance(m, QuestionAsked | NoQuestion) and (m.demo, m.step) == (demo, step)


def ends_turn(m: Message, demo: int, step: int) -> bool:
    """The last message of the learner's turn after the action `step` of `demo`."""
    return isinstance(m, TurnEnded) and (m.demo, m.step) == (demo, step)


class _TimedBus:
    """A Bus that notes time.perf_counter_ns() right before each publish goes out."""

    def __init__(self, bus):
        self.bus = bus
        self.signer = getattr(bus, "signer", None)  # the secure profile's (MessageWriter)
        self.last_publish_ns = 0

    def publish(self, key: str, payload: bytes) -> None:
        self.last_publish_ns = time.perf_counter_ns()
        self.bus.publish(key, payload)


class LearnerClient:
    """Capture and dialogue of the robot's sessions on one bus; the learner's replies on
    `channels` (of every session) wait in a queue for `receive`. One thread sends."""

    def __init__(self, bus, robot: str, *, channels: Iterable[str] = ("question",)):
        from taskpref.services.kit.bus import MessageWriter

        self.bus = bus
        self.robot = robot
        self._timed = _TimedBus(bus)
        self._capture = MessageWriter(self._timed, publisher="capture")
        self._dialogue = MessageWriter(self._timed, publisher="dialogue")
        self._inbox: queue.SimpleQueue[tuple[int, str, bytes]] = queue.SimpleQueue()
        self.published: set[str] = set()  # keys sent on (for `forget`)
        self.status_queries = 0
        for channel in channels:
            bus.subscribe(keys.channel_key(robot, "*", channel), self._receive)

    def _receive(self, key: str, payload: bytes) -> None:
        # The receive time first: everything after it is this process's own overhead.
        self._inbox.put((time.perf_counter_ns(), key, payload))

    # capture's part
    def demo_started(self, session: str, demo: int) -> Sent:
        return self._send(self._capture, session, "demo", DemoStarted, demo=demo)

    def action(self, session: str, *, demo: int, step: int, action: str) -> Sent:
        return self._send(self._capture, session, "action", ActionObserved, demo=demo,
                          step=step, action=action)

    def demo_ended(self, session: str, demo: int, actions: int) -> Sent:
        return self._send(self._capture, session, "demo", DemoEnded, demo=demo,
                          actions=actions)

    def session_ended(self, session: str, demos: int) -> Sent:
        return self._send(self._capture, session, "demo", SessionEnded, demos=demos)

    # dialogue's part
    def answer(self, session: str, question_id: str, answer: str, source: str) -> Sent:
        return self._send(self._dialogue, session, "answer", AnswerGiven,
                          question_id=question_id, answer=answer, source=source)

    def _send(self, writer, session: str, channel: str, message_type, **fields) -> Sent:
        key = keys.channel_key(self.robot, session, channel)
        self.published.add(key)
        message = writer.send(key, message_type, session, **fields)
        return Sent(message, self._timed.last_publish_ns)

    def receive(self, timeout_s: float) -> Reply | None:
        """The next message of the learner, or None after timeout_s."""
        try:
            received_ns, key, payload = self._inbox.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None
        _, session, channel = keys.parse_channel_key(key)
        return Reply(received_ns, session, channel, keys.decoder_for(channel).decode(payload))

    def statuses(self, timeout_s: float = 5.0) -> list[dict]:
        """Every learner's rpc/status reply."""
        from taskpref.services.kit.bus import query_json_all

        self.status_queries += 1
        return query_json_all(self.bus, keys.rpc_key(self.robot, "status"), service="learner",
                              timeout_s=timeout_s)

    def session_status(self, session: str, timeout_s: float = 5.0) -> dict | None:
        """The learners' status entry of `session` (None if none has it)."""
        return next((e for status in self.statuses(timeout_s)
                     for e in status.get("sessions", []) if e["session"] == session), None)

    def live_sessions(self, timeout_s: float = 5.0) -> int:
        """Sessions the learners hold now."""
        return sum(len(status.get("sessions", [])) for status in self.statuses(timeout_s))

    def forget(self) -> None:
        """Close this process's publishers of the keys sent on so far (caches, heartbeats)."""
        self.bus.forget(self.published)
        self.published = set()
