"""`taskpref ros2 --beside` as processes on one router (docs/robots.md, "Beside a capture and
a dialogue"): a page-less capture (`--source zenoh`) and dialogue (`--answerer zenoh`), the
node beside them, and a separate rclpy process as the robot (tests/ros2_robot.py) giving
the virtual user's actions pinned on /taskpref/action when /taskpref/status says so and the
virtual teacher's answers to what /taskpref/question shows, first a bad action id, an
answer to no question and a String that is not UTF-8.

The session ends with the in-process learner's model, bit for bit: the node counts nothing
and nothing is counted twice (each action once in the recording, each answer once, from
the zenoh answerer). Each bad input is one error on /taskpref/error and one ErrorReported of
the capture's or the dialogue's. The recording holds every action, answer, question and
line; the robot was shown every question and said every line. Killed with SIGKILL after the
robot's third action and started again, the node continues: the same model (the lines said
while it was down are the robot's only loss, and the recording holds them). Over mutual TLS,
every process with its own role's certificate, the node the perception role's: the same,
and the router refuses nothing; the perception role may not publish a capture's message.
"""

from __future__ import annotations

import base64
import collections
import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import free_endpoint, robot_name, wait_until
from ros2_support import RobotProcess, ros_domain
from system_support import (
    TASK_PATH,
    ChannelLog,
    System,
    assert_same_model,
    in_process_session,
    start_recorder,
    typed_actions,
    wait_until_recorded,
)
from taskpref.schemas.keys import channel_key, decoder_for, input_key, parse_channel_key
from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    ErrorReported,
    QuestionAsked,
    Utterance,
    encode,
)
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.run.secure import init

pytestmark = pytest.mark.slow

SEED = 2
DEMOS = 2
SESSION = "bs1"
KILL_AFTER_ACTIONS = 3
SESSION_TIMEOUT_S = 180.0
INTRUDER = Path(__file__).resolve().parent / "secure_intruder.py"
TOPIC_OF = {"observed": "/taskpref/action", "replied": "/taskpref/answer"}


def _of_session(items, channel: str, kind) -> list:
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


