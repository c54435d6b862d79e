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
import threading

from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_user
from taskpref.schemas.keys import alive_key, input_key, parse_input_key, rpc_key
from taskpref.schemas.shipped import task_file, user_file
from taskpref.services.kit.bootstrap import configure_logging
from taskpref.services.kit.bus import GONE, Bus
from taskpref.services.kit.worker import Inbox, run_service
from taskpref.services.sim.experiment import TeacherConfig

from .answerers import GivenAnswerer, LineReader, TerminalAnswerer, VirtualTeacher
from .service import SERVICE, DialogueConfig, DialogueService
from .speech import add_speech_arguments, speech_from_args
from .voice import make_voice

__all__ = ["add_arguments", "run", "config_from_args", "make_answerer", "feed_answers", "serve"]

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
    from taskpref.services.runtime import StopSignal, open_bus, zenoh_options

    configure_logging()
    options = zenoh_options(args)
    config = config_from_args(args, options.robot)
    log.info("%s: %s", SERVICE, config.describe())
    with (
        StopSignal() as stop,
        open_bus(options) as bus,
        make_voice(config.speech) as voice,
        make_answerer(config) as answerer,
    ):
        service = DialogueService(config, bus, answerer, voice)
        if isinstance(answerer, GivenAnswerer):
            feed_answers(bus, config, answerer)
        bus.serve(rpc_key(config.robot, "status"), service.status)
        serve(bus, service, alive_key(config.robot, SERVICE), stop.event)
    log.info("%s: stopped", SERVICE)
    return 0


def config_from_args(args: argparse.Namespace, robot: str) -> DialogueConfig:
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


def serve(
    bus: Bus, service: DialogueService, token: str, stop: threading.Event, *, tick_s: float = 0.05
) -> None:
    """Subscribe, then declare the liveliness token, ask the questions pending now, then
    handle messages until `stop`, then finish the line being said. The learner's token
    coming up again (a restart) reaches the service as a message on its key; an answer
    another program gives wakes the worker."""
    inbox = Inbox(limit=bus.payload_limit)
    if isinstance(service.answerer, GivenAnswerer):
        service.answerer.wake = inbox.wake

    def ready() -> None:
        watch = getattr(bus, "watch_liveliness", None)
        if watch is not None:  # Zenoh; the in-memory bus of tests has no liveliness events
            watch(f"{service.learner_alive_key}/**",  # and the learners' member tokens
                  lambda key, alive: inbox.put(key, b"" if alive else GONE), history=False)
        bus.alive(token)
        service.start()

    run_service(bus, service, service.subscriptions(), stop, tick_s=tick_s, on_ready=ready,
                inbox=inbox)
    service.finish()

