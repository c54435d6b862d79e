"""Run a user study: each participant teaches the robot once per condition, in a
counterbalanced order, each condition its own session of its own system.

    taskpref study deploy/studies/paper.toml status     # the orders, what is done, what next
    taskpref study deploy/studies/paper.toml next --consent --note "glasses, left-handed"
    taskpref study deploy/studies/paper.toml next --participant p03
    taskpref study deploy/studies/paper.toml run --virtual   # every condition, virtual people

The study file (schemas/study.py) is checked once, at start. `next` takes the first
participant (in the file's order) with a condition not done, and that participant's next
condition: it starts `taskpref up` with the condition's learner (strategy, tau, alternation,
task) and a recorder into <out>/recordings/<session>.mcap (on a router of the study's own,
kept for the whole run, unless --no-router), publishes the session's
SessionMeta (participant, condition, its place in the order, consent, notes, the virtual
person) on taskpref/<robot>/<session>/meta, waits for the session to end and for the
recorder to hold every message of it, prints what the learner learned, and stops the
system. The session is named <study>-<participant>-<condition>. `run` does `next` until every
condition is done. The progress file (tools/study/progress.py) says what is done; a
condition stopped midway (Ctrl-C, a crash) is taken up again by the next `next`.

A real participant answers at this terminal; their demonstrations come from a capture in
another terminal (the command is printed), or, with --ui, teaches on the page of
`taskpref ui` (its address is printed); consent is confirmed once with --consent.
With --virtual, the participant's virtual person (the study file's `user`, seed) both
demonstrates and answers, with its own progress file and output folder, so that a dry run
never marks a real participant done; the services' output goes to <out>/logs/.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import re
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas import keys
from taskpref.schemas.messages import SessionEnded, SessionMeta
from taskpref.schemas.shipped import is_shipped, study_file
from taskpref.schemas.topology import STUDY
from taskpref.services.kit.defaults import DEFAULT_ENDPOINT
from taskpref.tools.run.options import DASHBOARD_MODES, SECURE_ENDPOINT, check_secure_roles
from taskpref.tools.run.supervisor import (
    Child,
    ChildExited,
    Supervisor,
    children_output_to,
    wait_alive,
)
from taskpref.tools.study.progress import Progress, Step, default_progress_path, participant_orders

if TYPE_CHECKING:
    from taskpref.schemas.study import Study

__all__ = ["add_arguments", "run", "status_lines", "meta_fields"]

log = logging.getLogger("taskpref.study")

ACTIONS = ("status", "next", "run")
UP_GRACE_S = 60.0
FINISHED_POLL_S = 2.0
STUDY_ROLE = STUDY  # its certificate under --secure (services/runtime/roles.py)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study_file", type=study_file, metavar="STUDY.toml",
                        help="the study file, or a shipped study's name (paper)")
    parser.add_argument("action", choices=ACTIONS,
                        help="status: the orders and what is done; next: the next condition;"
                             " run: every condition not done yet")
    g = parser.add_argument_group("participants")
    g.add_argument("--virtual", action="store_true",
                   help="virtual people stand in for the participants (unattended)")
    g.add_argument("--participant", default=None, metavar="ID",
                   help="with next: this participant's next condition")
    g.add_argument("--consent", action="store_true",
                   help="the participant has given their consent (needed once, before"
                        " their first condition)")
    g.add_argument("--note", default="", metavar="TEXT",
                   help="the experimenter's note on this session (recorded with it)")
    g.add_argument("--ui", action="store_true",
                   help="a real participant teaches on the page (`taskpref ui`) in place of"
                        " this terminal and a capture's")
    g.add_argument("--ui-bind", default="127.0.0.1", metavar="ADDRESS",
                   help="with --ui: the page's address (default 127.0.0.1; 0.0.0.0 for a"
                        " tablet on the network)")
    g.add_argument("--ui-port", type=int, default=8080, metavar="PORT",
                   help="with --ui: the page's port (default 8080)")
    g.add_argument("--progress", type=Path, default=None, metavar="FILE.json",
                   help="the progress file (default <out>/<study>.progress.json;"
                        " <study>.virtual.progress.json with --virtual; one kept beside the"
                        " study file before is used while it is there)")
    g.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="progress, recordings, dashboards, learner snapshots and logs"
                        " (default out/studies/<study> in the working folder, or"
                        " out/studies/<study>-virtual)")
    g = parser.add_argument_group("system")
    g.add_argument("--robot", default="nemo", help="robot name (default nemo)")
    g.add_argument("--endpoint", default=None,
                   help=f"the router's endpoint (default {DEFAULT_ENDPOINT}; with --secure"
                        f" {SECURE_ENDPOINT})")
    g.add_argument("--no-router", action="store_true",
                   help="use a router already running at --endpoint")
    g.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE.json5",
                   help="a Zenoh configuration file for the router and every service")
    g.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="the secure profile of `taskpref secure init DIR`: every process"
                        " with its role's certificate (this one's: study)")
    g.add_argument("--dashboard", choices=DASHBOARD_MODES, default="save",
                   help="the Rerun dashboard (default save: <out>/dashboards/<session>.rrd)")
    g.add_argument("--startup-timeout", type=float, default=30.0, metavar="SECONDS",
                   help="seconds to wait for the system to come up (default 30)")
    g.add_argument("--hold-timeout", type=float, default=30.0, metavar="SECONDS",
                   help="after a session, seconds to wait for the recorder to hold all of"
                        " it (default 30)")


def run(args: argparse.Namespace) -> int:
    from taskpref.schemas.study import load_study

    study = load_study(args.study_file)
    _check_options(args, study)
    out = args.out or Path("out/studies") / (study.name + ("-virtual" if args.virtual else ""))
    progress = Progress.load(args.progress or default_progress_path(study, out,
                                                                    virtual=args.virtual), study)
    if args.action == "status":
        print("\n".join(status_lines(study, progress)))
        return 0
    from taskpref.services.kit.bootstrap import configure_logging
    from taskpref.services.runtime import StopSignal

    configure_logging()
    steps = _steps(progress, args)
    if next(steps, None) is None:
        return _all_done(study, progress, args)
    with StopSignal() as stop, Supervisor() as sup:
        try:
            _start_router(sup, args, out)
        except ChildExited as exc:
            log.error("study: not started: %s (is %s taken?)", exc, args.endpoint)
            return 1
        except TimeoutError as exc:
            log.error("study: not started: %s", exc)
            return 1
        for step in _steps(progress, args):
            code = _run_step(study, progress, step, args, out, stop.event)
            if code != 0 or args.action == "next":
                return code
            args.note = ""  # a note is about one session
            args.consent = False  # and consent is one participant's
    return _all_done(study, progress, args)


def _steps(progress: Progress, args: argparse.Namespace):
    """The conditions to run, one after another; a real participant's first one only with
    their consent (ValueError before anything starts)."""
    while (step := progress.next_step(args.participant)) is not None:
        if not args.virtual and progress.consent(step.participant) is None \
                and not args.consent:
            raise ValueError(f"participant {step.participant} has not given consent yet:"
                             " give --consent once they have")
        yield step


def _all_done(study: Study, progress: Progress, args: argparse.Namespace) -> int:
    done, total = progress.counts()
    who = f"participant {args.participant}" if args.participant else "the study"
    print(f"study {study.name}: every condition of {who} is done ({done} of {total} sessions"
          f" in {progress.path})")
    return 0


def _check_options(args: argparse.Namespace, study: Study) -> None:
    from taskpref.services.runtime import check_endpoint

    keys.check_name("robot", args.robot)
    for option in ("out", "progress"):
        where = getattr(args, option)
        if where is not None and is_shipped(where):
            raise ValueError(f"--{option} {where}: inside the installed package; give a folder"
                             " of your own (the default is out/studies/<study> here)")
    if args.secure is not None and args.zenoh_config is not None:
        raise ValueError(f"--zenoh-config {args.zenoh_config} and --secure {args.secure}: give"
                         " one (--secure makes every process's configuration)")
    args.endpoint = args.endpoint or (SECURE_ENDPOINT if args.secure else DEFAULT_ENDPOINT)
    check_endpoint("--endpoint", args.endpoint)
    if args.participant is not None:
        if args.action != "next":
            raise ValueError("--participant goes with next")
        if args.participant not in {p.id for p in study.participants}:
            raise ValueError(f"--participant {args.participant}: not in {study.path} (it has"
                             f" {', '.join(p.id for p in study.participants)})")
    if args.virtual and args.consent:
        raise ValueError("--consent is for a real participant, not with --virtual")
    if args.virtual and args.ui:
        raise ValueError("--ui is a real participant's page, not with --virtual")
    if args.ui:  # the page's token beyond loopback, the same for every condition
        from taskpref.services.ui.access import hold_page_token

        args.ui_token = hold_page_token(args.ui_bind)
    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise ValueError(f"--zenoh-config {args.zenoh_config}: no such file")
    _zenoh_options(args)  # a secure profile without this role's certificate: said now
    if args.secure is not None:  # and those of the systems it starts, before its router
        check_secure_roles(args.secure, args.robot, args.endpoint, ui=args.ui)
    for option in ("startup_timeout", "hold_timeout"):
        if not getattr(args, option) > 0:
            raise ValueError(f"--{option.replace('_', '-')} {getattr(args, option)}: must be"
                             " positive")


def _start_router(sup: Supervisor, args: argparse.Namespace, out: Path) -> None:
    """The router of the whole run (unless --no-router: one is there), held across its
    sessions so that nobody takes its port between two of them."""
    from taskpref.services.runtime import open_bus

    if args.no_router:
        return
    with _children_output(args, out / "logs" / "router.log"):
        router = sup.start("router", ["router", "--listen", args.endpoint, "--robot",
                                      args.robot, *_zenoh_flags(args)])
    with open_bus(_zenoh_options(args)) as bus:
        wait_alive(bus, [keys.alive_key(args.robot, "router")], [router], args.startup_timeout,
                   slice_s=0.5)


def _zenoh_flags(args: argparse.Namespace) -> list[str]:
    """The Zenoh flags of the study's children (under --secure each shows its own role)."""
    if args.secure is not None:
        return ["--secure", str(args.secure)]
    return [] if args.zenoh_config is None else ["--zenoh-config", str(args.zenoh_config)]


