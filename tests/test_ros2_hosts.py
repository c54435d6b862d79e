"""A ROS 2 robot on its own host (tests/netns.py, tests/hosts_support.py): the robot's
perception and text-to-speech are a separate rclpy process (tests/ros2_robot.py) beside
`taskpref ros2` on the robot host; the learner is on the server host, the recorder on the
workstation, over Zenoh between the hosts' routers.

    robot         router, taskpref ros2, the rclpy robot (Fast DDS, a ROS domain of its own)
    server        router, learner
    workstation   router, recorder

The robot gives two demonstrations' action ids on /taskpref/action, answers every question
it sees on /taskpref/question through /taskpref/answer and takes every line on
/taskpref/say. The node is killed with SIGKILL in the middle of the session and started
again: the session completes with the in-process learner's model, the recording holds
every action, answer, question and line (and, exported as a rosbag2 read back by the
rosbags library, what the robot had on its topics), and each bad input the robot gave
first is one error on /taskpref/error and one ErrorReported; so over mutual TLS with the
routers' ACL by role, the node's role its own (ros2). Needs root (network namespaces),
skipped without, saying why.
"""

from __future__ import annotations

import collections
import json
import signal

import pytest
from helpers import robot_name
from hosts_support import Deployment
from netns import Network
from ros2_support import RobotProcess, read_bag, ros_domain
from system_support import (
    TASK_PATH,
    assert_same_model,
    in_process_session,
    start_recorder,
    typed_actions,
    wait_until_recorded,
)
from taskpref.schemas.keys import decoder_for, parse_channel_key
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    ErrorReported,
    QuestionAsked,
    Utterance,
)
from taskpref.tools.cli import main
from taskpref.tools.recordings.recording import open_recording

pytestmark = pytest.mark.slow

SEED = 2
DEMOS = 2
SESSION = "ros1"
# The node is killed as soon as the robot has given its third action (the node taking it,
# or the learner's turn after it beginning), or its second answer (the answer on its way).
KILL_AFTER = {"action": 3, "answer": 2}
SESSION_TIMEOUT_S = 180.0


def _of_session(items, channel: str, kind):
    out = []
    for key, payload in items:
        try:
            _, session, ch = parse_channel_key(key)
        except ValueError:
            continue
        if session == SESSION and ch == channel:
            m = decoder_for(channel).decode(payload)
            if isinstance(m, kind):
                out.append(m)
    return out


@pytest.mark.parametrize(("when", "secure"), [("action", False), ("answer", True)],
                         ids=["killed-after-an-action", "killed-after-an-answer-mutual-tls"])
