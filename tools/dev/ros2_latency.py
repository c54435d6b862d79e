"""Time a learner's turn through the ROS 2 node: an action on /taskpref/action to the
question on /taskpref/question, as a ROS 2 robot sees it (docs/robots.md).

    .venv/bin/python tools/dev/ros2_latency.py --actions 300 --out out/ros2-latency.json
    .venv/bin/python tools/dev/ros2_latency.py --actions 300 --beside   # beside mode

A development script (not part of the package), the ROS 2 counterpart of `taskpref
bench-latency`: the same learner (`--strategy A --engine exact --no-snapshots
--question-timeout 0`, seed 0) and a router as processes on a free loopback port, and
`taskpref ros2` beside them (a ROS domain of its own: the first of 101..200 whose lock
file this script can take). This process is the robot: one rclpy node that gives user
deli's demonstrations (seed 0) one pinned action at a time when /taskpref/status says the
capture is ready for it, and answers each question at once with the virtual expert
teacher's answer. Timed per turn: time.perf_counter_ns() right before the action's publish
to the entry of the callback that receives the question's line (the end action's turns ask
nothing and are not timed, so compare with bench-latency's "of which QuestionAsked" row).
The first --warmup questions are not counted. Prints, and writes to --out, the median, p90,
p99, max and n in milliseconds, with the load average before and after.

--beside: `taskpref ros2 --beside` beside a capture (`--source zenoh`) and a dialogue
(`--answerer zenoh --speech none`) as processes of their own (docs/robots.md, "Beside a
capture and a dialogue"): the action goes node -> capture -> learner -> dialogue (it says
the question) -> node, two Zenoh hops more than the node that takes their place.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from taskpref.tools.run.supervisor import free_port

ROOT = Path(__file__).resolve().parents[2]
ROBOT = "bench-ros2"
SESSION = "bench-ros2"


def claim_domain() -> tuple[int, int]:
    """(domain id, the lock's fd, kept open while this runs)."""
    for domain in range(101, 201):
        fd = os.open(Path(tempfile.gettempdir()) / f"taskpref-ros-domain-{domain}.lock",
                     os.O_CREAT | os.O_RDWR, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return domain, fd
        except BlockingIOError:
            os.close(fd)
    raise SystemExit("no free ROS domain id in 101..200")


def start(args: list[str], log, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "taskpref.tools.cli", *args], env=env,
                            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def wait_token(endpoint: str, service: str, timeout_s: float = 60.0) -> None:
    from taskpref.schemas.keys import alive_key
    from taskpref.services.runtime import ZenohOptions, open_bus

    options = ZenohOptions(connect=(endpoint,), robot=ROBOT, connect_timeout_s=timeout_s)
    with open_bus(options) as bus:
        bus.wait_for_liveliness(alive_key(ROBOT, service), timeout_s)


class Robot:
    """The rclpy side: pinned actions on ready, teacher's answers on questions, timings."""

    def __init__(self, warmup: int, wanted: int):
        import rclpy
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import String
        from taskpref.schemas.files import default_task_path, load_task, load_user
        from taskpref.services.capture.service import demonstrations
        from taskpref.services.core.questions import Kind, Question
        from taskpref.services.dialogue.answerers import VirtualTeacher

        self.String, self.Kind, self.Question = String, Kind, Question
        task = self.task = load_task(default_task_path())
        user = load_user(ROOT / "deploy" / "users" / "deli.toml", task)
        self.demos = [[task.ids[a] for a in d] for d in demonstrations(task, user, 0, 200)]
        self.teacher = VirtualTeacher(task, user, 0)
        self.warmup, self.wanted = warmup, wanted
        self.timings: list[float] = []
        self.questions = 0
        self.sent_at: int | None = None  # the timed action's publish
        self.given_at = 0  # the last action's publish
        self.status: dict | None = None
        self.given: set[tuple[int, int]] = set()
        self.done = threading.Event()
        self.lock = threading.Lock()
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        node = self.node = rclpy.create_node("bench_robot", context=self.context)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.action = node.create_publisher(String, "/taskpref/action", 10)
        self.answer = node.create_publisher(String, "/taskpref/answer", 10)
        node.create_subscription(String, "/taskpref/question", self.on_question, latched)
        node.create_subscription(String, "/taskpref/status", self.on_status, latched)

    def on_question(self, message) -> None:
        now = time.perf_counter_ns()
        q = json.loads(message.data)
        if not q["open"]:
            return
        with self.lock:
            if self.sent_at is not None:
                self.questions += 1
                if self.questions > self.warmup:
                    self.timings.append((now - self.sent_at) / 1e6)
                self.sent_at = None
            if len(self.timings) >= self.wanted:
                self.done.set()
        index = self.task.index
        question = self.Question(
            self.Kind(q["kind"]), pre=None if q["pre"] is None else index(q["pre"]),
            post=None if q["post"] is None else index(q["post"]), adverb=q["adverb"],
            choices=tuple(index(c) for c in q["choices"]) or None)
        answer = self.teacher.answer(question)
        self.answer.publish(self.String(data=f"{q['question_id']} {answer}"))

    def on_status(self, message) -> None:
        status = json.loads(message.data)
        where = (status["demo"], status["step"])
        with self.lock:
            self.status = status
            if status["phase"] != "ready" or where in self.given or self.done.is_set():
                return
            self.given.add(where)
            self.sent_at = self.given_at = time.perf_counter_ns()
        action = self.demos[where[0]][where[1]]
        self.action.publish(self.String(data=f"{where[0]}:{where[1]} {action}"))

    def again(self) -> None:
        """The action given a second ago and still awaited (the node's subscription had not
        matched yet): given again, pinned (taken once), that turn not timed."""
        with self.lock:
            status = self.status
            late = (status is not None and status["phase"] == "ready"
                    and time.perf_counter_ns() - self.given_at > 1e9)
            if late:
                self.sent_at, self.given_at = None, time.perf_counter_ns()
        if late:
            d, s = status["demo"], status["step"]
            self.action.publish(self.String(data=f"{d}:{s} {self.demos[d][s]}"))


def stats(values: list[float]) -> dict:
    a = np.asarray(values)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": int(a.size)}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--actions", type=int, default=300, help="timed questions")
    parser.add_argument("--warmup", type=int, default=10, help="questions not timed first")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--beside", action="store_true",
                        help="the node beside a capture and a dialogue (docs/robots.md)")
    args = parser.parse_args()
    from rclpy.executors import SingleThreadedExecutor

    domain, _lock = claim_domain()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="ros2-latency-") as scratch:
        log = open(Path(scratch) / "children.log", "wb")  # noqa: SIM115
        procs = [start(["router", "--listen", endpoint, "--robot", ROBOT], log, env)]
        try:
            wait_token(endpoint, "router")
            procs.append(start(["learner", "--connect", endpoint, "--robot", ROBOT,
                                "--strategy", "A", "--engine", "exact", "--seed", "0",
                                "--question-timeout", "0", "--no-snapshots"], log, env))
            wait_token(endpoint, "learner")
            robot = Robot(args.warmup, args.actions)
            executor = SingleThreadedExecutor(context=robot.context)
            executor.add_node(robot.node)
            threading.Thread(target=executor.spin, daemon=True).start()
            connect = ["--connect", endpoint, "--robot", ROBOT]
            if args.beside:
                procs.append(start(["dialogue", *connect, "--answerer", "zenoh", "--speech",
                                    "none"], log, env))
                wait_token(endpoint, "dialogue")
                procs.append(start(["capture", *connect, "--session", SESSION, "--source",
                                    "zenoh", "--demos", "200", "--linger", "0"], log, env))
                procs.append(start(["ros2", *connect, "--session", SESSION, "--demos", "200",
                                    "--beside"], log, env))
            else:
                procs.append(start(["ros2", *connect, "--session", SESSION, "--demos", "200",
                                    "--linger", "0"], log, env))
            deadline = time.monotonic() + 600.0
            while not robot.done.wait(0.5) and time.monotonic() < deadline:
                robot.again()
            if not robot.done.is_set():
                raise SystemExit(f"only {len(robot.timings)} turns timed in 600 s:\n"
                                 + (Path(scratch) / "children.log").read_text()[-3000:])
            executor.shutdown(timeout_sec=2.0)
        finally:
            for p in reversed(procs):
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
            log.close()
    record = {"action_to_question_ms": stats(robot.timings),
              "meta": {"date": time.strftime("%Y-%m-%d"), "cpus": os.cpu_count(),
                       "load_before": load_before, "load_after": os.getloadavg(),
                       "warmup": args.warmup, "ros_domain": domain,
                       "mode": "beside" if args.beside else "replace",
                       "learner": "strategy A, exact engine, seed 0, no snapshots",
                       "user": "deli, seed 0"}}
    print(json.dumps(record, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
