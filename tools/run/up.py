"""Start the router and the services as separate processes, and stop them cleanly.

`taskpref up` starts a Zenoh router (unless --no-router), the recorder, then the dashboard
(--dashboard: an .rrd per session by default; not needed by anything), the learner and the dialogue,
each its own OS process connected to the router, in the start order of schemas/topology.py,
waits for their liveliness tokens (no sleeps), and keeps them running until Ctrl-C or
SIGTERM, when it stops them in reverse order. `taskpref demo` is `up` plus a capture service
with a virtual user: a few demonstrations, answered by a virtual teacher, then what the robot
learned, in English.

Everything a child would refuse is checked before any child starts (the task and user
files, the Zenoh configuration file, the learner's options, the endpoint and whether its
port is free), and said in one line naming the file or option: `up` then starts nothing.
A child that exits while `up` waits for it ends the start at once, naming it.
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import json
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas import keys
from taskpref.schemas.shipped import (
    TASKS,
    USERS,
    ZENOH_CONFIGS,
    default_task_path,
    default_user_paths,
    missing,
    task_file,
    user_file,
    zenoh_config_file,
)
from taskpref.schemas.topology import (
    CAPTURE,
    DASHBOARD,
    DIALOGUE,
    LEARNER,
    PAGE,
    RECORDER,
    ROUTER,
    start_order,
)
from taskpref.services.kit.defaults import DEFAULT_ENDPOINT
from taskpref.services.learner.config import LEARNER_OPTIONS
from taskpref.tools.run.options import (
    DASHBOARD_MODES,
    SECURE_ENDPOINT,
    SECURE_OWN_ROLE,
    check_secure_roles,
    learner_instances,
)
from taskpref.tools.run.supervisor import Child, ChildExited, Supervisor, free_endpoint, wait_alive

if TYPE_CHECKING:
    from taskpref.services.kit.bus import Bus
    from taskpref.tools.run.transcript import Transcript

log = logging.getLogger("taskpref.up")

# How `up` waits for what a stage started: for every token, a child that exits meanwhile
# ending the start; but nothing needs the dashboard (it is waited for last, and the start
# goes on without it, said in one line), and the capture is not waited for (it ends with
# its session).
OPTIONAL = (DASHBOARD,)
NOT_AWAITED = (CAPTURE,)
DEMOS_DIR = Path("out/demos")  # a demo run's folder: <session>/ (learner/, .mcap, .rrd)


def add_arguments(parser: argparse.ArgumentParser, *, demo: bool = False) -> None:
    from taskpref.services.dialogue import add_speech_arguments

    g = parser.add_argument_group("system")
    g.add_argument("--robot", default="nemo", help="robot name, a key chunk (default nemo)")
    g.add_argument("--endpoint", default=None,
                   help=f"the router's endpoint: it listens there and the services connect"
                        f" to it (default {DEFAULT_ENDPOINT}; tcp/0.0.0.0:7447 opens it"
                        " to other hosts)"
                        + ("; if the default's port is taken, a free port, said at start"
                           if demo else "; a taken port is an error"))
    g.add_argument("--zenoh-config", type=zenoh_config_file, default=None, metavar="FILE.json5",
                   help="a Zenoh configuration file (or a shipped one by name, deploy/zenoh/)"
                        " for the router and every service; --endpoint still applies on top")
    g.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="the secure profile of `taskpref secure init DIR`: every process"
                        " with its role's certificate over mutual TLS, the router's ACL by"
                        f" role (default --endpoint {SECURE_ENDPOINT})")
    g.add_argument("--no-router", action="store_true",
                   help="use a router already running at --endpoint")
    g.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                   help="the recording (default "
                        + ("out/demos/<session>/<session>.mcap" if demo
                           else "out/recordings/<robot>-<date>-<time>.mcap") + ")")
    g.add_argument("--no-record", action="store_true", help="start no recorder")
    g.add_argument("--startup-timeout", type=float, default=30.0,
                   help="seconds to wait for each service's liveliness token (default 30)")
    g = parser.add_argument_group("learner")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped task name (default sandwich)")
    g.add_argument("--strategy", choices=("P", "A", "R", "T"), default="T",
                   help="learner strategy (default T)")
    g.add_argument("--engine", choices=("exact", "montecarlo"), default="exact")
    g.add_argument("--seed", type=int, default=0, help="seed of the learner (and the virtual"
                   " user and teacher in a demo)")
    g.add_argument("--tau", type=float, default=None,
                   help="learner T's threshold on the question score (default the learner's)")
    g.add_argument("--learner-options", choices=tuple(LEARNER_OPTIONS),
                   default="default", help="the learner's questions and rules (`taskpref"
                   " learner --help`; default: default)")
    g.add_argument("--alternate", action="store_true",
                   help="alternate frequency and disambiguation questions (the user study)")
    g.add_argument("--question-timeout", metavar="SECONDS", type=float, default=None,
                   help="an unanswered question expires after this long; 0 = never"
                        " (default the learner's)")
    g.add_argument("--snapshot-dir", type=Path,
                   default=None if demo else Path("out/learner/snapshots"),
                   help="where the learner keeps its model snapshots (default "
                        + ("out/demos/<session>/learner: a folder of each run's own"
                           if demo else "out/learner/snapshots") + "); a session an earlier"
                        " run left unfinished there is set aside, not resumed, unless it is"
                        " --session")
    g.add_argument("--learners", type=int, default=1, metavar="N",
                   help="learner processes sharing the sessions (default 1): instances main,"
                        " l2, l3, ... with their snapshots in --snapshot-dir")
    g = parser.add_argument_group("dialogue")
    g.add_argument("--answerer", choices=("virtual", "terminal"),
                   default="virtual" if demo else "terminal",
                   help="who answers the questions")
    g.add_argument("--user", type=user_file, default=_default_user(),
                   help="virtual user file or shipped user name, default classic (the virtual"
                        " teacher's ground truth"
                        + (" and the demonstrations" if demo else "") + ")")
    add_speech_arguments(parser, default="none", bare="espeak")
    g = parser.add_argument_group("dashboard")
    g.add_argument("--dashboard", choices=DASHBOARD_MODES, default="save",
                   help="the Rerun dashboard: save (default: out/dashboards/<session>.rrd),"
                        " spawn (a native viewer), serve-web (a web viewer on"
                        " --dashboard-bind), connect (a viewer at --dashboard-url) or none")
    g.add_argument("--dashboard-out", type=Path, default=None if demo else Path("out/dashboards"),
                   metavar="DIR", help="where --dashboard save writes <session>.rrd (default "
                   + ("out/demos/<session>" if demo else "out/dashboards") + ")")
    g.add_argument("--dashboard-url", default="rerun+http://127.0.0.1:9876/proxy",
                   help="the viewer --dashboard connect streams to")
    g.add_argument("--dashboard-bind", default="127.0.0.1",
                   help="address --dashboard serve-web listens on (default 127.0.0.1)")
    if demo:
        g = parser.add_argument_group("demo")
        g.add_argument("--session", default=None,
                       help="session name (default: demo-<date>-<time>-<process id>, a new"
                            " session each run; a learner resumes a session it has a"
                            " snapshot of)")
        g.add_argument("--demos", type=int, default=3, help="demonstrations (default 3)")
    else:
        g = parser.add_argument_group("session")
        g.add_argument("--session", default=None,
                       help="also start a capture of this session (demonstrations from"
                            " --source); without it, start captures yourself"
                            " (`taskpref capture`)")
        g.add_argument("--source", choices=("terminal", "virtual"), default="terminal",
                       help="who demonstrates in --session: a person typing the actions at"
                            " this terminal (default) or the virtual --user")
        g.add_argument("--demos", type=int, default=3,
                       help="demonstrations in --session (default 3)")
        _add_ui_arguments(parser)


def _add_ui_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.ui.main import add_page_arguments

    g = parser.add_argument_group("page")
    g.add_argument("--ui", action="store_true",
                   help="the person's touchscreen page (`taskpref ui`) in place of the"
                        " dialogue and of --session's capture: the person demonstrates and"
                        " answers there (--session default ui-<date>-<time>)")
    add_page_arguments(g)


def _check_ui(args: argparse.Namespace) -> None:
    """With --ui the page answers (no dialogue process) and its port must be free."""
    from taskpref.services.ui.access import hold_page_token
    from taskpref.services.ui.main import default_session
    from taskpref.services.ui.texts import PageTexts, opening_for

    PageTexts(args.title, args.opening or opening_for(args.strategy), args.explain)
    args.answerer = "web"
    if args.session is None:
        args.session = default_session()
    if not 0 <= args.ui_port <= 65535:
        raise ValueError(f"--ui-port {args.ui_port}: must be 0-65535")
    taken = _port_taken(f"tcp/{args.ui_bind}:{args.ui_port}")
    if taken:
        raise ValueError(f"--ui-port {args.ui_port}: the port is taken on {args.ui_bind}"
                         f" ({taken}); give another --ui-port")
    args.ui_token = hold_page_token(args.ui_bind)  # beyond loopback: the page's children's


def _default_user() -> Path:
    return default_user_paths()[0]


def _validate(args: argparse.Namespace, *, demo: bool = False) -> None:
    """Everything a child would refuse, checked before any child starts; ValueError (a
    FileFormatError for a file: `path: field: reason`) in one line."""
    from taskpref.schemas.files import load_task, load_user
    from taskpref.services.dialogue import speech_from_args
    from taskpref.services.learner.service import LearnerConfig
    from taskpref.services.runtime import ZenohOptions, check_endpoint

    keys.check_name("robot", args.robot)
    if demo:  # no page; the session's capture is the virtual user's
        args.ui, args.source = False, "virtual"
    if args.ui:
        _check_ui(args)
    if demo and args.session is None:
        args.session = time.strftime("demo-%Y%m%d-%H%M%S") + f"-{os.getpid()}"
    if args.session is not None:
        keys.check_name("session", args.session)
    if demo:  # everything of a demo in a folder of its own
        run_dir = DEMOS_DIR / args.session
        args.snapshot_dir = args.snapshot_dir or run_dir / "learner"
        args.dashboard_out = args.dashboard_out or run_dir
        if args.record is None and not args.no_record:
            args.record = run_dir / f"{args.session}.mcap"
    if args.demos < 1:
        raise ValueError(f"--demos {args.demos}: must be at least 1")
    if args.learners < 1:
        raise ValueError(f"--learners {args.learners}: must be at least 1")
    for option in ("task", "user", "zenoh_config"):
        path = getattr(args, option)
        if path is not None and not path.is_file():
            kind = {"task": TASKS, "user": USERS, "zenoh_config": ZENOH_CONFIGS}[option]
            raise ValueError(f"--{option.replace('_', '-')} {missing(kind, path)}")
    task = load_task(args.task)
    if _uses_user(args, demo):
        load_user(args.user, task)
    if args.startup_timeout <= 0:
        raise ValueError(f"--startup-timeout {args.startup_timeout}: must be positive")
    speech_from_args(args)  # espeak-ng, the voice, rate and pitch, the WAV folder
    if not demo and args.session is not None and args.source == "terminal" and (
            args.answerer == "terminal"):
        raise ValueError("--session with --source terminal and --answerer terminal: both"
                         " would read this terminal; give --answerer virtual, or run"
                         " `taskpref capture --source terminal` in another terminal")
    learner = {"tau": args.tau, "question_timeout_s": args.question_timeout}
    try:
        LearnerConfig(robot=args.robot, strategy=args.strategy, engine=args.engine,
                      seed=args.seed, alternate_families=args.alternate,
                      learner_options=args.learner_options,
                      **{k: v for k, v in learner.items() if v is not None})
    except ValueError as exc:
        raise ValueError(f"learner options: {exc}") from None
    _choose_endpoint(args, demo)
    check_endpoint("--endpoint", args.endpoint)
    if args.secure is not None:
        _check_secure(args)
    if args.zenoh_config is not None:  # read now: a malformed file names its line
        from taskpref.services.runtime import build_config

        build_config(ZenohOptions(config_path=args.zenoh_config, connect=(args.endpoint,)))


def _check_secure(args: argparse.Namespace) -> None:
    """Every process's certificate and config in --secure DIR, before anything starts."""
    if args.zenoh_config is not None:
        raise ValueError(f"--zenoh-config {args.zenoh_config} and --secure {args.secure}:"
                         " give one (--secure makes every process's configuration)")
    check_secure_roles(args.secure, args.robot, args.endpoint, ui=args.ui)


