"""A ROS 2 robot takes part: its perception gives the actions, its microphone or GUI the
answers, its own voice says the robot's lines.

    taskpref ros2 --session study-1                 # topics under /taskpref
    taskpref ros2 --session study-1 --namespace /nemo/taskpref --robot nemo --demos 5
    taskpref ros2 --session study-1 --beside        # beside a capture and a dialogue
    ros2 topic pub --once /taskpref/action std_msgs/msg/String "{data: bread}"
    ros2 topic echo /taskpref/question

This process is a ROS 2 node (rclpy; `pip install 'taskpref[ros2]'`) and runs the capture of
the session and the dialogue of the robot, fed by the topics: it takes the place of
`taskpref capture` and `taskpref dialogue` (run no other dialogue for the robot); with
--beside it sits beside them (`capture --source zenoh`, `dialogue --answerer zenoh`):
it shows their session on the topics and puts what the topics give on their input keys
(beside.py), counting nothing itself. Started
again with the same options after a crash, it continues the session where the learner has
it. Exits 0 once the session's demonstrations are done, 1 if a turn outlasts
--turn-timeout. docs/robots.md: the topics, their messages and QoS.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from functools import partial
from typing import TYPE_CHECKING

from taskpref.schemas.keys import alive_key, check_name, rpc_key
from taskpref.schemas.shipped import default_task_path, task_file
from taskpref.schemas.topology import RECORDER
from taskpref.schemas.topology import ROS2 as SERVICE

from .topics import DEFAULT_NAMESPACE, RosQos, check_namespace, topic_name, topic_table

if TYPE_CHECKING:  # the capture, the dialogue, rclpy and the bus: when the node runs
    from taskpref.services.capture import CaptureConfig
    from taskpref.services.dialogue import DialogueConfig
    from taskpref.services.kit.bus import Bus
    from taskpref.services.kit.process import Plan

    from .beside import BesideConfig
    from .bridge import Bridge
    from .node import RosNode

__all__ = ["add_arguments", "run", "plan", "plan_beside", "Ros2Config", "config_from_args",
           "default_session"]

log = logging.getLogger(__name__)


def default_session() -> str:
    return time.strftime("ros2-%Y%m%d-%H%M%S")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = ("topics, each std_msgs/msg/String (QoS by default):\n"
                     + topic_table(DEFAULT_NAMESPACE, RosQos())
                     + "\nThe JSON lines and the status phases: docs/robots.md.")
    add_zenoh_arguments(parser, role=SERVICE)
    g = parser.add_argument_group("session")
    g.add_argument("--session", default=None,
                   help="session name (default ros2-<date>-<time>, logged at start; give it"
                        " again to continue a session)")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped task name (default sandwich)")
    g.add_argument("--demos", type=int, default=3, help="demonstrations in the session")
    g.add_argument("--turn-timeout", type=float, default=0.0,
                   help="seconds a learner's turn may take, answer included; 0 (default):"
                        " as long as it takes")
    g.add_argument("--peer-timeout", type=float, default=0.0,
                   help="seconds to wait for the learner; 0 (default): until it comes")
    g.add_argument("--linger", type=float, default=30.0, metavar="SECONDS",
                   help="at the end, how long to wait for a recorder that went away to come"
                        " back for the session's last messages (default 30; 0: do not wait)")
    d = RosQos()
    r = parser.add_argument_group("ROS 2 (the domain: ROS_DOMAIN_ID)")
    r.add_argument("--beside", action="store_true",
                   help="sit beside the session's capture (--source zenoh) and the robot's"
                        " dialogue (--answerer zenoh) instead of taking their place: their"
                        " lines, question and status on the topics, the topics' actions and"
                        " answers on their observed and replied keys; the perception role")
    r.add_argument("--listener-wait", type=float, default=5.0, metavar="SECONDS",
                   help="at start, how long to wait for the robot's text-to-speech to"
                        " subscribe to say before the first line (default 5; lines said"
                        " before it subscribes are not heard)")
    r.add_argument("--namespace", default=DEFAULT_NAMESPACE,
                   help=f"the topics' namespace (default {DEFAULT_NAMESPACE})")
    r.add_argument("--qos-reliability", choices=("reliable", "best_effort"),
                   default=d.reliability, help=f"every topic's (default {d.reliability})")
    r.add_argument("--qos-depth", type=int, default=d.depth,
                   help=f"history depth of action, answer, say and error (default {d.depth})")
    r.add_argument("--latched-durability", choices=("transient_local", "volatile"),
                   default=d.latched_durability,
                   help="question and status (depth 1): transient_local (default) gives a"
                        " late joiner the current question and status")


class Ros2Config:
    """The capture's and the dialogue's configs, the namespace and the QoS; validated once
    (theirs are validated by them)."""

    def __init__(self, capture: CaptureConfig, dialogue: DialogueConfig, namespace: str,
                 qos: RosQos, listener_wait_s: float = 5.0):
        self.capture, self.dialogue = capture, dialogue
        self.namespace, self.qos = check_namespace(namespace), qos
        if not 0 <= listener_wait_s < float("inf"):
            raise ValueError(f"--listener-wait: expected seconds >= 0, got {listener_wait_s!r}")
        self.listener_wait_s = listener_wait_s

    def describe(self) -> str:
        return (f"{self.capture.describe()}; topics under {self.namespace}"
                f" ({self.qos.reliability})")


def config_from_args(args: argparse.Namespace, robot: str) -> Ros2Config:
    from taskpref.schemas.files import load_task
    from taskpref.services.capture import CaptureConfig
    from taskpref.services.dialogue import DialogueConfig, SpeechConfig

    task = load_task(args.task)
    session = args.session or default_session()
    check_name("session", session)
    return Ros2Config(
        capture=CaptureConfig(robot=robot, session=session, task=task, source="ros2",
                              demonstrations=args.demos, turn_timeout_s=args.turn_timeout),
        dialogue=DialogueConfig(robot=robot, task=task, answerer="ros2",
                                speech=SpeechConfig(engine="none"), session=session),
        namespace=args.namespace,
        qos=RosQos(args.qos_reliability, args.qos_depth, args.latched_durability),
        listener_wait_s=args.listener_wait,
    )


def build_bridge(config: Ros2Config, bus, ros, *, clock=time.monotonic) -> Bridge:
    """The capture and the dialogue of the session, fed by the topics (clock: the capture's,
    monotonic seconds)."""
    from taskpref.services.capture import CaptureService, GivenActions
    from taskpref.services.dialogue import DialogueService, GivenAnswerer

    from .bridge import Bridge, RosVoice

    actions, answerer = GivenActions(config.capture.task), GivenAnswerer("ros2")
    bridge = Bridge(CaptureService(config.capture, bus, actions, clock=clock), actions,
                    DialogueService(config.dialogue, bus, answerer, RosVoice(ros)), answerer,
                    ros, lambda topic: topic_name(config.namespace, topic))
    actions.on_refused = answerer.on_refused = bridge.refused
    return bridge


def run(args: argparse.Namespace) -> int:
    from taskpref.services.kit.process import serve_process
    from taskpref.services.runtime import open_bus, zenoh_options

    from .beside import ROLE as BESIDE_ROLE
    from .beside import BesideConfig

    try:
        from .node import RosNode, node_name
    except ImportError as exc:
        raise ValueError(f"needs rclpy and std_msgs ({exc.name} is missing): pip install"
                         " 'taskpref[ros2]' (ros-rclpy, ros-std-msgs, ros-rmw-fastrtps-cpp)"
                         ) from None

    if args.beside and args.role == SERVICE:  # the default: a robot's own program's
        args.role = BESIDE_ROLE
    options = zenoh_options(args)
    config = config_from_args(args, options.robot)
    node = partial(RosNode, node_name(config.capture.robot), config.namespace, config.qos)
    if args.beside:
        beside = BesideConfig(options.robot, config.capture.session, config.capture.task,
                              config.capture.demonstrations)
        return serve_process(
            BESIDE_ROLE, options.robot, open_bus(options),
            lambda bus, stop, resources: plan_beside(beside, config, bus, resources, node),
            about=f"{beside.describe()}; topics under {config.namespace}")
    return serve_process(
        SERVICE, options.robot, open_bus(options),
        lambda bus, stop, resources: plan(config, bus, resources, node,
                                          peer_timeout_s=args.peer_timeout, linger_s=args.linger),
        about=config.describe(),
    )


def plan(config: Ros2Config, bus: Bus, resources: ExitStack, node: Callable[[], RosNode], *,
         peer_timeout_s: float = 0.0, linger_s: float = 30.0) -> Plan:
    """This node (made by `node`, closed at the end) and the session's capture and the
    robot's dialogue fed by its topics; input from the topics wakes the worker. It waits for
    the learner, whose tokens reach it as messages; at the end it lingers for a recorder to
    hold the session's last messages."""
    from taskpref.services.capture import PresenceWatch, linger_for_recorder
    from taskpref.services.kit.process import Plan, Watch
    from taskpref.services.kit.worker import Inbox

    c = config.capture
    ros = resources.enter_context(node())
    bridge = build_bridge(config, bus, ros)
    inbox = Inbox(limit=bus.payload_limit)
    bridge.actions.wake = bridge.answerer.wake = inbox.wake
    ros.listen(action=bridge.take_action, answer=bridge.take_answer,
               refused=bridge.refused_on_ros)
    _wait_for_listener(ros, config)
    log.info("%s: session %s, node %s, topics:\n%s", SERVICE, c.session, ros.name,
             topic_table(config.namespace, config.qos))
    recorder = PresenceWatch()

    def finish(stop: threading.Event) -> int:
        linger_for_recorder(bridge.capture, recorder, stop, linger_s)
        bridge.finish()
        return _outcome(bridge)

    return Plan(
        bridge, bridge.subscriptions(),
        queryables={rpc_key(c.robot, "status"): bridge.dialogue.status},
        peer_timeout_s=peer_timeout_s,
        watches=[Watch(f"{bridge.dialogue.learner_alive_key}/**"),
                 Watch(alive_key(c.robot, RECORDER), recorder.changed, history=True)],
        start=bridge.start, until=lambda: bridge.done, finish=finish, inbox=inbox,
    )


