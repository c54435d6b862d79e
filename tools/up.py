"""Start the router and the services as separate processes, and stop them cleanly.

`taskpref up` starts a Zenoh router (unless --no-router), the recorder, then the dashboard
(--dashboard: an .rrd per session by default; not needed by anything), the learner and the dialogue,
each its own OS process connected to the router, waits for their liveliness tokens (no
sleeps), and keeps them running until Ctrl-C or SIGTERM, when it stops them in reverse
order. `taskpref demo` is `up` plus a capture service with a virtual user: a few
demonstrations, answered by a virtual teacher, then what the robot learned, in English.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from pathlib import Path

from taskpref.schemas import keys
from taskpref.schemas.files import default_task_path, default_user_paths
from taskpref.services.bootstrap import configure_logging
from taskpref.services.bus import Bus
from taskpref.services.defaults import DEFAULT_ENDPOINT

from .supervisor import Supervisor

log = logging.getLogger("taskpref.up")

DASHBOARD_MODES = ("save", "spawn", "serve-web", "connect", "none")


def add_arguments(parser: argparse.ArgumentParser, *, demo: bool = False) -> None:
    g = parser.add_argument_group("system")
    g.add_argument("--robot", default="nemo", help="robot name, a key chunk (default nemo)")
    g.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                   help=f"the router's endpoint: it listens there and the services connect"
                        f" to it (default {DEFAULT_ENDPOINT}; tcp/0.0.0.0:7447 opens it"
                        " to other hosts)")
    g.add_argument("--no-router", action="store_true",
                   help="use a router already running at --endpoint")
    g.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                   help="the recording (default out/recordings/<robot>-<date>-<time>.mcap)")
    g.add_argument("--no-record", action="store_true", help="start no recorder")
    g.add_argument("--startup-timeout", type=float, default=30.0,
                   help="seconds to wait for each service's liveliness token (default 30)")
    g = parser.add_argument_group("learner")
    g.add_argument("--task", type=Path, default=default_task_path(), help="task file")
    g.add_argument("--strategy", choices=("P", "A", "R", "T"), default="T",
                   help="learner strategy (default T)")
    g.add_argument("--engine", choices=("exact", "montecarlo"), default="exact")
    g.add_argument("--seed", type=int, default=0, help="seed of the learner (and the virtual"
                   " user and teacher in a demo)")
    g.add_argument("--snapshot-dir", type=Path, default=Path("out/learner/snapshots"),
                   help="where the learner keeps its model snapshots")
    g = parser.add_argument_group("dialogue")
    g.add_argument("--answerer", choices=("virtual", "terminal"),
                   default="virtual" if demo else "terminal",
                   help="who answers the questions")
    g.add_argument("--user", type=Path, default=_default_user(),
                   help="virtual user file (the virtual teacher's ground truth"
                        + (" and the demonstrations" if demo else "") + ")")
    g.add_argument("--speech", action="store_true", help="speak through espeak-ng if present")
    g = parser.add_argument_group("dashboard")
    g.add_argument("--dashboard", choices=DASHBOARD_MODES, default="save",
                   help="the Rerun dashboard: save (default: out/dashboards/<session>.rrd),"
                        " spawn (a native viewer), serve-web (a web viewer on"
                        " --dashboard-bind), connect (a viewer at --dashboard-url) or none")
    g.add_argument("--dashboard-out", type=Path, default=Path("out/dashboards"), metavar="DIR",
                   help="where --dashboard save writes <session>.rrd (default out/dashboards)")
    g.add_argument("--dashboard-url", default="rerun+http://127.0.0.1:9876/proxy",
                   help="the viewer --dashboard connect streams to")
    g.add_argument("--dashboard-bind", default="127.0.0.1",
                   help="address --dashboard serve-web listens on (default 127.0.0.1)")
    if demo:
        g = parser.add_argument_group("demo")
        g.add_argument("--session", default=None,
                       help="session name (default: demo-<date>-<time>, a new session each"
                            " run; a learner resumes a session it has a snapshot of)")
        g.add_argument("--demos", type=int, default=3, help="demonstrations (default 3)")


def _default_user() -> Path:
    users = default_user_paths()
    return users[0] if users else Path("deploy/users/classic.toml")


def _validate(args: argparse.Namespace) -> None:
    keys.check_name("robot", args.robot)
    if hasattr(args, "session"):
        if args.session is None:
            args.session = time.strftime("demo-%Y%m%d-%H%M%S")
        keys.check_name("session", args.session)
    if "/" not in args.endpoint:
        raise ValueError(f"--endpoint {args.endpoint!r}: expected proto/address, e.g."
                         f" {DEFAULT_ENDPOINT}")
    for option in ("task", "user"):
        if not getattr(args, option).is_file():
            raise ValueError(f"--{option} {getattr(args, option)}: no such file")
    if getattr(args, "demos", 1) < 1:
        raise ValueError("--demos must be at least 1")


def run(args: argparse.Namespace) -> int:
    """taskpref up: the system until Ctrl-C."""
    from taskpref.services.runtime import StopSignal

    _validate(args)
    configure_logging()
    with StopSignal() as stop, Supervisor() as sup:
        _start_router(sup, args)
        with _client(args) as bus:
            _start_services(sup, bus, args)
            log.info("up: router, recorder, dashboard, learner and dialogue running for robot"
                     " %r at %s; Ctrl-C stops", args.robot, args.endpoint)
            return _supervise(sup, stop.event)


def run_demo(args: argparse.Namespace) -> int:
    """taskpref demo: the system plus a virtual user for a few demonstrations."""
    from taskpref.services.runtime import StopSignal

    _validate(args)
    configure_logging()
    with StopSignal() as stop, Supervisor() as sup:
        _start_router(sup, args)
        with _client(args) as bus:
            _follow_session(bus, args.robot, args.session)
            _start_services(sup, bus, args)
            capture = sup.start("capture", _capture_args(args))
            while (capture.running and not stop.event.is_set()
                   and not _died(sup, exclude="capture")):
                stop.event.wait(0.2)
            if stop.event.is_set():
                return 130
            if capture.process.returncode != 0:
                log.error("demo: capture exited with code %s", capture.process.returncode)
                return 1
            print(_explain(bus, args.robot, args.session))
            if args.dashboard == "save":
                rrd = args.dashboard_out / f"{args.session}.rrd"
                print(f"Dashboard: {rrd} (view it with: rerun {rrd})")
            return 0


# -- the pieces ---------------------------------------------------------------------------


def _client(args: argparse.Namespace):
    """This process's own Zenoh session, a client of the router (for waiting and queries)."""
    from taskpref.services.runtime import ZenohOptions, open_bus

    return open_bus(ZenohOptions(connect=(args.endpoint,), robot=args.robot,
                                 connect_timeout_s=args.startup_timeout))