def _uses_user(args: argparse.Namespace, demo: bool) -> bool:
    """The user file is read by the virtual teacher and by a virtual capture."""
    return demo or args.answerer == "virtual" or (args.session is not None
                                                  and args.source == "virtual")


def _choose_endpoint(args: argparse.Namespace, demo: bool) -> None:
    """The router's endpoint: a taken port is an error, but a demo on the default endpoint
    takes a free port instead (and says which), so two demos on one host stay apart."""
    secure = getattr(args, "secure", None) is not None
    default = SECURE_ENDPOINT if secure else DEFAULT_ENDPOINT
    if args.no_router:
        args.endpoint = args.endpoint or default
        return
    chosen = args.endpoint or default
    taken = _port_taken(chosen)
    if taken and demo and args.endpoint is None:
        args.endpoint = free_endpoint()
        if secure:
            args.endpoint = "tls/localhost:" + args.endpoint.rsplit(":", 1)[1]
        print(f"demo: {chosen} is taken ({taken}); using {args.endpoint}", file=sys.stderr,
              flush=True)
        return
    if taken:
        raise ValueError(f"--endpoint {chosen}: the port is taken ({taken}): another"
                         " router or `taskpref up` may run there; give another --endpoint,"
                         " or --no-router to use the router that is there")
    args.endpoint = chosen


