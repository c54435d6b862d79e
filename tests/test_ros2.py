"""The ROS 2 node's logic (services/ros2/bridge.py) on the in-memory bus with the real
learner service, and its std_msgs/String codec against rclpy's own serialization.

The node as processes, with a separate rclpy robot process, over Zenoh between network
namespace hosts, killed and restarted: tests/test_ros2_hosts.py.
"""

from __future__ import annotations

import json
import re

import pytest
from ros2_support import read_bag
from system_support import TASK_PATH, USER_PATH, assert_same_model, in_process_session
from taskpref.schemas.files import load_task, load_user
from taskpref.schemas.keys import SessionKeys, decoder_for
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    ErrorReported,
    QuestionAsked,
    TurnEnded,
    Utterance,
)
from taskpref.services.capture.service import demonstrations
from taskpref.services.core.questions import Kind, Question
from taskpref.services.dialogue.answerers import VirtualTeacher
from taskpref.services.kit.boundary import Refused
from taskpref.services.kit.bus import MemoryBus
from taskpref.services.kit.worker import Inbox
from taskpref.services.learner.service import LearnerConfig, LearnerService
from taskpref.services.ros2.cdr import encode_string, string_bytes
from taskpref.services.ros2.main import Ros2Config, build_bridge, config_from_args
from taskpref.services.ros2.topics import TOPICS, RosQos, check_namespace, topic_table

ROBOT, SESSION, SEED, DEMOS = "r1", "s1", 2, 2
KEYS = SessionKeys(ROBOT, SESSION)


class FakeRos:
    """The ROS side as a list of (topic, text)."""

    def __init__(self):
        self.sent: list[tuple[str, str]] = []

    def publish(self, topic: str, text: str) -> None:
        self.sent.append((topic, text))

    def on(self, topic: str) -> list[str]:
        return [t for name, t in self.sent if name == topic]


class Rig:
    def __init__(self, learner_options: str = "default"):
        import argparse

        self.task = load_task(TASK_PATH)
        self.bus = MemoryBus()
        self.learner = LearnerService(self.bus, self.task, LearnerConfig(
            robot=ROBOT, strategy="T", engine="exact", seed=SEED,
            learner_options=learner_options))
        self.learner.serve()
        self.learner_inbox = Inbox()
        for key_expr in self.learner.subscriptions:
            self.bus.subscribe(key_expr, self.learner_inbox.put)
        args = argparse.Namespace(task=TASK_PATH, session=SESSION, demos=DEMOS, turn_timeout=0.0,
                                  namespace="/taskpref", qos_reliability="reliable",
                                  qos_depth=10, latched_durability="transient_local",
                                  listener_wait=5.0)
        self.config: Ros2Config = config_from_args(args, ROBOT)
        self.ros = FakeRos()
        self.bridge = build_bridge(self.config, self.bus, self.ros, clock=lambda: self.now)
        self.inbox = Inbox()
        for key_expr in self.bridge.subscriptions():
            self.bus.subscribe(key_expr, self.inbox.put)
        self.now = 0.0

    def settle(self, quiet_s: float = 2.0) -> None:
        quiet = 0.0
        for _ in range(10_000):
            self.now += 0.05
            self.bridge.tick(self.now)
            n = self.inbox.drain(self.bridge) + self.learner_inbox.drain(self.learner)
            quiet = quiet + 0.05 if n == 0 else 0.0
            if quiet >= quiet_s:
                return
        raise AssertionError("never went quiet")

    def status(self) -> dict:
        return json.loads(self.ros.on("status")[-1])

    def decoded(self, channel: str):
        return [decoder_for(channel).decode(p) for _, p in self.bus.messages(
            getattr(KEYS, channel))]


def question_of(task, q: dict) -> Question:
    index = task.index
    return Question(Kind(q["kind"]), pre=None if q["pre"] is None else index(q["pre"]),
                    post=None if q["post"] is None else index(q["post"]), adverb=q["adverb"],
                    choices=tuple(index(c) for c in q["choices"]) or None)


@pytest.mark.parametrize("options", ["default", "review"])
def test_the_robots_topics_drive_a_session_to_the_model_of_the_core(options):
    """With "review", the learner asks about each demonstration after it ends: the robot
    answers those with no action pending, and the next demonstration waits for them."""
    rig = Rig(options)
    task = rig.task
    user = load_user(USER_PATH, task)
    teacher = VirtualTeacher(task, user, SEED)
    demos = [[task.ids[a] for a in d] for d in demonstrations(task, user, SEED, DEMOS)]
    rig.bridge.start()
    rig.settle()
    # Bad input first: one error on each side, nothing changes.
    rig.bridge.take_action(b"toast")
    rig.bridge.take_action(b"\xff\xfe")
    rig.bridge.take_answer(b"yes")
    rig.bridge.refused_on_ros("action", "not a serialized std_msgs/String (3 bytes)",
                              "malformed")
    rig.settle()
    ros_errors = [json.loads(e) for e in rig.ros.on("error")]
    assert [(e["topic"], e["code"]) for e in ros_errors] == [
        ("/taskpref/action", "unknown_action"), ("/taskpref/action", "malformed"),
        ("/taskpref/action", "malformed"), ("/taskpref/answer", "unknown_question")]
    zenoh_errors = [m for m in rig.decoded("error") if isinstance(m, ErrorReported)]
    zenoh_errors += [decoder_for("error").decode(p) for _, p in rig.bus.messages(
        SessionKeys(ROBOT, "unknown").error)]
    assert sorted((m.key, m.code, m.reason) for m in zenoh_errors) == sorted(
        (e["topic"], e["code"], e["reason"]) for e in ros_errors)
    assert rig.status()["phase"] == "ready"

    answered = set()
    for _ in range(400):
        status = rig.status()
        question = json.loads(rig.ros.on("question")[-1]) if rig.ros.on("question") else None
        if status["phase"] == "finished":
            break
        if question is not None and question["open"] and question["question_id"] not in answered:
            assert status["phase"] == "question"
            answered.add(question["question_id"])
            answer = teacher.answer(question_of(task, question))
            rig.bridge.take_answer(f"{question['question_id']} {answer}".encode())
        elif status["phase"] == "ready":
            rig.bridge.take_action(demos[status["demo"]][status["step"]].encode())
        rig.settle()
    assert rig.status()["phase"] == "finished", rig.status()
    expected = in_process_session(SESSION, SEED, DEMOS, learner_options=options)
    assert_same_model(_model(rig), expected)
    phase = [m for m in rig.decoded("question") if isinstance(m, QuestionAsked)
             and m.phase == "review"]
    assert len(phase) == expected["reviewed"] and (options == "default") == (not phase)
    said = [m.text for m in rig.decoded("speech") if isinstance(m, Utterance)]
    assert rig.ros.on("say") == said and said  # every line, in the order said
    given = [m for m in rig.decoded("answer") if isinstance(m, AnswerGiven)]
    assert len(given) == len(answered) == expected["questions_asked"] > 0
    assert {m.source for m in given} == {"ros2"}
    closed = [json.loads(q) for q in rig.ros.on("question") if not json.loads(q)["open"]]
    assert {q["question_id"] for q in closed} == answered