def _zenoh_options(args: argparse.Namespace):
    """This process's Zenoh options: a client of the study's router (role study)."""
    from taskpref.services.runtime import ZenohOptions

    secure = {} if args.secure is None else {"secure": args.secure, "role": STUDY_ROLE}
    return ZenohOptions(config_path=args.zenoh_config, connect=(args.endpoint,),
                        robot=args.robot, connect_timeout_s=args.startup_timeout, **secure)


def _children_output(args: argparse.Namespace, path: Path):
    """Children's output into `path` for virtual people (nobody reads it live); a real
    participant's terminal keeps it (the dialogue asks there)."""
    if not args.virtual:
        return contextlib.nullcontext()
    path.parent.mkdir(parents=True, exist_ok=True)
    return children_output_to(path)


# -- status --------------------------------------------------------------------------------


def status_lines(study: Study, progress: Progress) -> list[str]:
    """The study, each participant's order with what is done, and what comes next."""
    done, total = progress.counts()
    rows = {tuple(o) for o in participant_orders(study).values()}
    n_orders = _design_size(study)
    lines = [f"study {study.name} ({study.path}): {len(study.conditions)} conditions,"
             f" {len(study.participants)} participants, {study.counterbalance.replace('_', ' ')}"
             f" of {n_orders} orders ({len(rows)} in use)",
             f"progress {progress.path}: {done} of {total} sessions done"]
    if len(study.participants) % n_orders:
        lines.append(f"note: {len(study.participants)} participants do not take the"
                     f" {n_orders} orders equally often (a multiple of {n_orders} would)")
    marks = {"done": "done", "started": "started", None: ""}
    for p in study.participants:
        cells = []
        for step in progress.steps(p.id):
            mark = marks[progress.state(p.id, step.condition)]
            cells.append(f"{step.position + 1}. {step.condition}" + (f" [{mark}]" if mark else ""))
        consent = progress.consent(p.id)
        lines.append(f"  {p.id:<10} " + "  ".join(cells)
                     + (f"  (consent: {consent})" if consent else ""))
    step = progress.next_step()
    lines.append(f"next: {step.participant} {step.condition} (session {step.session})"
                 if step else "next: nothing, every condition is done")
    return lines


