"""Speak the learner's questions, collect the answers and say the robot's feedback lines.

    taskpref dialogue --robot r1                          # virtual expert, user "classic", seed 0
    taskpref dialogue --teacher noisy --slip-rate 0.1 --dont-know-rate 0.05 --seed 3
    taskpref dialogue --answerer terminal --speech none   # a person types the answers
    taskpref dialogue --answerer zenoh --speech none  # ids put on taskpref/<robot>/*/replied
    taskpref dialogue --voice en-us --rate 150 --pitch 40 --speech-out wav/   # WAV files too

Answers every session of the robot. The virtual teacher's ground truth is the one the
simulation builds for the same user and seed (give capture the same --user and --seed).
"""

from __future__ import annotations

import argparse
import logging
import sys
from contextlib import ExitStack
from typing import TYPE_CHECKING

from taskpref.schemas.keys import input_key, parse_input_key, rpc_key
from taskpref.schemas.shipped import default_task_path, default_user_paths, task_file, user_file
from taskpref.schemas.topology import DIALOGUE as SERVICE

from .speech import add_speech_arguments, speech_from_args

if TYPE_CHECKING:  # the service, the core and the bus are imported when the dialogue runs
    from taskpref.services.kit.bus import Bus
    from taskpref.services.kit.process import Plan

    from .answerers import GivenAnswerer, TerminalAnswerer, VirtualTeacher
    from .service import DialogueConfig

__all__ = ["add_arguments", "run", "config_from_args", "make_answerer", "feed_answers", "plan"]

COMMAND_ANSWERERS = ("virtual", "terminal", "zenoh")  # the page's and the ROS 2 node's: theirs

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    add_zenoh_arguments(parser, role=SERVICE)
    users = default_user_paths()
    g = parser.add_argument_group("dialogue")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped task name (default sandwich)")
    g.add_argument("--answerer", choices=COMMAND_ANSWERERS, default="virtual",
                   help="who answers: a virtual teacher, a person at this terminal, or another"
                   " program (a robot's microphone or GUI) putting answer ids on"
                   " taskpref/<robot>/<session>/replied (zenoh; docs/robots.md); a person on"
                   " a page: `taskpref ui`, a ROS 2 robot: `taskpref ros2`")
    g.add_argument("--user", type=user_file, default=users[0] if users else None,
                   help="virtual user file or shipped name (default classic): the virtual"
                        " teacher's ground truth")
    g.add_argument("--seed", type=int, default=0, help="seed of the ground truth and teacher")
    g.add_argument("--teacher", choices=("expert", "noisy"), default="expert",
                   help="expert: the paper's deterministic answers; noisy: drawn with M")
    g.add_argument("--slip-rate", type=float, default=0.0, help="noisy teacher's slip rate")
    g.add_argument("--dont-know-rate", type=float, default=0.0,
                   help="noisy teacher's \"I don't know\" rate")
    g.add_argument("--truth-demos", type=int, default=200,
                   help="demonstrations behind the ground truth (method §7: 200)")
    add_speech_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from taskpref.services.kit.process import serve_process
    from taskpref.services.runtime import open_bus, zenoh_options

    options = zenoh_options(args)
    config = config_from_args(args, options.robot)
    return serve_process(SERVICE, config.robot, open_bus(options),
                         lambda bus, stop, resources: plan(config, bus, resources),
                         about=config.describe())


def plan(config: DialogueConfig, bus: Bus, resources: ExitStack) -> Plan:
    """The dialogue on the bus, its voice and answerer held for as long as it runs: it asks
    the questions pending as it starts, then each one that comes, and at the end finishes
    the line being said. The learners' tokens reach it as messages (a learner that restarts
    is asked again what is pending)."""
    from taskpref.services.kit.process import Plan, Watch
    from taskpref.services.kit.worker import Inbox

    from .answerers import GivenAnswerer
    from .service import DialogueService
    from .voice import make_voice

    voice = resources.enter_context(make_voice(config.speech))
    answerer = resources.enter_context(make_answerer(config))
    service = DialogueService(config, bus, answerer, voice)
    inbox = Inbox(limit=bus.payload_limit)
    if isinstance(answerer, GivenAnswerer):
        answerer.wake = inbox.wake  # an answer another program gives wakes the worker
        feed_answers(bus, config, answerer)
    return Plan(
        service, service.subscriptions(),
        queryables={rpc_key(config.robot, "status"): service.status},
        watches=[Watch(f"{service.learner_alive_key}/**")],
        start=service.start, finish=lambda stop: service.finish(), inbox=inbox,
    )


def config_from_args(args: argparse.Namespace, robot: str) -> DialogueConfig:
    from taskpref.schemas.files import load_task, load_user
    from taskpref.services.sim.experiment import TeacherConfig

    from .service import DialogueConfig

    task = load_task(args.task)
    virtual = args.answerer == "virtual"
    if virtual and args.user is None:
        raise ValueError("the virtual answerer needs --user")
    return DialogueConfig(
        robot=robot,
        task=task,
        answerer=args.answerer,
        user=load_user(args.user, task) if virtual else None,
        seed=args.seed,
        teacher=TeacherConfig(args.teacher, args.slip_rate, args.dont_know_rate),
        truth_demonstrations=args.truth_demos,
        speech=speech_from_args(args),
    )


def make_answerer(config: DialogueConfig
                  ) -> VirtualTeacher | TerminalAnswerer | GivenAnswerer:
    from .answerers import GivenAnswerer, LineReader, TerminalAnswerer, VirtualTeacher

    if config.answerer == "terminal":
        return TerminalAnswerer(LineReader(sys.stdin).start(), sys.stdout)
    if config.answerer == "zenoh":
        return GivenAnswerer("zenoh")
    return VirtualTeacher(
        config.task, config.user, config.seed, config.teacher,
        truth_demonstrations=config.truth_demonstrations,
    )


def feed_answers(bus: Bus, config: DialogueConfig, answerer: GivenAnswerer) -> None:
    """The answer ids put on taskpref/<robot>/<session>/replied (every session of the robot,
    or config.session's) to `answerer`, each for the session its key names."""

    def given(key: str, payload: bytes) -> None:
        try:
            session = parse_input_key(key)[1]
        except ValueError:
            session = None
        answerer.give(session, payload, key)

    bus.subscribe(input_key(config.robot, config.session or "*", "replied"), given)
