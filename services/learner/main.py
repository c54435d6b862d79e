"""The learner process: watches demonstrations, asks questions, keeps one model per session.

Subscribes to taskpref/<robot>/*/{demo,action,answer}; publishes questions and models per
session; answers taskpref/<robot>/rpc/{model,explain,status}; holds the liveliness token
taskpref/<robot>/alive/learner once it listens. Sessions are snapshotted after every change
and resumed after a restart.

    taskpref learner                                   # learner T, exact engine, local router
    taskpref learner --strategy A --question-timeout 120 --snapshot-dir out/study/snapshots
    taskpref learner --engine montecarlo --samples 100000 --connect tcp/10.0.0.2:7447
    taskpref learner --instance b        # one more learner: it takes its share of new sessions

Several learners of one robot share its sessions (services/learner/ring.py): each holds a
member token taskpref/<robot>/alive/learner/<instance>, a new session goes to one of them by
its name, and a dead learner's sessions go on at the others from the state it told them
(services/learner/replicas.py; from its snapshot files with a shared --snapshot-dir:
services/learner/shared.py).
"""

from __future__ import annotations

import argparse
import logging
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas.shipped import default_task_path, task_file
from taskpref.services.core import PAPER_TAU
from taskpref.services.kit.defaults import SNAPSHOT_DIR

from .config import ENGINES, LEARNER_OPTIONS, LearnerConfig
from .ring import Membership, member_key, member_prefix

if TYPE_CHECKING:  # the service, the core and the bus are imported when the learner runs
    from taskpref.services.core import Task
    from taskpref.services.kit.bus import Bus
    from taskpref.services.kit.process import Plan

    from .shared import SharedSnapshots

__all__ = [
    "add_arguments", "add_learner_arguments", "learner_config", "run", "plan", "join_ring",
]

log = logging.getLogger("taskpref.learner")

DEFAULT_SNAPSHOT_DIR = SNAPSHOT_DIR


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The learner's options and the Zenoh options every service takes."""
    from taskpref.services.runtime import add_zenoh_arguments

    add_learner_arguments(parser)
    add_zenoh_arguments(parser, role="learner")


def add_learner_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = LearnerConfig()
    group = parser.add_argument_group("learner")
    group.add_argument("--task", type=task_file, default=default_task_path(),
                       help="task file or shipped task name (default: sandwich)")
    group.add_argument("--strategy", choices=("P", "A", "R", "T"), default=defaults.strategy,
                       help="P passive, A always asks, R random question, T asks when the best"
                       f" score is <= tau (default {defaults.strategy})")
    group.add_argument("--criterion", choices=("entropy", "mutual_information"),
                       default=defaults.criterion,
                       help=f"question score (default {defaults.criterion})")
    group.add_argument("--tau", type=float, default=PAPER_TAU,
                       help=f"learner T's threshold on the score (default the paper's {PAPER_TAU})")
    group.add_argument("--alternate", action="store_true",
                       help="alternate frequency and disambiguation questions (the user study)")
    group.add_argument("--learner-options", choices=tuple(LEARNER_OPTIONS),
                       default=defaults.learner_options,
                       help="the learner's questions and rules: watching (the paper's"
                       " questions, one per action), review (\"how often?\" too, no"
                       " implausible or denying questions, and questions after each"
                       " demonstration), vocabulary (review's, one per action and none after)"
                       " or paper (the paper's learner); recorded with each session (default"
                       f" {defaults.learner_options})")
    group.add_argument("--engine", choices=ENGINES, default=defaults.engine,
                       help=f"posterior engine (default {defaults.engine})")
    group.add_argument("--samples", type=int, default=defaults.samples,
                       help=f"Monte-Carlo samples per row (default {defaults.samples})")
    group.add_argument("--question-timeout", metavar="SECONDS", type=float,
                       default=defaults.question_timeout_s,
                       help="an unanswered question expires after this long; 0 = never"
                       f" (default {defaults.question_timeout_s:g})")
    group.add_argument("--snapshot-dir", type=Path, default=DEFAULT_SNAPSHOT_DIR,
                       help=f"one snapshot per session, resumed on restart (default"
                       f" {DEFAULT_SNAPSHOT_DIR})")
    group.add_argument("--no-snapshots", action="store_true",
                       help="keep sessions in memory only")
    group.add_argument("--max-live-sessions", type=int, default=defaults.max_live_sessions,
                       help="sessions held in memory; beyond, the least recently active is"
                       f" archived (default {defaults.max_live_sessions})")
    group.add_argument("--new-sessions", metavar="PER_S", type=float,
                       default=defaults.new_sessions_per_s,
                       help="new sessions opened at most this often a second from one"
                       " publisher (bursts of 4 s of it; 4 times that from all together);"
                       f" beyond, refused as too_many_sessions (default"
                       f" {defaults.new_sessions_per_s:g})")
    group.add_argument("--idle-archive", metavar="SECONDS", type=float,
                       default=defaults.idle_archive_s,
                       help="archive a session without input for this long; 0 = never"
                       f" (default {defaults.idle_archive_s:g})")
    group.add_argument("--finished-archive", metavar="SECONDS", type=float,
                       default=defaults.finished_archive_s,
                       help="archive a finished session (and close its publishers) this long"
                       f" after its end (default {defaults.finished_archive_s:g})")
    group.add_argument("--seed", type=int, default=defaults.seed,
                       help=f"root of every session's random streams (default {defaults.seed})")
    group.add_argument("--instance", default=defaults.instance,
                       help="this learner's name among several learners of the robot (a key"
                       " chunk); its snapshots go to <snapshot-dir>/learners/<instance>/"
                       f" (default {defaults.instance}: <snapshot-dir> itself)")