def _design_size(study: Study) -> int:
    from taskpref.tools.study.counterbalance import orders

    return len(orders(study.counterbalance, len(study.conditions)))


# -- one condition -------------------------------------------------------------------------


def meta_fields(study: Study, step: Step, *, virtual: bool, notes: list[str]) -> dict:
    """The SessionMeta of a step (without the stamp fields)."""
    condition = study.condition(step.condition)
    participant = study.participant(step.participant)
    return dict(study=study.name, participant=step.participant, condition=step.condition,
                position=step.position, condition_order=list(step.order),
                strategy=condition.strategy, task=condition.task_name, demos=study.demos,
                consent="virtual" if virtual else "given", tau=condition.tau,
                alternate=condition.alternate, notes="\n".join(notes), virtual=virtual,
                user=participant.user_name if virtual else None,
                user_toml=participant.user_path.read_text() if virtual else None,
                seed=participant.seed if virtual else None)


def _up_argv(study: Study, step: Step, args: argparse.Namespace, out: Path, recording: Path
             ) -> list[str]:
    condition = study.condition(step.condition)
    participant = study.participant(step.participant)
    argv = ["up", "--no-router", "--robot", args.robot, "--endpoint", args.endpoint, "--record",
            str(recording), "--snapshot-dir", str(out / "learner"), "--task",
            str(condition.task_path), "--strategy", condition.strategy, "--seed",
            str(participant.seed), "--user", str(participant.user_path), "--dashboard",
            args.dashboard, "--dashboard-out", str(out / "dashboards"), "--startup-timeout",
            repr(args.startup_timeout)]
    argv += _zenoh_flags(args)
    if condition.tau is not None:
        argv += ["--tau", repr(condition.tau)]
    if condition.alternate:
        argv.append("--alternate")
    argv += ["--learner-options", condition.learner_options]
    if args.virtual:
        argv += ["--answerer", "virtual", "--session", step.session, "--source", "virtual",
                 "--demos", str(study.demos)]
    elif args.ui:  # the page is the dialogue and the session's capture
        argv += ["--ui", "--session", step.session, "--demos", str(study.demos), "--ui-bind",
                 args.ui_bind, "--ui-port", str(args.ui_port), *_page_words(study, condition)]
    else:
        argv += ["--answerer", "terminal"]
    return argv