def _port_taken(endpoint: str) -> str | None:
    """Why a router could not listen on a tcp endpoint's port now, or None (other
    protocols are not checked)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("?", 1)[0].split("#", 1)[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit() or int(port) == 0:
        return None
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as a router binds: connections of an earlier run in TIME_WAIT do not count
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return "address already in use"
            return None  # not ours to judge: the router says it
    return None


def run(args: argparse.Namespace) -> int:
    """taskpref up: the system until Ctrl-C."""
    from taskpref.services.kit.bootstrap import configure_logging

    _validate(args)
    configure_logging()
    return _started(_up, args)


def run_demo(args: argparse.Namespace) -> int:
    """taskpref demo: the system plus a virtual user for a few demonstrations."""
    from taskpref.services.kit.bootstrap import configure_logging

    _validate(args, demo=True)
    configure_logging()
    return _started(_demo, args)


def _started(body, args: argparse.Namespace) -> int:
    """body(args), but a start that fails (a child exits, or never comes up) is one error
    line and exit code 1, once every child has been stopped."""
    try:
        return body(args)
    except ChildExited as exc:
        log.error("up: not started: %s (%s above)", exc,
                  "its error is" if len(exc.children) == 1 else "their errors are")
        return 1
    except TimeoutError as exc:
        log.error("up: not started: %s", exc)
        return 1


def _up(args: argparse.Namespace) -> int:
    from taskpref.services.runtime import StopSignal
    from taskpref.services.ui.access import page_url

    with StopSignal() as stop, claim(args.snapshot_dir), Supervisor() as sup:
        _set_aside(args)
        args.kernels = _warm_kernels()
        _start_router(sup, args)
        with _client(args) as bus:
            _start_services(sup, bus, args)
            log.info("up: %s; Ctrl-C stops", _running(sup, args))
            if args.ui:
                log.info("up: the page of session %s: %s", args.session,
                         page_url(args.ui_bind, args.ui_port, args.ui_token) if args.ui_port
                         else "on the free port the ui's log line names")
            return _supervise(sup, stop.event)


def _demo(args: argparse.Namespace) -> int:
    from taskpref.services.runtime import StopSignal

    with StopSignal() as stop, claim(args.snapshot_dir), Supervisor() as sup:
        _set_aside(args)
        args.kernels = _warm_kernels()
        _start_router(sup, args)
        with _client(args) as bus:
            transcript = _follow_session(bus, args.robot, args.session)
            capture = _start_services(sup, bus, args)[CAPTURE].children[0]
            log.info("demo: %s; the session in %s", _running(sup, args),
                     DEMOS_DIR / args.session)
            while (capture.running and not stop.event.is_set()
                   and not _died(sup, exclude=CAPTURE)):
                stop.event.wait(0.2)
                transcript.tick()
            if stop.event.is_set():
                return 130
            if capture.process.returncode != 0:
                log.error("demo: capture exited with code %s", capture.process.returncode)
                return 1
            transcript.close()
            print(_explain(bus, args.robot, args.session))
            if args.dashboard == "save":
                rrd = args.dashboard_out / f"{args.session}.rrd"
                print(f"Dashboard: {rrd} (view it with: {_rerun()} {rrd})")
            return 0


# -- the pieces ---------------------------------------------------------------------------


def _rerun() -> str:
    """The Rerun viewer installed beside this Python (rerun-sdk's `rerun`, in the venv),
    else whichever `rerun` is on PATH."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else "rerun"


def _running(sup: Supervisor, args: argparse.Namespace) -> str:
    """What this run started, each with its process id, in start order."""
    running = ", ".join(f"{c.name} (pid {c.process.pid})" for c in sup.children if c.running)
    return f"running for robot {args.robot!r} at {args.endpoint}: {running}"


KERNELS_NOTE_S = 3.0  # a warm-up still going after this long is compiling: said so


def _warm_kernels() -> threading.Thread:
    """The learning core's compiled kernels loaded into their cache (services/core/kernels.py)
    while the router, the recorder and the dashboard start: the first run after an install
    compiles them here (up to a minute on a slow machine, said in one line) rather than in
    the learner's start or first turn, and the learner then loads them in a moment. Joined
    before the learners start (_start_learners)."""

    def warm() -> None:
        from taskpref.services.core import kernels

        kernels.warm_up()

    thread = threading.Thread(target=warm, name="kernels", daemon=True)
    thread.start()
    return thread


def _kernels_ready(args: argparse.Namespace) -> None:
    thread: threading.Thread | None = getattr(args, "kernels", None)
    if thread is None:
        return
    thread.join(KERNELS_NOTE_S)
    if thread.is_alive():
        log.info("up: compiling the learning core's kernels (once after an install or an"
                 " upgrade; up to a minute on a slow machine); the learner starts after")
        started = time.monotonic()
        thread.join()
        log.info("up: kernels compiled in %.0f s, cached for the next runs",
                 time.monotonic() - started + KERNELS_NOTE_S)


def _set_aside(args: argparse.Namespace) -> None:
    """The sessions an earlier run left unfinished in the snapshot folder go to its archive
    (but --session's): this run's learner neither resumes nor announces them, so they reach
    none of this run's recordings, dashboards or tables."""
    from taskpref.services.learner.shared import set_aside

    aside = set_aside(args.snapshot_dir, keep=[args.session] if args.session else [])
    if aside:
        log.info("up: set aside %d session(s) an earlier run left unfinished in %s, not"
                 " resumed: %s (--session NAME takes one up again)", len(aside),
                 args.snapshot_dir, ", ".join(aside))


@contextmanager
def claim(snapshot_dir: Path) -> Iterator[None]:
    """Hold the learner's snapshot directory for this run: a second `up` or `demo` on it
    would start a learner that takes this one's sessions for its own. The lock is the
    kernel's (flock): it goes with the process, however it ends."""
    snapshot_dir.mkdir(parents=True, exist_ok=True)
    path = snapshot_dir / ".taskpref-up.lock"
    with open(path, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            raise ValueError(f"--snapshot-dir {snapshot_dir}: in use by another taskpref up"
                             f" or demo (pid {holder}); give another --snapshot-dir") from None
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        try:
            yield
        finally:
            lock.truncate(0)


def _client(args: argparse.Namespace):
    """This process's own Zenoh session, a client of the router (for waiting and queries)."""
    from taskpref.services.runtime import ZenohOptions, open_bus

    secure = {} if args.secure is None else {"secure": args.secure, "role": SECURE_OWN_ROLE}
    return open_bus(ZenohOptions(connect=(args.endpoint,), robot=args.robot,
                                 connect_timeout_s=args.startup_timeout, **secure))


def _zenoh_config(args: argparse.Namespace) -> list[str]:
    if args.secure is not None:  # each child shows its own role's certificate
        return ["--secure", str(args.secure)]
    return [] if args.zenoh_config is None else ["--zenoh-config", str(args.zenoh_config)]


def _start_router(sup: Supervisor, args: argparse.Namespace) -> None:
    if not args.no_router:
        sup.start("router", ["router", "--listen", args.endpoint, "--robot", args.robot,
                             *_zenoh_config(args)])


@dataclass(frozen=True)
class _Started:
    """The processes one role's start made, and the liveliness keys that say they are up."""

    children: list[Child]
    tokens: list[str]


def _start_services(sup: Supervisor, bus, args: argparse.Namespace) -> dict[str, _Started]:
    """After the router's token, the stages of the topology's start order (schemas/
    topology.py: the recorder first, so it misses nothing; then the dashboard, the learners
    and the dialogue, or with --ui the page's process; then a session's capture): each
    stage's processes started once the stage before holds its tokens, then theirs waited for.
    What each role's start made, by role."""
    router = [c for c in sup.children if c.name == ROUTER]
    wait_alive(bus, [keys.alive_key(args.robot, ROUTER)], router, args.startup_timeout)
    connect = _connect_args(args)
    started: dict[str, _Started] = {}
    for stage in start_order(page=args.ui)[1:]:
        now = {role: s for role in stage
               if (s := _STARTERS[role](sup, args, connect)) is not None}
        needed = [s for role, s in now.items() if role not in (*OPTIONAL, *NOT_AWAITED)]
        wait_alive(bus, [t for s in needed for t in s.tokens],
                   [c for s in needed for c in s.children], args.startup_timeout)
        for role in OPTIONAL:
            if role in now:
                _wait_optional(bus, role, now[role], args)
        started.update(now)
    return started


def _start_recorder(sup: Supervisor, args: argparse.Namespace, connect: list[str]
                    ) -> _Started | None:
    if args.no_record:
        return None
    record = ["record", *connect, "--task", str(args.task)]
    child = sup.start(RECORDER, record + ([] if args.record is None
                                            else ["--out", str(args.record)]))
    return _Started([child], [keys.alive_key(args.robot, RECORDER)])


def _start_learners(sup: Supervisor, args: argparse.Namespace, connect: list[str]) -> _Started:
    """--learners N: instance main, then l2, l3, ... (each waited for by its member token)."""
    from taskpref.services.learner.ring import member_key

    learner = ["learner", *connect, "--task", str(args.task), "--strategy", args.strategy,
               "--engine", args.engine, "--seed", str(args.seed),
               "--snapshot-dir", str(args.snapshot_dir)]
    if args.tau is not None:
        learner += ["--tau", repr(args.tau)]
    if args.alternate:
        learner += ["--alternate"]
    if args.learner_options != "default":
        learner += ["--learner-options", args.learner_options]
    if args.question_timeout is not None:
        learner += ["--question-timeout", repr(args.question_timeout)]
    more = learner_instances(args.learners)[1:]
    _kernels_ready(args)
    children = [sup.start(LEARNER, learner),
                *(sup.start(f"{LEARNER}-{name}", [*learner, "--instance", name]) for name in more)]
    return _Started(children, [keys.alive_key(args.robot, LEARNER),
                               *(member_key(args.robot, name) for name in more)])


def _start_dialogue(sup: Supervisor, args: argparse.Namespace, connect: list[str]) -> _Started:
    dialogue = ["dialogue", *connect, "--task", str(args.task), "--answerer", args.answerer,
                "--user", str(args.user), "--seed", str(args.seed), *_speech_args(args)]
    child = sup.start(DIALOGUE, dialogue, interactive=args.answerer == "terminal")
    return _Started([child], [keys.alive_key(args.robot, DIALOGUE)])


def _start_page(sup: Supervisor, args: argparse.Namespace, connect: list[str]) -> _Started:
    """The page's process: the dialogue of the robot and the capture of the session."""
    child = sup.start(PAGE, _ui_args(args, connect))
    return _Started([child], [keys.alive_key(args.robot, PAGE)])


def _start_capture(sup: Supervisor, args: argparse.Namespace, connect: list[str]
                   ) -> _Started | None:
    """A capture of --session (a demo's always, of its virtual user)."""
    if args.session is None:
        return None
    child = sup.start(CAPTURE, _capture_args(args, args.source),
                      interactive=args.source == "terminal")
    return _Started([child], [keys.alive_key(args.robot, CAPTURE)])


def _connect_args(args: argparse.Namespace) -> list[str]:
    return ["--connect", args.endpoint, "--robot", args.robot,
            "--connect-timeout", str(args.startup_timeout), *_zenoh_config(args)]


def _start_dashboard(sup: Supervisor, args: argparse.Namespace, connect: list[str]
                     ) -> _Started | None:
    """The dashboard, started beside the learner and the dialogue (it watches only)."""
    if args.dashboard == "none":
        return None
    dashboard = ["dashboard", *connect, "--task", str(args.task), "--viewer", args.dashboard,
                 "--out", str(args.dashboard_out), "--url", args.dashboard_url,
                 "--bind", args.dashboard_bind]
    if args.answerer == "virtual":  # the teacher's ground truth: KL divergence to it
        dashboard += ["--user", str(args.user), "--seed", str(args.seed)]
    child = sup.start(DASHBOARD, dashboard)
    return _Started([child], [keys.alive_key(args.robot, DASHBOARD)])


def _wait_optional(bus, role: str, started: _Started, args: argparse.Namespace) -> None:
    """Nothing depends on it (the dashboard): if it does not come up, the system goes on."""
    try:
        bus.wait_for_liveliness(started.tokens, args.startup_timeout)
    except TimeoutError:
        log.error("up: the %s did not come up (exit code %s); going on without it", role,
                  started.children[0].process.poll())


# What starts each role of the start order (None: this run starts none of it).
_STARTERS = {RECORDER: _start_recorder, DASHBOARD: _start_dashboard, LEARNER: _start_learners,
             DIALOGUE: _start_dialogue, PAGE: _start_page, CAPTURE: _start_capture}


def _capture_args(args: argparse.Namespace, source: str) -> list[str]:
    return ["capture", "--connect", args.endpoint, "--robot", args.robot, *_zenoh_config(args),
            "--session", args.session, "--task", str(args.task), "--source", source,
            "--user", str(args.user), "--seed", str(args.seed), "--demos", str(args.demos)]


def _ui_args(args: argparse.Namespace, connect: list[str]) -> list[str]:
    from taskpref.services.ui.texts import opening_for

    ui = ["ui", *connect, "--task", str(args.task), "--session", args.session,
          "--demos", str(args.demos), "--ui-bind", args.ui_bind, "--ui-port", str(args.ui_port),
          "--title", args.title, "--opening", args.opening or opening_for(args.strategy)]
    if not args.explain:
        ui.append("--no-explain")
    return ui + _speech_args(args)


def _speech_args(args: argparse.Namespace) -> list[str]:
    """The voice's options, for the dialogue or the page's process."""
    speech = ["--speech", args.speech, "--voice", args.voice, "--rate", str(args.rate),
              "--pitch", str(args.pitch)]
    if args.speech_out is not None:
        speech += ["--speech-out", str(args.speech_out)]
    if args.audio_player is not None:
        speech += ["--audio-player", args.audio_player]
    return speech


UI_RESTARTS = 5  # a page's process that dies is started again, this many times at most


def _restart_ui(sup: Supervisor, restarts: list[int]) -> None:
    """The page's process, killed or crashed, is started again with the same command: it
    continues the session and the open page reconnects by itself."""
    for child in sup.failed():
        if child.name == PAGE and len(restarts) < UI_RESTARTS:
            restarts.append(child.process.returncode)
            log.error("up: ui exited with code %s; starting it again (%d of at most %d; the"
                      " session goes on)", child.process.returncode, len(restarts),
                      UI_RESTARTS)
            sup.restart(child)


def _supervise(sup: Supervisor, stop: threading.Event) -> int:
    """Until a stop signal; a service that dies on its own ends the run with an error (but
    the page's process, which is started again)."""
    restarts: list[int] = []
    while not stop.is_set():
        _restart_ui(sup, restarts)
        if _died(sup):
            return 1
        stop.wait(0.5)
    return 0


def _died(sup: Supervisor, exclude: str | None = None) -> bool:
    """A service exited on its own (the dashboard does not count: nothing needs it; nor
    does a capture whose session is done)."""
    dead = [c for c in sup.failed() if c.name not in (exclude, DASHBOARD)
            and not (c.name == CAPTURE and c.process.returncode == 0)]
    for c in dead:
        log.error("up: %s exited on its own with code %s", c.name, c.process.returncode)
    return bool(dead)


def _follow_session(bus: Bus, robot: str, session: str) -> Transcript:
    """Print the session as it happens, in causal order (tools/run/transcript.py): the
    actions, the robot's words, the answers."""
    from taskpref.tools.run.transcript import CHANNELS, Transcript

    transcript = Transcript()

    def take(key: str, payload: bytes) -> None:
        channel = key.rsplit("/", 1)[-1]
        try:
            m = keys.decoder_for(channel).decode(payload)
        except Exception:  # a bad message is the services' to report, not the transcript's
            return
        transcript.on(m)

    for channel in CHANNELS:
        bus.subscribe(keys.channel_key(robot, session, channel), take)
    return transcript


def _explain(bus: Bus, robot: str, session: str) -> str:
    replies = bus.query(f"{keys.rpc_key(robot, 'explain')}?session={session}", timeout_s=5.0)
    if not replies:
        return "demo: the learner did not answer 'what have you learned?'"
    data = json.loads(replies[0][1])
    if "error" in data:
        return f"demo: {data['error']}"
    return "What I have learned:\n" + "\n".join(f"  {line}" for line in data["lines"])