def _model(rig: Rig):
    from taskpref.schemas.keys import rpc_key

    (reply,) = rig.bus.query(f"{rpc_key(ROBOT, 'model')}?session={SESSION}")
    return decoder_for("model").decode(reply[1])


def test_a_string_is_what_rclpy_serializes_and_what_is_not_is_refused():
    from rclpy import serialization
    from std_msgs.msg import String

    for text in ("ham", "", "café ✓", "x" * 1000):
        raw = serialization.serialize_message(String(data=text))
        assert encode_string(text) == raw
        assert string_bytes(raw) == text.encode()
        assert serialization.deserialize_message(encode_string(text), String).data == text
    head = b"\x00\x01\x00\x00"
    for bad in (b"", head, head + b"\x09\x00\x00\x00ham\x00",
                b"\x07\x07\x00\x00\x04\x00\x00\x00ham\x00", head + b"\x04\x00\x00\x00hamX"):
        with pytest.raises(Refused):
            string_bytes(bad)


def test_every_topic_its_qos_and_the_namespace_are_checked():
    table = topic_table("/nemo/taskpref", RosQos())
    for name in TOPICS:
        assert f"/nemo/taskpref/{name}" in table
    assert re.search(r"out /nemo/taskpref/question +reliable, transient_local, depth 1 ", table)
    assert re.search(r"in  /nemo/taskpref/action +reliable, volatile, depth 10 ", table)
    for bad, option in (({"reliability": "sometimes"}, "--qos-reliability"),
                        ({"depth": 0}, "--qos-depth"),
                        ({"latched_durability": "forever"}, "--latched-durability")):
        with pytest.raises(ValueError, match=option):
            RosQos(**bad)
    for bad in ("taskpref", "/", "/1robot", "/a//b", "/a-b"):
        with pytest.raises(ValueError, match="--namespace"):
            check_namespace(bad)
    assert check_namespace("/robot_1/taskpref") == "/robot_1/taskpref"


def test_export_writes_a_rosbag2_that_rosbags_reads_back(tmp_path, capsys):
    from taskpref.tools.cli import main
    from taskpref.tools.recordings.recording import open_recording

    recording = TASK_PATH.parents[2] / "docs" / "terminal-session.mcap"
    assert main(["export", str(recording), "--rosbag2", str(tmp_path / "bags")]) == 0
    (bag,) = (tmp_path / "bags").iterdir()
    items = read_bag(bag)
    with open_recording(recording) as rec:
        recorded = [(m.log_time_ns, decoder_for(m.channel).decode(m.payload))
                    for m in rec.messages({"action", "answer", "speech", "question"})]
    session = bag.name
    expected = []
    for t, m in recorded:
        if m.session != session:
            continue
        match m:
            case ActionObserved():
                expected.append(("/taskpref/action", t, f"{m.demo}:{m.step} {m.action}"))
            case AnswerGiven():
                expected.append(("/taskpref/answer", t, f"{m.question_id} {m.answer}"))
            case Utterance():
                expected.append(("/taskpref/say", t, m.text))
            case QuestionAsked():
                line = json.loads(next(x for topic, tt, x in items
                                       if topic == "/taskpref/question" and tt == t))
                assert (line["question_id"], line["text"], line["open"]) == (
                    m.question_id, m.text, True)
                assert [o["answer"] for o in line["options"]] == [o.answer for o in m.options]
                expected.append(("/taskpref/question", t, json.dumps(line, ensure_ascii=False,
                                                                     separators=(",", ":"))))
            case TurnEnded(question_id=qid) if qid:
                expected.append(("/taskpref/question", t, json.dumps(
                    {"session": session, "question_id": qid, "open": False},
                    separators=(",", ":"))))
    assert sorted(items) == sorted(expected) and len(items) > 20
    actions = [x for topic, _, x in items if topic == "/taskpref/action"]
    assert actions[0] == "0:0 bread"
    assert main(["export", str(recording), "--rosbag2", str(tmp_path / "bags")]) == 2
    assert "is never overwritten" in capsys.readouterr().err
