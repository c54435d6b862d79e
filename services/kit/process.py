"""What every service's process does, in one place: `serve_process`.

    def run(args):
        options = zenoh_options(args)                   # services/runtime: Zenoh's part
        config = config_from_args(args, options.robot)
        return serve_process(SERVICE, options.robot, open_bus(options),
                             lambda bus, stop, resources: plan(config, bus),
                             about=config.describe())

In this order: log lines in one format; SIGINT and SIGTERM to a stop event (signals.py); the
bus opened (the runtime's `open_bus(options)`, passed in: the kit imports no zenoh); the
service planned on it (a `Plan`: its worker, what it subscribes to, serves, waits for and
watches); its subscriptions, then its queryables, then its liveliness tokens (its role's, of
schemas/topology.py), so that whoever waits for a token finds it listening; the peers'
tokens waited for (its role's `waits_for` unless the plan names them); the liveliness
watches; the worker started and run until the stop event (or until it is done); its finish.

Exit codes: 0 when stopped or done; 1 when it does not start (one line "<role>: not
starting: <why>" in the log), or what the plan's finish returns.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager, ExitStack
from dataclasses import dataclass, field

from taskpref.schemas.keys import alive_key
from taskpref.schemas.topology import ROLES

from .bootstrap import configure_logging
from .bus import GONE, Bus, LivelinessHandler, QueryHandler
from .liveliness import wait_for_peers
from .ordering import StreamOrder
from .signals import StopSignal
from .worker import Inbox, Service, lanes_of, run_service, takes_sources

__all__ = ["Plan", "Watch", "serve_process"]



@dataclass(frozen=True)
class Watch:
    """A liveliness watch, declared once the peers are up: in zenoh 1.10.2 a liveliness
    subscriber with history declared and undeclared on the same key in the same session (the
    wait) leaves one declared earlier deaf to the token's next coming.

    on_change None: the events reach the worker as messages on the token's key (b"" a token
    came, GONE it went), in order with the rest (a learner that restarts, one that goes)."""

    key_expr: str
    on_change: LivelinessHandler | None = None
    history: bool = False  # also once for each token there now


@dataclass(frozen=True)
class Plan:
    """One service's process on a bus: what serve_process does with it, in its order.

    worker:       the Service run on one thread until the stop event (or `until()`); or
    run:          run(stop) instead of that (a recorder writes its file its own way).
    prepare:      once subscribed, before the queryables and tokens: what else comes first
                  (a learner asks the others which sessions they hold); why it must not
                  start (another dialogue runs), or None.
    tokens:       liveliness keys it holds besides its role's (a learner's member token).
    peers:        liveliness keys it waits for (None: its role's `waits_for`), for up to
                  peer_timeout_s (0: until they come).
    finish(stop): after the run: the exit code (None: 0).
    inbox:        the worker's, if the plan hands it out before the run (input given on
                  another thread wakes it: Inbox.wake); None: one of serve_process's.
    """

    worker: Service | None = None
    subscriptions: Sequence[str] = ()
    prepare: Callable[[], str | None] | None = None
    queryables: Mapping[str, QueryHandler] = field(default_factory=dict)
    tokens: Sequence[str] = ()
    peers: Sequence[str] | None = None
    peer_timeout_s: float = 0.0
    watches: Sequence[Watch] = ()
    start: Callable[[], None] | None = None
    run: Callable[[threading.Event], None] | None = None
    until: Callable[[], bool] | None = None
    ordered: bool = False  # messages in each publisher's order across keys (ordering.py)
    tick_s: float = 0.05
    finish: Callable[[threading.Event], int | None] | None = None
    inbox: Inbox | None = None

    def __post_init__(self):
        if (self.worker is None) == (self.run is None):
            raise ValueError("a Plan has a worker or a run of its own, one of the two")
        if self.inbox is not None and self.ordered:
            raise ValueError("a Plan's own inbox keeps its own order: give it the StreamOrder")


# plan(bus, stop event, resources): the Plan; what must live as long as the process (a voice,
# a page's server, a file) goes into `resources`, closed after the run, before the bus.
Planner = Callable[[Bus, threading.Event, ExitStack], Plan]


def serve_process(role: str, robot: str, bus: AbstractContextManager[Bus], plan: Planner, *,
                  about: str = "", stop: StopSignal | None = None) -> int:
    """Run one service of `role` (a role of schemas/topology.py) for `robot` as its process
    on the bus `bus` opens; the exit code. `about`: its configuration, logged at the start.
    stop: a StopSignal of the caller's (default a new one)."""
    configure_logging()
    log = logging.getLogger(f"taskpref.{role}")
    if about:
        log.info("%s: %s", role, about)
    stop = stop or StopSignal()
    with stop, ExitStack() as resources:
        opened = resources.enter_context(bus)
        code = _serve(role, robot, opened, plan(opened, stop.event, resources), stop.event,
                      log)
    if code is None:
        return 1
    log.info("%s: stopped%s", role, f" ({stop.received.name})" if stop.received else "")
    return code


def _serve(role: str, robot: str, bus: Bus, plan: Plan, stop: threading.Event,
           log: logging.Logger) -> int | None:
    """The plan's steps in order; None if it did not start (said in the log)."""
    inbox = plan.inbox or Inbox(StreamOrder() if plan.ordered else None,
                                limit=bus.payload_limit, lanes=lanes_of(plan.worker))
    sourced = {"sources": True} if takes_sources(plan.worker) else {}
    for key_expr in plan.subscriptions:
        bus.subscribe(key_expr, inbox.put, **sourced)
    refused = plan.prepare() if plan.prepare is not None else None
    if refused:
        log.error("%s: not starting: %s", role, refused)
        return None
    for key_expr, handler in plan.queryables.items():
        bus.serve(key_expr, handler)
    own = ROLES[role]
    for key in (alive_key(robot, role), *(alive_key(robot, t) for t in own.tokens),
                *plan.tokens):
        bus.alive(key)
    peers = [alive_key(robot, p) for p in own.waits_for] if plan.peers is None else plan.peers
    not_up = wait_for_peers(bus, peers, stop, plan.peer_timeout_s, who=role)
    if stop.is_set():
        return 0
    if not_up:
        log.error("%s: not starting: %s", role, not_up)
        return None
    for watch in plan.watches:
        bus.watch_liveliness(watch.key_expr, watch.on_change or _into(inbox),
                             history=watch.history)
    if plan.start is not None:
        plan.start()
    if plan.run is not None:
        plan.run(stop)
    else:
        run_service(bus, plan.worker, (), stop, tick_s=plan.tick_s, until=plan.until,
                    inbox=inbox)
    code = plan.finish(stop) if plan.finish is not None else None
    return 0 if code is None else code


def _into(inbox: Inbox) -> LivelinessHandler:
    """Token events as messages on the token's key: b"" it came, GONE it went."""
    return lambda key, alive: inbox.put(key, b"" if alive else GONE)