def _start_router(sup: Supervisor, args: argparse.Namespace) -> None:
    if not args.no_router:
        sup.start("router", ["router", "--listen", args.endpoint, "--robot", args.robot])


def _start_services(sup: Supervisor, bus, args: argparse.Namespace) -> None:
    """The recorder first (so it misses nothing), then learner and dialogue, once the
    router's token is up; each waited for by its token."""
    from taskpref.services.runtime import wait_for_liveliness

    wait_for_liveliness(bus, keys.alive_key(args.robot, "router"), args.startup_timeout)
    connect = ["--connect", args.endpoint, "--robot", args.robot,
               "--connect-timeout", str(args.startup_timeout)]
    if not args.no_record:
        record = ["record", *connect, "--task", str(args.task)]
        sup.start("recorder", record + ([] if args.record is None else ["--out", str(args.record)]))
        wait_for_liveliness(bus, keys.alive_key(args.robot, "recorder"), args.startup_timeout)
    dashboard = _start_dashboard(sup, args, connect)
    sup.start("learner", ["learner", *connect, "--task", str(args.task),
                          "--strategy", args.strategy, "--engine", args.engine,
                          "--seed", str(args.seed), "--snapshot-dir", str(args.snapshot_dir)])
    dialogue = ["dialogue", *connect, "--task", str(args.task), "--answerer", args.answerer,
                "--user", str(args.user), "--seed", str(args.seed)]
    sup.start("dialogue", dialogue + ([] if args.speech else ["--no-speech"]),
              interactive=args.answerer == "terminal")
    wait_for_liveliness(
        bus, [keys.alive_key(args.robot, s) for s in ("learner", "dialogue")],
        args.startup_timeout,
    )
    if dashboard is not None:
        _wait_for_dashboard(bus, dashboard, args)