def _page_words(study: Study, condition) -> list[str]:
    """What the participant's page says: the study's title, the condition's opening line and
    whether it offers "What have you learned?"; never an id (services/ui/texts.py)."""
    from taskpref.services.ui.texts import opening_for

    words = ["--title", study.title,
             "--opening", condition.opening or opening_for(condition.strategy)]
    return words if condition.explain else [*words, "--no-explain"]


def _capture_command(study: Study, step: Step, args: argparse.Namespace) -> str:
    condition = study.condition(step.condition)
    return " ".join(["taskpref", "capture", "--connect", args.endpoint, "--robot", args.robot,
                     *_zenoh_flags(args), "--session", step.session, "--task",
                     str(condition.task_path), "--source", "terminal", "--demos",
                     str(study.demos)])


def _run_step(study: Study, progress: Progress, step: Step, args: argparse.Namespace,
              out: Path, stop: threading.Event) -> int:
    """One condition of one participant, from the start of its system to its stop."""
    recording = out / "recordings" / f"{step.session}.mcap"
    progress.begin(step, consent="virtual" if args.virtual else "given", note=args.note)
    print(f"study {study.name}: {step.participant}, condition {step.position + 1} of"
          f" {len(step.order)}: {step.condition} (session {step.session})", flush=True)
    started = time.monotonic()
    logs = out / "logs" / f"{step.session}.log"
    # up stops its children one after another, each with its own grace period
    with Supervisor(grace_s=UP_GRACE_S) as sup:
        with _children_output(args, logs):
            up = sup.start("up", _up_argv(study, step, args, out, recording),
                           interactive=not (args.virtual or args.ui))
        try:
            code = _follow(study, progress, step, args, up, stop)
        except TimeoutError as exc:
            log.error("%s", exc)
            code = 1
    if code != 0:
        where = f" (the system's output: {logs})" if args.virtual else ""
        log.error("study: %s not finished; `taskpref study %s next` takes it up again%s",
                  step.session, study.path, where)
        return code
    files = _recordings(recording)
    progress.finish(step, files)
    print(f"study {study.name}: {step.session} done in {time.monotonic() - started:.0f} s;"
          f" recorded in {', '.join(map(str, files))}", flush=True)
    return 0


