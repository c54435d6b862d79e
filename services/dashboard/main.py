"""Show a robot's sessions live in Rerun: the model, its entropies, the questions, the dialogue.

    taskpref dashboard                                  # out/dashboards/<session>.rrd
    taskpref dashboard --viewer spawn                   # a native viewer on this desktop
    taskpref dashboard --viewer serve-web               # http://127.0.0.1:9090 (--bind to open)
    taskpref dashboard --viewer connect --url rerun+http://laptop:9876/proxy
    taskpref dashboard --user classic --seed 0   # plus KL to that user
    taskpref dashboard --chain-threshold 0.2            # a fixed threshold for the chain

Each session is one Rerun recording, laid out by the dashboard's blueprint. A viewer that
cannot be started or reached is reported in one line and the dashboard goes on without it
(nothing else depends on it).
"""

from __future__ import annotations

import argparse
import logging
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas.shipped import default_task_path, task_file, user_file
from taskpref.schemas.topology import DASHBOARD as SERVICE
from taskpref.services.kit.defaults import DASHBOARDS_DIR

from .viewers import (
    DEFAULT_BIND,
    DEFAULT_GRPC_PORT,
    DEFAULT_WEB_PORT,
    MODES,
    Viewer,
    ViewerOptions,
    ViewerUnavailable,
    open_viewer,
)

if TYPE_CHECKING:  # Rerun, the core and the bus are imported when the dashboard runs
    from taskpref.services.kit.process import Plan

    from .readings import ChainRule
    from .service import TruthSource

__all__ = ["add_arguments", "run", "plan", "viewer_options", "chain_rule", "open_viewer_or_none"]

log = logging.getLogger("taskpref.dashboard")

DEFAULT_OUT = DASHBOARDS_DIR


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    add_zenoh_arguments(parser, role=SERVICE)
    g = parser.add_argument_group("dashboard")
    g.add_argument("--viewer", choices=MODES, default="save",
                   help="save: an .rrd per session (default); spawn: a native viewer;"
                        " serve-web: a web viewer; connect: a viewer at --url; none")
    g.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"where save writes <session>.rrd (default {DEFAULT_OUT})")
    g.add_argument("--url", default=f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy",
                   help="the viewer connect streams to (rerun+http://HOST:PORT/proxy)")
    g.add_argument("--bind", default=DEFAULT_BIND,
                   help=f"address serve-web listens on (default {DEFAULT_BIND};"
                        " 0.0.0.0 opens it to other hosts)")
    g.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT,
                   help=f"serve-web's and spawn's gRPC port (default {DEFAULT_GRPC_PORT})")
    g.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT,
                   help=f"serve-web's HTTP port (default {DEFAULT_WEB_PORT})")
    g.add_argument("--user", type=user_file, default=None,
                   help="the virtual user behind the sessions: adds KL(truth || model)")
    g.add_argument("--seed", type=int, default=0,
                   help="seed of that user's ground truth (the dialogue's --seed)")
    g.add_argument("--truth-demos", type=int, default=200,
                   help="demonstrations behind the ground truth (the dialogue's, 200)")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped name, when a session does not publish its own")
    g.add_argument("--chain-edges", type=int, default=2, metavar="N",
                   help="the Markov chain draws the N likeliest next actions of each row"
                        " (default 2; only those above the row's floor)")
    g.add_argument("--chain-threshold", type=float, default=None, metavar="P",
                   help="draw every transition of probability >= P instead")


def viewer_options(args: argparse.Namespace) -> ViewerOptions:
    return ViewerOptions(mode=args.viewer, out=args.out, url=args.url, bind=args.bind,
                         grpc_port=args.grpc_port, web_port=args.web_port)


def truth_source(args: argparse.Namespace) -> TruthSource | None:
    """The KL's ground truth, its files checked now (a bad file is an error at start)."""
    if args.user is None:
        return None
    from taskpref.schemas.files import load_task, load_user

    from .service import TruthSource

    load_user(args.user, load_task(args.task))
    if args.truth_demos < 1:
        raise ValueError(f"--truth-demos {args.truth_demos}: must be at least 1")
    return TruthSource(args.user, args.seed, args.truth_demos, args.task)


def chain_rule(args: argparse.Namespace) -> ChainRule:
    from .readings import ChainRule

    return ChainRule(top=args.chain_edges, threshold=args.chain_threshold)


def open_viewer_or_none(options: ViewerOptions) -> Viewer:
    """The chosen viewer, or (said in one line) none: the dashboard goes on without it."""
    try:
        return open_viewer(options)
    except ViewerUnavailable as exc:
        log.error("%s: %s; going on without a viewer", SERVICE, exc)
        return Viewer(ViewerOptions(mode="none"))


def run(args: argparse.Namespace) -> int:
    from taskpref.services.kit.process import serve_process
    from taskpref.services.runtime import open_bus, zenoh_options

    options = zenoh_options(args)
    viewer = viewer_options(args)
    truth = truth_source(args)
    chain = chain_rule(args)
    return serve_process(
        SERVICE, options.robot, open_bus(options),
        lambda bus, stop, resources: plan(options.robot, viewer, truth, chain, args.task,
                                          resources),
        about=f"robot {options.robot!r}, viewer {viewer.mode}"
              + ("" if truth is None else f", KL to user file {truth.user}"),
    )


def plan(robot: str, viewer: ViewerOptions, truth: TruthSource | None, chain: ChainRule,
         task: Path, resources: ExitStack) -> Plan:
    """The dashboard, its viewer open for as long as it runs (or none, said in one line),
    fed every publisher's messages in that publisher's order."""
    from taskpref.schemas.messages import now_ns
    from taskpref.services.kit.process import Plan

    from .service import Dashboard, DashboardService

    view = resources.enter_context(open_viewer_or_none(viewer))
    dashboard = Dashboard(view.recording, truth, task=task, chain=chain, since_ns=now_ns(),
                          kept=view.has_whole)
    service = DashboardService(robot, dashboard)

    def finish(stop) -> None:
        log.info("%s: stopping after %d messages of %d sessions", SERVICE, dashboard.received,
                 len(dashboard.sessions))

    return Plan(service, service.subscriptions(), ordered=True, finish=finish)