def plan_beside(beside: BesideConfig, config: Ros2Config, bus: Bus, resources: ExitStack,
                node: Callable[[], RosNode], *, grace_s: float = 1.0) -> Plan:
    """This node beside the session's capture and the robot's dialogue (beside.py): their
    messages as they arrive (it follows a few of the learner's keys only: a stream order
    across keys would wait for the rest), their tokens as messages. At the end, `grace_s`
    for the topics' last messages to reach the robot."""
    from taskpref.services.kit.process import Plan, Watch
    from taskpref.services.kit.worker import Inbox

    from .beside import Beside

    ros = resources.enter_context(node())
    worker = Beside(beside, bus, ros, lambda topic: topic_name(config.namespace, topic))
    inbox = Inbox(limit=bus.payload_limit)
    worker.wake = inbox.wake
    ros.listen(action=worker.take_action, answer=worker.take_answer,
               refused=worker.refused_on_ros)
    _wait_for_listener(ros, config)
    log.info("%s: %s, node %s, topics:\n%s", SERVICE, beside.describe(), ros.name,
             topic_table(config.namespace, config.qos))

    def finish(stop: threading.Event) -> int:
        worker.finish()
        stop.wait(grace_s)
        log.info("%s: session %r %s", SERVICE, beside.session,
                 "done" if worker.finished else "not done: stopped")
        return 0

    return Plan(worker, worker.subscriptions(),
                watches=[Watch(key, history=True) for key in worker.watched()],
                start=worker.start, until=lambda: worker.done, finish=finish, inbox=inbox)


def _wait_for_listener(ros: RosNode, config: Ros2Config) -> None:
    """The robot's voice hears the first line too (a restarted node says the open question
    again at once): wait until the say topic has a subscriber, or say that it has none."""
    if not ros.wait_for_listener("say", config.listener_wait_s):
        log.warning("%s: nothing subscribes to %s after %g s (--listener-wait): lines are said"
                    " to nobody until the robot's text-to-speech does", SERVICE,
                    topic_name(config.namespace, "say"), config.listener_wait_s)


def _outcome(bridge: Bridge) -> int:
    c = bridge.capture
    if c.failed:
        log.error("%s: %s", SERVICE, c.failed)
        return 1
    if c.finished:
        log.info("%s: session %r done: %d demonstrations", SERVICE, c.config.session, c.demo)
    else:
        log.info("%s: stopped after %d of %d demonstrations", SERVICE, c.demo,
                 c.config.demonstrations)
    return 0