def _recordings(recording: Path) -> list[Path]:
    """The files a session's recorders wrote: FILE.mcap, and FILE-2.mcap, ... when it was
    taken up again (a recorder keeps the file it finds)."""
    taken = re.compile(re.escape(recording.stem) + r"(-\d+)?" + re.escape(recording.suffix))
    return sorted((p for p in recording.parent.glob(f"{recording.stem}*{recording.suffix}")
                   if taken.fullmatch(p.name)),
                  key=lambda p: (len(p.name), p.name))


def _follow(study: Study, progress: Progress, step: Step, args: argparse.Namespace,
            up: Child, stop: threading.Event) -> int:
    """Publish the session's SessionMeta, wait for its end and for the recorder to hold it."""
    from taskpref.services.kit.bus import MessageWriter
    from taskpref.services.runtime import open_bus
    from taskpref.tools.run.explain import ask

    # A bus of this session only: its publisher's cache goes with it, so the next session's
    # recorder (which fetches the caches there are) does not record this SessionMeta again.
    with open_bus(_zenoh_options(args)) as bus:
        watch = _SessionWatch(bus, args.robot, step.session)
        if not _wait_alive(bus, args, "recorder", up, stop):
            return _stopped(up, stop)
        writer = MessageWriter(bus, publisher="study")
        meta_key = keys.channel_key(args.robot, step.session, "meta")
        meta = writer.send(meta_key, SessionMeta, step.session,
                           **meta_fields(study, step, virtual=args.virtual,
                                         notes=progress.notes(step)))
        watch.published(meta_key, meta)
        if args.ui:
            from taskpref.services.ui.access import page_url

            print("study: the participant teaches on the page,"
                  f" {page_url(args.ui_bind, args.ui_port, args.ui_token)}", flush=True)
        elif not args.virtual:
            print("study: the participant answers here; their demonstrations, in another"
                  f" terminal:\n  {_capture_command(study, step, args)}", flush=True)
        asked = time.monotonic()
        while not watch.ended.wait(0.2):
            if stop.is_set() or not up.running:
                return _stopped(up, stop)
            if time.monotonic() - asked > FINISHED_POLL_S:
                # taken up again after its end: its capture has nothing to do and says nothing
                if _finished(bus, args.robot, step.session):
                    break
                asked = time.monotonic()
        if not _wait_recorded(bus, args.robot, watch, args.hold_timeout, stop):
            return 1
        ok, text = ask(bus, args.robot, step.session)
        print(("What the robot learned:\n" if ok else "") + "\n".join(
            f"  {line}" for line in text.splitlines()), flush=True)
    return 0