def _intrude(s: System, role: str, key: str, payload: bytes) -> None:
    """tests/secure_intruder.py: `payload` put on `key` with `role`'s certificate."""
    done = subprocess.run(
        [sys.executable, str(INTRUDER), "--connect", s.endpoint, "--robot", s.robot,
         "--secure", str(s.secure), "--role", role, "--key", key, "--payload-b64",
         base64.b64encode(payload).decode(), "--count", "1", "--plain"],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and json.loads(done.stdout.splitlines()[-1])["opened"], (
        done.stdout + done.stderr)


@pytest.mark.parametrize(("kill", "secure", "options"),
                         [(False, False, "default"), (True, False, "default"),
                          (False, True, "default"), (False, False, "review")],
                         ids=["beside", "beside-killed-and-restarted", "beside-mutual-tls",
                              "beside-question-phase"])
def test_the_node_beside_a_capture_and_a_dialogue_adds_the_robots_eyes_and_ears(
        request, tmp_path, monkeypatch, kill, secure, options):
    """Over mutual TLS too: each process with its own role's certificate (the node: the
    perception role's), the router's ACL refusing them nothing; a zenoh program with the
    perception role's certificate may put an action id on observed, and may not publish an
    ActionObserved (the capture's): the router refuses it. With the question phase after
    each demonstration ("review"), the robot answers those questions with no action
    pending, and gives the next demonstration's first action only after them."""
    robot = robot_name(request, prefix="beside-")
    directory = init(tmp_path / "secure", robot, ["localhost"]).path if secure else None
    with (ros_domain() as domain,
          System(free_endpoint("tls" if secure else "tcp"), robot, tmp_path,
                 secure=directory) as s):
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        router = s.start_router()
        seen = ChannelLog(s)
        recording = tmp_path / "recording.mcap"
        recorder = start_recorder(s, recording, "--flush", "0.2")
        s.start_learner(tmp_path / "snapshots", SEED, "--learner-options", options)
        dialogue = s.start("dialogue", ["dialogue", *s.connect_args(), "--task", str(TASK_PATH),
                                        "--answerer", "zenoh", "--speech", "none"])
        s.wait_alive("dialogue", dialogue)
        capture = s.start("capture", [
            "capture", *s.connect_args(), "--session", SESSION, "--task", str(TASK_PATH),
            "--source", "zenoh", "--demos", str(DEMOS)])
        s.wait_alive("capture", capture)
        node = s.start("ros2", ["ros2", *s.connect_args(), "--session", SESSION, "--task",
                                str(TASK_PATH), "--demos", str(DEMOS), "--beside"])
        s.wait_alive("perception", node)
        the_robot = RobotProcess([], tmp_path / "the_robot.log", SEED, DEMOS, "--bad-first")
        try:
            if kill:
                the_robot.wait_for(lambda rb: len(rb.of("action")) >= KILL_AFTER_ACTIONS, 60.0,
                               f"{KILL_AFTER_ACTIONS} actions given\n{s.logs()}")
                node.kill()
                assert node.popen.returncode == -signal.SIGKILL
                node = s.restart(node)
            the_robot.wait_for(lambda rb: rb.of("finished"), SESSION_TIMEOUT_S,
                           f"the session finished\n{s.logs()}")
            assert capture.wait(60.0) == 0, capture.tail()
            assert node.wait(30.0) == 0, node.tail()
            assert the_robot.popen.wait(30.0) == 0, the_robot.log.read_text()[-3000:]
        finally:
            the_robot.stop()

        model = s.model(SESSION, timeout_s=10.0)
        expected = in_process_session(SESSION, SEED, DEMOS, learner_options=options)
        assert_same_model(model, expected)
        assert expected["questions_asked"] > 0
        assert (expected["reviewed"] > 0) == (options == "review")
        assert "Traceback" not in node.output()

        # Each bad input: one error on the ROS 2 side and one on Zenoh, the same.
        items = seen.snapshot()
        ros_errors = [json.loads(e["data"]) for e in the_robot.of("error")]
        bad = the_robot.refusals(("duplicate", "out_of_window"))
        assert sorted((e["topic"], e["code"]) for e in bad) == [
            ("/taskpref/action", "malformed"), ("/taskpref/action", "unknown_action"),
            ("/taskpref/answer", "unknown_question")], ros_errors
        zenoh_errors = [m for k, p in items if k.endswith("/error")
                        for m in [decoder_for("error").decode(p)] if isinstance(m, ErrorReported)]
        about_inputs = [(TOPIC_OF[m.key.rsplit("/", 1)[1]], m.code, m.reason)
                        for m in zenoh_errors if m.key.rsplit("/", 1)[1] in TOPIC_OF]
        assert len(about_inputs) == len(zenoh_errors), zenoh_errors  # no other error
        shown = sorted((e["topic"], e["code"], e["reason"]) for e in ros_errors)
        if kill:  # a refusal of a pinned action given again may come while it is down
            assert not collections.Counter(shown) - collections.Counter(about_inputs)
            assert sorted(x for x in about_inputs if x[1] not in (
                "duplicate", "out_of_window")) == sorted(
                (e["topic"], e["code"], e["reason"]) for e in ros_errors
                if e["code"] not in ("duplicate", "out_of_window"))
        else:
            assert shown == sorted(about_inputs)

        # The recording holds every exchange, each once.
        wait_until_recorded(recording, {(k, p) for k, p in items if f"/{SESSION}/" in k}, 30.0)
        recorder.signal(signal.SIGINT)
        assert recorder.wait(30.0) == 0, recorder.tail()
        with open_recording(recording) as rec:
            recorded = [(m.key, m.payload) for m in rec.messages()]
        actions = _of_session(recorded, "action", ActionObserved)
        assert [a.action for a in sorted(actions, key=lambda a: (a.demo, a.step))] == \
            typed_actions(SEED, DEMOS)
        assert len({(a.demo, a.step) for a in actions}) == len(actions)
        answers = _of_session(recorded, "answer", AnswerGiven)
        asked = {m.question_id: m for m in _of_session(recorded, "question", QuestionAsked)}
        assert len(asked) == model.questions_asked == len(answers)
        given = {e["question_id"]: e["answer"] for e in the_robot.of("answer")}
        assert {a.question_id: a.answer for a in answers} == given
        assert {a.source for a in answers} == {"zenoh"}
        lines = [json.loads(e["data"]) for e in the_robot.of("question")]
        assert {q["question_id"] for q in lines if q["open"]} == set(asked)
        for q in lines:
            if q["open"]:
                m = asked[q["question_id"]]
                assert (q["text"], [o["answer"] for o in q["options"]]) == (
                    m.text, [o.answer for o in m.options])
        said = collections.Counter(e["data"] for e in the_robot.of("say"))
        spoken = collections.Counter(u.text for u in _of_session(recorded, "speech", Utterance))
        if kill:
            assert not said - spoken and said, (said - spoken)
        else:
            assert said == spoken, (said - spoken, spoken - said)
        if not secure:
            return
        log = router.output()
        assert not re.search(r"router: refused", log), log[-3000:]
        # The perception role: an id on observed gets through, a capture's message does not.
        forged = encode(ActionObserved(session="forged", seq=0, stamp_ns=1, publisher="capture",
                                       epoch=1, order=0, demo=0, step=0, action="bread"))
        free: list[bytes] = []
        s.bus.subscribe(input_key(robot, "free", "observed"), lambda k, p: free.append(p))
        _intrude(s, "perception", channel_key(robot, "forged", "action"), forged)
        _intrude(s, "perception", input_key(robot, "free", "observed"), b"bread")
        wait_until(lambda: free == [b"bread"], 20.0, "the put on observed")
        assert not [k for k, _ in seen.snapshot() if "/forged/" in k]
        wait_until(lambda: re.search(
            rf"router: refused Put \(ingress\) on {channel_key(robot, 'forged', 'action')}:"
            r" not allowed for role perception", router.output()), 20.0,
            "the router's refusal in its log")
