"""A ROS 2 robot's perception and text-to-speech, for the tests: a separate rclpy process.

    python tests/ros2_robot.py --task T --user U --seed 2 --demos 2 [--namespace /taskpref]
                               [--bad-first]

It gives the virtual user's demonstrations (the capture's `demonstrations(task, user, seed,
n)`) one action at a time on <ns>/action, each when <ns>/status says the capture is ready
for it, pinned there ("DEMO:STEP ACTION"); it answers every open question on <ns>/question
with the virtual teacher's answer, pinned to it ("QUESTION_ID ANSWER" on <ns>/answer), and
takes every line on <ns>/say. An action or an answer the node has not taken a second after
it was given (the status still ready there, the question still open: a restarted node whose
subscription had not matched yet) is given again; being pinned, it cannot be taken twice.
--bad-first: first an unknown action id, an answer to no question and a String that is not
UTF-8, each once.

It prints one JSON object a line, flushed, as things happen (the test reads them live):
{"event": "ready"} once its subscriptions have matched the node's publishers, then "action",
"answer", "say", "question", "status", "error" with what it sent or got, and "finished".
It exits 0 once the status says the session is finished, or on SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from taskpref.schemas.files import load_task, load_user  # noqa: E402
from taskpref.services.capture.service import demonstrations  # noqa: E402
from taskpref.services.core.questions import Kind, Question  # noqa: E402
from taskpref.services.dialogue.answerers import VirtualTeacher  # noqa: E402
from taskpref.services.ros2.cdr import encode_string  # noqa: E402


def qos(latched: bool) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1 if latched else 100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


def question_of(task, q: dict) -> Question:
    index = task.index
    return Question(Kind(q["kind"]), pre=None if q["pre"] is None else index(q["pre"]),
                    post=None if q["post"] is None else index(q["post"]), adverb=q["adverb"],
                    choices=tuple(index(c) for c in q["choices"]) or None)


class Robot:
    def __init__(self, args: argparse.Namespace):
        task = load_task(args.task)
        user = load_user(args.user, task)
        self.task = task
        self.demos = [[task.ids[a] for a in d]
                      for d in demonstrations(task, user, args.seed, args.demos)]
        self.teacher = VirtualTeacher(task, user, args.seed)
        self.ns = args.namespace
        self.bad_first = args.bad_first
        self.sent: dict[tuple[int, int, int], float] = {}  # (epoch, demo, step): when
        self.answered: dict[str, float] = {}  # question id: when
        self.question: dict | None = None  # the latest question line
        self.done = threading.Event()
        self.live = False  # every topic matched: actions may go out
        self.status: dict | None = None  # the latest status
        self._lock = threading.Lock()
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("robot_perception", context=self.context)
        n = self.node
        self.action = n.create_publisher(String, f"{self.ns}/action", qos(False))
        self.answer = n.create_publisher(String, f"{self.ns}/answer", qos(False))
        for topic, latched in (("say", False), ("question", True), ("status", True),
                               ("error", False)):
            n.create_subscription(String, f"{self.ns}/{topic}",
                                  lambda m, topic=topic: self.on(topic, m.data), qos(latched))

    def emit(self, **event) -> None:
        with self._lock:
            print(json.dumps(event), flush=True)

    def matched(self) -> bool:
        n = self.node
        return (all(n.count_publishers(f"{self.ns}/{t}") > 0
                    for t in ("say", "question", "status", "error"))
                and self.action.get_subscription_count() > 0
                and self.answer.get_subscription_count() > 0)

    def on(self, topic: str, data: str) -> None:
        self.emit(event=topic, data=data)
        if topic == "status":
            self.on_status(json.loads(data))
        elif topic == "question":
            q = json.loads(data)
            with self._lock:
                self.question = q
            if q["open"]:
                self.give_answer(q, again=False)

    def give_answer(self, q: dict, *, again: bool) -> None:
        answer = self.teacher.answer(question_of(self.task, q))
        with self._lock:
            self.answered[q["question_id"]] = time.monotonic()
        self.answer.publish(String(data=f"{q['question_id']} {answer}"))
        self.emit(event="answer", question_id=q["question_id"], answer=answer, again=again)

    def again(self) -> None:
        """Give again what the node has not taken a second after it was given."""
        now = time.monotonic()
        with self._lock:
            q, status = self.question, self.status
            if not self.live or status is None:
                return
            late_answer = (q is not None and q["open"]
                           and now - self.answered.get(q["question_id"], now) > 1.0)
            where = (status["epoch"], status["demo"], status["step"])
            late_action = status["phase"] == "ready" and now - self.sent.get(where, now) > 1.0
        if late_answer:
            self.give_answer(q, again=True)
        if late_action:
            self.give_action(status, again=True)

    def go(self) -> None:
        """Every topic matched: act on the latest status."""
        with self._lock:
            self.live = True
            status = self.status
        if status is not None:
            self.on_status(status)

    def on_status(self, status: dict) -> None:
        where = (status["epoch"], status["demo"], status["step"])
        with self._lock:
            self.status = status
            if not self.live:
                return
            if status["phase"] == "finished":
                self.done.set()
                return
            if status["phase"] != "ready" or where in self.sent:
                return
            self.sent[where] = time.monotonic()  # taken here: given once
        self.give_action(status, again=False)

    def give_action(self, status: dict, *, again: bool) -> None:
        demo, step = status["demo"], status["step"]
        if demo >= len(self.demos):
            return
        with self._lock:
            self.sent[(status["epoch"], demo, step)] = time.monotonic()
        action = self.demos[demo][step]
        self.action.publish(String(data=f"{demo}:{step} {action}"))
        self.emit(event="action", demo=demo, step=step, action=action, epoch=status["epoch"],
                  again=again)

    def give_bad_inputs(self) -> None:
        self.action.publish(String(data="toast"))
        self.answer.publish(String(data="yes"))
        raw = encode_string("ham")
        self.action.publish(raw[:8] + b"\xff\xfe\x00")  # serialized: 2 bytes not UTF-8
        self.emit(event="bad_inputs")


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", required=True)
    parser.add_argument("--user", required=True)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--demos", type=int, required=True)
    parser.add_argument("--namespace", default="/taskpref")
    parser.add_argument("--bad-first", action="store_true")
    args = parser.parse_args()
    robot = Robot(args)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    executor = SingleThreadedExecutor(context=robot.context)
    executor.add_node(robot.node)
    spinning = threading.Thread(target=_spin, args=(executor,), daemon=True)
    spinning.start()
    try:
        while not robot.matched() and not stop.wait(0.05):
            pass
        robot.emit(event="ready")
        if robot.bad_first:
            robot.give_bad_inputs()
        robot.go()
        while not robot.done.is_set() and not stop.wait(0.2):
            robot.again()
        if robot.done.is_set():
            robot.emit(event="finished")
    finally:
        executor.shutdown(timeout_sec=2.0)
        spinning.join(timeout=5.0)
        robot.node.destroy_node()
        rclpy.shutdown(context=robot.context)
    return 0


def _spin(executor) -> None:
    with contextlib.suppress(ExternalShutdownException):
        executor.spin()


if __name__ == "__main__":
    sys.exit(main())