def learner_config(args: argparse.Namespace, robot: str) -> LearnerConfig:
    """The validated configuration of parsed arguments; ValueError names the bad option."""
    from .shared import instance_dir

    try:
        return LearnerConfig(
            robot=robot,
            strategy=args.strategy,
            criterion=args.criterion,
            tau=args.tau,
            alternate_families=args.alternate,
            learner_options=args.learner_options,
            engine=args.engine,
            samples=args.samples,
            question_timeout_s=args.question_timeout,
            snapshot_dir=None if args.no_snapshots else instance_dir(args.snapshot_dir,
                                                                     args.instance),
            max_live_sessions=args.max_live_sessions,
            new_sessions_per_s=args.new_sessions,
            idle_archive_s=args.idle_archive,
            finished_archive_s=args.finished_archive,
            seed=args.seed,
            instance=args.instance,
        )
    except ValueError as exc:
        raise ValueError(f"learner options: {exc}") from None


def run(args: argparse.Namespace) -> int:
    from taskpref.schemas.files import load_task
    from taskpref.services.kit.process import serve_process
    from taskpref.services.runtime import open_bus, zenoh_options

    from .shared import SharedSnapshots

    options = zenoh_options(args)
    config = learner_config(args, options.robot)
    task = load_task(args.task)
    task_toml = args.task.read_text()
    from taskpref.services.core import kernels

    kernels.warm_up()  # compiled (or loaded) before its token: no turn waits for a compile
    shared = None if args.no_snapshots else SharedSnapshots(args.snapshot_dir, config.instance)
    with _instance_folder(args):
        return serve_process(
            config.service, config.robot, open_bus(options),
            lambda bus, stop, resources: plan(bus, task, config, task_toml=task_toml,
                                              ring=join_ring(bus, config), shared=shared),
            about=f"task {task.name} ({args.task}), {options.describe()}; {config.describe()}",
        )


def _instance_folder(args: argparse.Namespace):
    """This instance's snapshot folder, held (its lock) for as long as the process runs."""
    if args.no_snapshots:
        return nullcontext()
    from .shared import hold_instance

    return hold_instance(args.snapshot_dir, args.instance)


def join_ring(bus: Bus, config: LearnerConfig) -> Membership:
    """The live learners of the robot, kept up to date from their member tokens: the ones
    there now (a liveliness get, answered before anything is handled, so that a new session
    goes where every learner sends it), then every change. ValueError if this instance's
    name is taken already."""
    ring = Membership(config.robot, config.instance)
    prefix = member_prefix(config.robot)
    bus.watch_liveliness(f"{prefix}/*", ring.changed, history=False)
    present = bus.liveliness_tokens(f"{prefix}/*")
    mine = member_key(config.robot, config.instance)
    if mine in present:
        raise ValueError(f"--instance {config.instance}: a learner of robot {config.robot!r}"
                         " by that name runs already; give this one another --instance")
    for key in present:
        ring.changed(key, True)
    log.info("learner: instance %s among %s", config.instance, ", ".join(sorted(ring.live())))
    return ring


def plan(
    bus: Bus, task: Task, config: LearnerConfig, *, task_toml: str | None = None,
    ring: Membership | None = None, shared: SharedSnapshots | None = None,
) -> Plan:
    """The learner on the bus: subscribed, it asks the other learners which sessions they
    hold, then serves its queries and holds its tokens (among several, its member token
    too), announces its restored sessions and handles messages in each publisher's order.

    task_toml: the task file's text, published in each session's SessionConfigured.
    ring, shared: the other learners (None: this one owns every session)."""
    from taskpref.services.kit.process import Plan

    from .service import LearnerService

    service = LearnerService(bus, task, config, task_toml=task_toml, ring=ring, shared=shared)

    def prepare() -> None:
        service.join()  # before its own queryables: it asks the other learners
        service.serve()

    def start() -> None:
        service.start()
        log.info("learner: listening on %s", ", ".join(service.subscriptions))

    return Plan(
        service, service.subscriptions, prepare=prepare,
        tokens=[] if ring is None else [member_key(config.robot, config.instance)],
        start=start, ordered=True,
    )


if __name__ == "__main__":  # pragma: no cover - the command is `taskpref learner`
    parser = argparse.ArgumentParser(prog="taskpref learner", description=__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))

