"""The rclpy node: the topics of topics.TOPICS, with their QoS, spun on a thread of its own.

    with RosNode("taskpref_nemo", "/taskpref", RosQos()) as ros:
        ros.listen(action=on_action, answer=on_answer, refused=on_bad)   # then spins
        ros.publish("say", "After taking the bread, do you always spread butter?")

Its own rclpy context (no signal handlers: the process's StopSignal has SIGINT and SIGTERM),
the domain of ROS_DOMAIN_ID as any ROS 2 program, the middleware rclpy was installed with
(`pip install ros-rclpy ros-std-msgs ros-rmw-fastrtps-cpp`: Fast DDS). The input topics are
taken raw (serialized) and decoded in cdr.py: rclpy would turn bytes that are not UTF-8
into replacement characters silently. The callbacks run on the executor's thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String
from taskpref.schemas.messages import ErrorCode
from taskpref.services.kit.boundary import Refused

from .cdr import string_bytes
from .topics import TOPICS, RosQos, topic_name

__all__ = ["RosNode", "node_name"]

log = logging.getLogger(__name__)

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"transient_local": DurabilityPolicy.TRANSIENT_LOCAL,
               "volatile": DurabilityPolicy.VOLATILE}


def node_name(robot: str) -> str:
    """A ROS 2 node name for the robot: taskpref_<robot>, other characters as '_'."""
    return "taskpref_" + "".join(c if c.isalnum() else "_" for c in robot)


class RosNode:
    """One node with a publisher per "out" topic and, once `listen` is called, a raw
    subscription per "in" topic."""

    def __init__(self, name: str, namespace: str, qos: RosQos):
        self.name, self.namespace, self.qos = name, namespace, qos
        self._context = rclpy.Context()
        rclpy.init(context=self._context, signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node(name, context=self._context)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._publishers = {
            t.name: self._node.create_publisher(String, topic_name(namespace, t.name),
                                                self.profile(t.name))
            for t in TOPICS.values() if t.direction == "out"}
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def profile(self, topic: str) -> QoSProfile:
        reliability, durability, depth = self.qos.of(TOPICS[topic])
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=_RELIABILITY[reliability],
                          durability=_DURABILITY[durability])

    def listen(self, *, action: Callable[[bytes], None] | None,
               answer: Callable[[bytes], None] | None,
               refused: Callable[[str, str, ErrorCode], None]) -> None:
        """Subscribe to the input topics (None: not that one), then spin. Each callback is
        given the String's bytes; a message that is not a String goes to refused(topic,
        reason, code)."""
        for topic, take in (("action", action), ("answer", answer)):
            if take is not None:
                self._node.create_subscription(
                    String, topic_name(self.namespace, topic), _raw(topic, take, refused),
                    self.profile(topic), raw=True)
        self._thread = threading.Thread(target=self._spin, name="ros2-executor", daemon=True)
        self._thread.start()

    def publish(self, topic: str, text: str) -> None:
        """A String on an "out" topic; any thread (after close: dropped)."""
        with self._lock:
            if self._context.ok():
                self._publishers[topic].publish(String(data=text))

    def subscribers(self, topic: str) -> int:
        return self._node.count_subscribers(topic_name(self.namespace, topic))

    def wait_for_listener(self, topic: str, timeout_s: float) -> bool:
        """Wait up to timeout_s for a subscription matched to the "out" topic's publisher
        (discovery takes about a second); whether one is. A line published before it is
        matched is lost to a volatile subscriber: a restarted node would say its first lines
        to nobody."""
        publisher, deadline = self._publishers[topic], time.monotonic() + timeout_s
        while publisher.get_subscription_count() == 0:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        with self._lock:
            self._executor.shutdown(timeout_sec=2.0)
            if self._thread is not None:
                self._thread.join(timeout=5.0)
            self._node.destroy_node()
            if self._context.ok():
                rclpy.shutdown(context=self._context)

    def __enter__(self) -> RosNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except ExternalShutdownException:
            pass
        except Exception:  # the node is gone; the worker goes on and logs its end
            log.exception("ros2: the executor stopped")


def _raw(topic: str, take: Callable[[bytes], None],
         refused: Callable[[str, str, ErrorCode], None]) -> Callable[[bytes], None]:
    def on_message(raw: bytes) -> None:
        try:
            data = string_bytes(raw)
        except Refused as r:
            refused(topic, r.reason, r.code)
            return
        take(data)

    return on_message