def _start_dashboard(sup: Supervisor, args: argparse.Namespace, connect: list[str]):
    """The dashboard, started beside the learner and the dialogue (it watches only)."""
    if args.dashboard == "none":
        return None
    dashboard = ["dashboard", *connect, "--task", str(args.task), "--viewer", args.dashboard,
                 "--out", str(args.dashboard_out), "--url", args.dashboard_url,
                 "--bind", args.dashboard_bind]
    if args.answerer == "virtual":  # the teacher's ground truth: KL divergence to it
        dashboard += ["--user", str(args.user), "--seed", str(args.seed)]
    return sup.start("dashboard", dashboard)


def _wait_for_dashboard(bus, child, args: argparse.Namespace) -> None:
    """Nothing depends on the dashboard: if it does not come up, the system goes on."""
    from taskpref.services.runtime import wait_for_liveliness

    try:
        wait_for_liveliness(bus, keys.alive_key(args.robot, "dashboard"), args.startup_timeout)
    except TimeoutError:
        log.error("up: the dashboard did not come up (exit code %s); going on without it",
                  child.process.poll())


def _capture_args(args: argparse.Namespace) -> list[str]:
    return ["capture", "--connect", args.endpoint, "--robot", args.robot,
            "--session", args.session, "--task", str(args.task), "--source", "virtual",
            "--user", str(args.user), "--seed", str(args.seed), "--demos", str(args.demos)]


def _supervise(sup: Supervisor, stop: threading.Event) -> int:
    """Until a stop signal; a service that dies on its own ends the run with an error."""
    while not stop.is_set():
        if _died(sup):
            return 1
        stop.wait(0.5)
    return 0


def _died(sup: Supervisor, exclude: str | None = None) -> bool:
    """A service exited on its own (the dashboard does not count: nothing needs it)."""
    dead = [c for c in sup.failed() if c.name not in (exclude, "dashboard")]
    for c in dead:
        log.error("up: %s exited on its own with code %s", c.name, c.process.returncode)
    return bool(dead)


def _follow_session(bus: Bus, robot: str, session: str) -> None:
    """Print the session as it happens: actions, the robot's words, the answers."""
    from taskpref.schemas.messages import ActionObserved, AnswerGiven, Utterance

    lock = threading.Lock()  # each channel's callback runs on its own thread: whole lines

    def show(key: str, payload: bytes) -> None:
        channel = key.rsplit("/", 1)[-1]
        try:
            m = keys.decoder_for(channel).decode(payload)
        except Exception:  # a bad message is the services' to report, not the transcript's
            return
        if isinstance(m, ActionObserved):
            line = f"  person : ({m.action})"
        elif isinstance(m, Utterance):
            line = f"  robot  : {m.text}"
        elif isinstance(m, AnswerGiven):
            line = f"  teacher: {m.answer}"
        else:
            return
        with lock:
            print(line, flush=True)

    for channel in ("action", "speech", "answer"):
        bus.subscribe(keys.channel_key(robot, session, channel), show)


def _explain(bus: Bus, robot: str, session: str) -> str:
    replies = bus.query(f"{keys.rpc_key(robot, 'explain')}?session={session}", timeout_s=5.0)
    if not replies:
        return "demo: the learner did not answer 'what have you learned?'"
    data = json.loads(replies[0][1])
    if "error" in data:
        return f"demo: {data['error']}"
    return "What I have learned:\n" + "\n".join(f"  {line}" for line in data["lines"])