def test_a_ros2_robot_teaches_a_session_through_the_node_killed_and_restarted(
        request, tmp_path, monkeypatch, when, secure):
    """Over mutual TLS too, the node with its own role's certificate (ros2): the routers'
    ACL refuses it nothing."""
    robot = robot_name(request, prefix="ros2-")
    with (ros_domain() as domain, Network(("robot", "server", "workstation"),
                                          (("robot", "server"), ("server", "workstation")))
          as net, Deployment(net, robot, tmp_path, secure=secure) as d):
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        d.start_routers()
        d.observe()
        recording = tmp_path / "recording.mcap"
        recorder = start_recorder(d["workstation"], recording, "--flush", "0.2")
        d["server"].start_learner(tmp_path / "snapshots", SEED)
        r = d["robot"]
        node_args = ["ros2", *r.connect_args(), "--session", SESSION, "--task", str(TASK_PATH),
                     "--demos", str(DEMOS)]
        node = r.start("ros2", node_args)
        r.wait_alive("ros2", node)
        the_robot = RobotProcess(net["robot"].prefix, tmp_path / "robot.log", SEED, DEMOS,
                                 "--bad-first")
        try:
            the_robot.wait_for(lambda rb: len(rb.of(when)) >= KILL_AFTER[when], 60.0,
                               f"{KILL_AFTER[when]} {when}s given")
            node.kill()
            assert node.popen.returncode == -signal.SIGKILL
            node = r.restart(node)
            the_robot.wait_for(lambda rb: rb.of("finished"), SESSION_TIMEOUT_S,
                               f"the session finished\n{d.logs()}")
            assert node.wait(60.0) == 0, node.tail()
            assert the_robot.popen.wait(30.0) == 0, the_robot.log.read_text()[-3000:]
        finally:
            the_robot.stop()

        model = r.model(SESSION, timeout_s=10.0)
        expected = in_process_session(SESSION, SEED, DEMOS)
        assert_same_model(model, expected)
        assert expected["questions_asked"] > 0

        # Each bad input: one error on the ROS 2 side and one on Zenoh, the same.
        ros_errors = [json.loads(e["data"]) for e in the_robot.of("error")]
        bad = the_robot.refusals()
        assert sorted((e["topic"], e["code"]) for e in bad) == [
            ("/taskpref/action", "malformed"), ("/taskpref/action", "unknown_action"),
            ("/taskpref/answer", "unknown_question")], ros_errors
        seen = d.seen()
        zenoh_errors = [m for k, p in seen if k.endswith("/error")
                        for m in [decoder_for("error").decode(p)] if isinstance(m, ErrorReported)
                        and m.service in ("capture", "dialogue")]
        assert sorted((m.key, m.code, m.reason) for m in zenoh_errors) == sorted(
            (e["topic"], e["code"], e["reason"]) for e in ros_errors)

        # The recording holds every exchange.
        wait_until_recorded(recording, {(k, p) for k, p in seen
                                        if f"/{SESSION}/" in k}, 30.0)
        recorder.signal(signal.SIGINT)
        assert recorder.wait(30.0) == 0, recorder.tail()
        with open_recording(recording) as rec:
            items = [(m.key, m.payload) for m in rec.messages()]
        actions = _of_session(items, "action", ActionObserved)
        assert [a.action for a in sorted(actions, key=lambda a: (a.demo, a.step))] == \
            typed_actions(SEED, DEMOS)
        answers = _of_session(items, "answer", AnswerGiven)
        asked = {m.question_id: m for m in _of_session(items, "question", QuestionAsked)}
        assert len(asked) == model.questions_asked
        given = {e["question_id"]: e["answer"] for e in the_robot.of("answer")}
        assert {a.question_id: a.answer for a in answers} == given
        assert set(given) == set(asked) and {a.source for a in answers} == {"ros2"}
        shown = {json.loads(e["data"])["question_id"] for e in the_robot.of("question")
                 if json.loads(e["data"])["open"]}
        assert shown == set(asked)
        said = collections.Counter(e["data"] for e in the_robot.of("say"))
        recorded = collections.Counter(u.text for u in _of_session(items, "speech", Utterance))
        assert said == recorded, (said - recorded, recorded - said)

        # The recording as a rosbag2, read back by rosbags: what the robot had on its topics.
        assert main(["export", str(recording), "--rosbag2", str(tmp_path / "bags")]) == 0
        bag = read_bag(tmp_path / "bags" / SESSION)
        on = collections.defaultdict(list)
        for topic, _, text in bag:
            on[topic].append(text)
        assert collections.Counter(on["/taskpref/say"]) == said
        assert sorted(on["/taskpref/action"]) == sorted(
            f"{a.demo}:{a.step} {a.action}" for a in actions)
        assert sorted(on["/taskpref/answer"]) == sorted(f"{q} {a}" for q, a in given.items())
        live = {e["data"] for e in the_robot.of("question")}
        opened = [line for line in on["/taskpref/question"] if json.loads(line)["open"]]
        assert set(opened) <= live and len(set(opened)) == len(asked)
        if secure:
            refused = [line for proc in d.routers.values()
                       for line in proc.output().splitlines() if "refused" in line]
            assert not refused, refused[:5]
    assert not net.left_behind(), "the test's namespaces are left behind"
