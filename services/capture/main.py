"""Publish one session's demonstrations, action by action, at the pace of the learner's turns.

    taskpref capture --robot r1 --session s1              # 3 demonstrations of user "classic"
    taskpref capture --session s2 --user deli --seed 4 --demos 10
    taskpref capture --session s3 --source terminal       # a person types the actions
    detector | taskpref capture --session s4 --source stdin   # action ids, one per line
    taskpref capture --session s5 --source zenoh  # ids put on taskpref/<robot>/s5/observed

Starts once the learner and the dialogue are up (--wait-for), continues the session where
the learner has it (run it again with the same options after a crash), and exits 0 when
every demonstration is published, 1 if a turn outlasts --turn-timeout (no limit by default).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from typing import TYPE_CHECKING

from taskpref.schemas.keys import SessionKeys, alive_key
from taskpref.schemas.shipped import default_task_path, default_user_paths, task_file, user_file
from taskpref.schemas.topology import CAPTURE as SERVICE
from taskpref.schemas.topology import RECORDER, ROLES

if TYPE_CHECKING:  # the service and the bus are imported when the capture runs
    from taskpref.services.kit.bus import Bus
    from taskpref.services.kit.process import Plan
    from taskpref.services.kit.worker import Inbox

    from .given import GivenActions
    from .service import CaptureConfig, CaptureService
    from .sources import TerminalActions

__all__ = ["add_arguments", "run", "config_from_args", "plan"]

log = logging.getLogger(__name__)

# --source: who demonstrates (the page's and the ROS 2 node's are their own commands)
COMMAND_SOURCES = ("virtual", "terminal", "stdin", "zenoh")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    add_zenoh_arguments(parser, role=SERVICE)
    users = default_user_paths()
    g = parser.add_argument_group("capture")
    g.add_argument("--session", default="s1", help="session name (one key chunk)")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped task name (default sandwich)")
    g.add_argument("--source", choices=COMMAND_SOURCES, default="virtual",
                   help="who demonstrates: a virtual user, a person at this terminal, action"
                   " ids one per line on standard input (stdin), or action ids another"
                   " program puts on taskpref/<robot>/<session>/observed (zenoh; see"
                   " docs/robots.md); a person on a page: `taskpref ui`, a ROS 2 robot:"
                   " `taskpref ros2`")
    g.add_argument("--user", type=user_file, default=users[0] if users else None,
                   help="virtual user file or shipped user name (default classic)")
    g.add_argument("--seed", type=int, default=0, help="seed of the virtual user's draws")
    g.add_argument("--demos", type=int, default=3, help="demonstrations in the session")
    g.add_argument("--no-wait", dest="wait_for_learner", action="store_false",
                   help="publish actions without waiting for the learner's turns")
    g.add_argument("--turn-timeout", type=float, default=0.0,
                   help="seconds a learner's turn may take, answer included; 0 (default):"
                   " as long as it takes")
    g.add_argument("--wait-for", default=",".join(ROLES[SERVICE].waits_for),
                   help="comma-separated services whose liveliness tokens must be up before"
                   " the first action ('' for none)")
    g.add_argument("--peer-timeout", type=float, default=0.0,
                   help="seconds to wait for them; 0 (default): until they come")
    g.add_argument("--linger", type=float, default=30.0, metavar="SECONDS",
                   help="at the end, how long to wait for a recorder that went away to come"
                   " back for the session's last messages (default 30; 0: do not wait)")


def run(args: argparse.Namespace) -> int:
    from taskpref.services.kit.process import serve_process
    from taskpref.services.runtime import open_bus, zenoh_options

    options = zenoh_options(args)
    config = config_from_args(args, options.robot)
    peers = [alive_key(config.robot, p.strip()) for p in args.wait_for.split(",") if p.strip()]
    return serve_process(
        SERVICE, config.robot, open_bus(options),
        lambda bus, stop, resources: plan(config, bus, peers=peers,
                                          peer_timeout_s=args.peer_timeout, linger_s=args.linger),
        about=config.describe(),
    )


def plan(config: CaptureConfig, bus: Bus, *, peers: list[str], peer_timeout_s: float = 0.0,
         linger_s: float = 30.0) -> Plan:
    """The capture on the bus: once `peers` are up it publishes the demonstrations, then
    lingers for a recorder to hold the last of them. The learners' tokens (alive/learner and
    their member tokens) reach it as messages: one coming or going may move the session;
    actions given on another thread (stdin, zenoh) wake it."""
    from taskpref.services.kit.process import Plan, Watch
    from taskpref.services.kit.worker import Inbox

    from .service import CaptureService

    inbox = Inbox(limit=bus.payload_limit)
    service = CaptureService(config, bus, _actions(config, bus, inbox))
    recorder = PresenceWatch()

    def finish(stop: threading.Event) -> int:
        linger_for_recorder(service, recorder, stop, linger_s)
        return _outcome(service)

    return Plan(
        service, service.subscriptions(), peers=peers, peer_timeout_s=peer_timeout_s,
        watches=[Watch(f"{service.learner_alive_key}/**"),
                 Watch(alive_key(config.robot, RECORDER), recorder.changed, history=True)],
        start=service.start, until=lambda: service.done, finish=finish, inbox=inbox,
    )


class PresenceWatch:
    """Whether a liveliness token is up now, and whether it ever was (fed by the bus)."""

    def __init__(self):
        self.present = False
        self.seen = False
        self._changed = threading.Condition()

    def changed(self, key: str, alive: bool) -> None:
        with self._changed:
            self.present = alive
            self.seen = self.seen or alive
            self._changed.notify_all()


def linger_for_recorder(service: CaptureService, recorder: PresenceWatch,
                        stop: threading.Event, wait_s: float, *, poll_s: float = 0.5) -> None:
    """Stay before exiting until a recorder holds this session's last messages
    (rpc/recorded): they live in this process's publisher caches, which end with it. A
    recorder that is up has them within moments; one that went away (killed, or its router
    restarted) fetches them from the caches when it is back, if that is within wait_s. With
    no recorder ever seen, there is nothing to wait for."""
    if not recorder.seen or wait_s <= 0:
        return
    deadline = time.monotonic() + wait_s
    said = False
    while not stop.is_set():
        if service.recorded():
            if said:
                log.info("%s: the recorder holds the session's last messages", SERVICE)
            return
        if time.monotonic() >= deadline:
            log.warning("%s: no recorder held the session's last messages within %g s; they"
                        " are in no recording", SERVICE, wait_s)
            return
        if not said and not recorder.present:
            said = True
            log.warning("%s: the recorder is gone; waiting up to %g s for it to come back and"
                        " fetch the session's last messages", SERVICE, wait_s)
        stop.wait(poll_s)


def config_from_args(args: argparse.Namespace, robot: str) -> CaptureConfig:
    from taskpref.schemas.files import load_task, load_user

    from .service import CaptureConfig

    task = load_task(args.task)
    virtual = args.source == "virtual"
    if virtual and args.user is None:
        raise ValueError("the virtual source needs --user")
    return CaptureConfig(
        robot=robot,
        session=args.session,
        task=task,
        source=args.source,
        user=load_user(args.user, task) if virtual else None,
        seed=args.seed,
        demonstrations=args.demos,
        wait_for_learner=args.wait_for_learner,
        turn_timeout_s=args.turn_timeout,
    )


def _actions(config: CaptureConfig, bus: Bus, inbox: Inbox
             ) -> TerminalActions | GivenActions | None:
    """The source of `config`, reading already (waking the worker as items come), or None:
    the service draws the virtual user's itself."""
    from taskpref.services.kit.terminal import LineReader

    from .given import GivenActions, read_lines
    from .sources import TerminalActions

    if config.source == "terminal":
        return TerminalActions(config.task, LineReader(sys.stdin).start(), sys.stdout)
    if config.source in ("stdin", "zenoh"):
        actions = GivenActions(config.task)
        actions.wake = inbox.wake
    if config.source == "stdin":
        # Unbuffered: a daemon thread blocked in a buffered read holds the buffer's lock,
        # which the interpreter takes at exit (a fatal error).
        read_lines(open(sys.stdin.fileno(), "rb", buffering=0, closefd=False),  # noqa: SIM115
                   actions, "stdin")
        return actions
    if config.source == "zenoh":
        bus.subscribe(SessionKeys(config.robot, config.session).observed,
                      lambda key, payload: actions.give(payload, key))
        return actions
    return None


def _outcome(service: CaptureService) -> int:
    if service.failed:
        log.error("%s: %s", SERVICE, service.failed)
        return 1
    c = service.config
    if service.finished:
        log.info("%s: session %r done: %d demonstrations", SERVICE, c.session, service.demo)
    else:
        log.info("%s: stopped after %d of %d demonstrations", SERVICE, service.demo,
                 c.demonstrations)
    return 0