def _finished(bus, robot: str, session: str) -> bool:
    """Whether the learner has the session as finished (its rpc/session)."""
    from taskpref.services.kit.bus import query_json

    reply = query_json(bus, f"{keys.rpc_key(robot, 'session')}?session={session}",
                       service="learner")
    return bool(reply and reply.get("finished"))


def _stopped(up: Child, stop: threading.Event) -> int:
    if stop.is_set():
        return 130
    log.error("study: taskpref up exited with code %s before the session ended",
              up.process.returncode)
    return 1


def _wait_alive(bus, args: argparse.Namespace, service: str, up: Child,
                stop: threading.Event) -> bool:
    """The service's liveliness token, unless `up` exits or a stop comes first."""
    from taskpref.services.runtime import wait_for_liveliness

    deadline = time.monotonic() + args.startup_timeout * 3  # up waits for each in turn
    while up.running and not stop.is_set():
        try:
            wait_for_liveliness(bus, keys.alive_key(args.robot, service), 0.5)
            return True
        except TimeoutError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"study: no {service} of robot {args.robot} came up within"
                                   f" {args.startup_timeout * 3:g} s") from None
    return False


class _SessionWatch:
    """What the session's publishers have published (the highest seq per key and publisher
    stream), and whether its SessionEnded has come."""

    def __init__(self, bus, robot: str, session: str):
        self.session = session
        self.ended = threading.Event()
        self._lock = threading.Lock()
        self.latest: dict[tuple[str, str, int], int] = {}
        subscribe = bus.subscribe
        expr = f"{keys.ROOT}/{robot}/{session}/*"
        try:  # with the publishers' caches: what came before this subscriber counts too
            subscribe(expr, self._take, history=True)
        except TypeError:
            subscribe(expr, self._take)

    def _take(self, key: str, payload: bytes) -> None:
        try:
            _, _, channel = keys.parse_channel_key(key)
            message = keys.decoder_for(channel).decode(payload)
        except Exception:  # not ours to judge: the services report what they refuse
            return
        self.published(key, message)

    def published(self, key: str, message) -> None:
        with self._lock:
            stream = (key, message.publisher, message.epoch)
            self.latest[stream] = max(self.latest.get(stream, -1), message.seq)
        if isinstance(message, SessionEnded):
            self.ended.set()

    def missing(self, held: list[dict]) -> list[str]:
        """The streams whose last message the recorder does not hold (its rpc/recorded)."""
        have = {(h.get("key"), h.get("publisher"), h.get("epoch")): h.get("seq", -1)
                for h in held}
        with self._lock:
            return [f"{k} ({p}) up to seq {s}" for (k, p, e), s in self.latest.items()
                    if have.get((k, p, e), -1) < s]


def _wait_recorded(bus, robot: str, watch: _SessionWatch, timeout_s: float,
                   stop: threading.Event) -> bool:
    """Until the recorder holds every message the watch has seen of the session."""
    from taskpref.services.kit.bus import query_json

    selector = keys.rpc_key(robot, "recorded")
    deadline = time.monotonic() + timeout_s
    missing: list[str] = ["no reply from the recorder"]
    while time.monotonic() < deadline and not stop.is_set():
        reply = query_json(bus, f"{selector}?session={watch.session}", service="recorder")
        if reply is not None:
            missing = watch.missing(reply.get("held", []))
            if not missing:
                return True
        time.sleep(0.2)  # the recorder flushes its queue continuously: ask again
    log.error("study: after %g s the recorder does not hold all of %s: %s", timeout_s,
              watch.session, "; ".join(missing[:5]))
    return False


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="taskpref study", description=__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
