"""A robot's own programs as the capture's and the dialogue's inputs (docs/robots.md), with
real processes on the module's router.

1. `capture --source stdin`: action ids one per line (a bad line among them is one error
   each) drive a session to the model the virtual source gives.
2. The two plain zenoh-python programs of docs/robots.md, taken from the page as they are:
   the perception program's action ids to `capture --source zenoh`, the answers program's
   to `dialogue --answerer zenoh` (this test types the virtual teacher's answers to the
   questions it prints): the same model; bad items on either key are one error each.
3. The sources' own rules, without processes: items taken in order, a pinned one once, bad
   ones refused with their code; an answer taken only for the open question.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from system_support import (
    TASK_PATH,
    USER_PATH,
    System,
    assert_same_model,
    in_process_session,
    typed_actions,
)
from taskpref.schemas.files import load_task, load_user
from taskpref.schemas.messages import AnswerGiven, ErrorReported, QuestionAsked
from taskpref.schemas.questions import read_question
from taskpref.services.dialogue.answerers import VirtualTeacher

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "robots.md"
SEED = 2
DEMOS = 2
SESSION_TIMEOUT_S = 90.0


def doc_program(first_line: str) -> str:
    """The ```python block of docs/robots.md that starts with `first_line`."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    found = [b for b in blocks if b.startswith(first_line)]
    assert len(found) == 1, f"{DOC}: {len(found)} python blocks start with {first_line!r}"
    return found[0]


def errors_of(collector, service: str) -> list[ErrorReported]:
    return [m for m in collector.messages if isinstance(m, ErrorReported)
            and m.service == service]


def test_stdin_action_ids_drive_a_session_to_the_model_of_the_virtual_source(system, tmp_path):
    s: System = system
    s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED)
    errors = s.collect("st1", "error")
    capture = s.start("capture", [
        "capture", *s.connect_args(), "--session", "st1", "--task", str(TASK_PATH),
        "--source", "stdin", "--demos", str(DEMOS)], typed=True)
    stdin = capture.popen.stdin
    stdin.write(b"end\n toast \n\n\xff\xfebread\n")  # nothing done yet; unknown; blank; not UTF-8
    for action in typed_actions(SEED, DEMOS):
        stdin.write(f"{action}\n".encode())
    stdin.flush()
    code = capture.wait(SESSION_TIMEOUT_S)
    assert code == 0, f"capture exited with {code}\n{s.logs()}"

    assert_same_model(s.model("st1"), in_process_session("st1", SEED, DEMOS))
    refused = errors.wait_until(lambda ms: len(ms) >= 3, 5.0, "three errors")
    # The first two as they are read, the third as the capture takes it.
    assert [(m.key, m.code) for m in refused] == [
        ("stdin line 2", "unknown_action"), ("stdin line 4", "malformed"),
        ("stdin line 1", "malformed")], refused
    assert "'toast' is not an action id of task" in refused[0].reason
    assert "not UTF-8" in refused[1].reason
    assert "'end' with nothing demonstrated" in refused[2].reason


class Program:
    """A docs program as a process of its own: its stdin ours, its stdout read by line."""

    def __init__(self, source: str, args: list[str], log: Path):
        self.log = log
        self.popen = subprocess.Popen([sys.executable, "-c", source, *args],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=log.open("wb"), text=True, bufsize=1)
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self._changed.notify_all()

    def wait_line(self, n: int, timeout_s: float) -> str:
        """Its n-th line (0-based)."""
        with self._changed:
            if not self._changed.wait_for(lambda: len(self.lines) > n, timeout_s):
                raise AssertionError(f"line {n} not printed within {timeout_s:g} s:"
                                     f" {self.lines}\n{self.log.read_text()}")
            return self.lines[n]

    def write(self, line: str) -> None:
        self.popen.stdin.write(line + "\n")
        self.popen.stdin.flush()

    def close_input(self) -> None:
        self.popen.stdin.close()

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait()


def test_the_docs_perception_and_answers_programs_drive_a_session(system, tmp_path):
    s: System = system
    session = "zp1"
    task = load_task(TASK_PATH)
    teacher = VirtualTeacher(task, load_user(USER_PATH, task), SEED)
    keys = s.keys(session)
    s.start_learner(tmp_path / "snapshots", SEED)
    s.start_dialogue(SEED, "--answerer", "zenoh")
    errors = s.collect(session, "error")
    unknown = s.collect("unknown", "error")  # of a session the dialogue has asked nothing
    questions = s.collect(session, "question")
    answers = s.collect(session, "answer")
    capture = s.start("capture", [
        "capture", *s.connect_args(), "--session", session, "--task", str(TASK_PATH),
        "--source", "zenoh", "--demos", str(DEMOS)])
    s.wait_alive("capture", capture)

    # Bad items first, each one error: the capture's and the dialogue's.
    s.bus.publish(keys.observed, b"toast")
    s.bus.publish(keys.observed, b"\xc3\x28")
    s.bus.publish(keys.observed, b"end")
    s.bus.publish(keys.replied, b"yes")
    errors.wait_until(lambda ms: len(ms) >= 3, 10.0, "the capture's three errors")
    unknown.wait_until(lambda ms: len(ms) >= 1, 10.0, "the dialogue's error")

    answering = Program(doc_program("# answers.py"), [s.endpoint, s.robot],
                        tmp_path / "answers.log")
    perceiving = Program(doc_program("# perception.py"), [s.endpoint, s.robot, session],
                         tmp_path / "perception.log")
    try:
        assert answering.wait_line(0, 20.0) == "listening"
        for action in typed_actions(SEED, DEMOS):
            perceiving.write(action)
        perceiving.close_input()
        n = 1
        deadline = time.monotonic() + SESSION_TIMEOUT_S
        while capture.popen.poll() is None:
            assert time.monotonic() < deadline, f"the session not over\n{s.logs()}"
            try:
                line = answering.wait_line(n, 1.0)
            except AssertionError:
                continue
            shown_session, qid = line.split()[:2]
            assert shown_session == session
            questions.wait_until(
                lambda ms, qid=qid: any(isinstance(m, QuestionAsked) and m.question_id == qid
                                        for m in ms), 5.0, f"question {qid}")
            asked = next(m for m in questions.messages
                         if isinstance(m, QuestionAsked) and m.question_id == qid)
            assert line == f"{session} {qid} {asked.text} | " + " ".join(
                o.answer for o in asked.options)
            if n == 1:  # not an answer id: refused, the question stays open
                answering.write(f"{session} maybe")
            answer = teacher.answer(read_question(task, asked))
            answering.write(f"{session} {qid} {answer}")
            n += 1
        assert capture.wait(SESSION_TIMEOUT_S) == 0, s.logs()
        assert perceiving.popen.wait(10.0) == 0, (tmp_path / "perception.log").read_text()
    finally:
        answering.stop()
        perceiving.stop()

    model = s.model(session)
    assert_same_model(model, in_process_session(session, SEED, DEMOS))
    given = [m for m in answers.messages if isinstance(m, AnswerGiven)]
    assert len(given) == model.questions_asked > 0
    assert {m.source for m in given} == {"zenoh"}
    assert [(m.service, m.key, m.code) for m in errors.messages] == [
        ("capture", keys.observed, "unknown_action"), ("capture", keys.observed, "malformed"),
        ("capture", keys.observed, "malformed"),
        ("dialogue", keys.replied, "invalid_answer"),
    ], errors.messages
    assert [(m.service, m.key, m.code) for m in unknown.messages] == [
        ("dialogue", keys.replied, "unknown_question")], unknown.messages


# -- the sources' own rules (no processes) -----------------------------------------------------


def test_given_actions_are_taken_in_order_pinned_ones_once_and_bad_ones_refused():
    from taskpref.services.capture.given import GivenActions
    from taskpref.services.capture.service import Signal

    task = load_task(TASK_PATH)
    refused = []
    actions = GivenActions(task, on_refused=refused.append, limit=5)
    for item in (b"  bread\n", b"", b"0:1 ham", b"0:1 ham", b"9:9 ham", b"cheese"):
        actions.give(item, "k")
    actions.give(b"serve", "k")  # a sixth waiting: over the limit
    assert [e.code for e in refused] == ["out_of_window"]
    taken = []
    for demo, step in ((0, 0), (0, 1), (0, 2), (0, 2)):
        actions.prompt(demo, step)
        taken.append(actions.next())
    assert taken == [task.index("bread"), task.index("ham"), task.index("cheese"), None]
    assert [(e.code, e.where) for e in refused] == [
        ("out_of_window", "k"), ("duplicate", "k"), ("out_of_window", "k")]
    assert "given for demonstration 0 step 1; the capture is at demonstration 0 step 2" in \
        refused[1].reason
    actions.give("end", "k")  # the task's end action first, then the end
    assert (actions.next(), actions.next()) == (task.end_index, Signal.END)
    actions.end_of_input()
    assert actions.next() is Signal.QUIT
    assert len(actions.errors()) == 3 and actions.errors() == []


def test_given_answers_answer_the_open_question_only():
    from taskpref.services.core.questions import Kind, Question
    from taskpref.services.dialogue.answerers import GivenAnswerer, Prompt

    answerer = GivenAnswerer("zenoh")
    options = (("yes", "Yes"), ("no", "No"), ("dont_know", "I don't know"))
    q = Question(Kind.SFQ, post=0, adverb="always")
    answerer.give("s1", b"yes", "k")  # no question yet
    assert answerer.poll() == []
    answerer.ask(Prompt("s1", "q1", "Do you always start with bread?", options, q))
    for item in (b"maybe", b"q0 yes", b"\xff", b"q1 no"):
        answerer.give("s1", item, "k")
    (answer,) = answerer.poll()
    assert (answer.question_id, answer.answer) == ("q1", "no")
    assert [e.code for e in answerer.errors()] == [
        "unknown_question", "invalid_answer", "question_closed", "malformed"]
    answerer.give("s1", b"q1 yes", "k")  # answered already: refused, not taken again
    assert answerer.poll() == [] and [e.code for e in answerer.errors()] == ["question_closed"]
    # the same answer given again (a robot whose answer raced the question's close), with the
    # next question open: a duplicate, and the open question is not taken by it
    answerer.ask(Prompt("s1", "q2", "Do you always end with serve?", options, q))
    answerer.give("s1", b"q1 no", "k")
    assert answerer.poll() == []
    (error,) = answerer.errors()
    assert error.code == "duplicate" and "q1" in error.reason
    answerer.withdraw("s1", "q2")
    answerer.give("s1", b"q2 yes", "k")
    assert answerer.poll() == [] and [e.code for e in answerer.errors()] == ["question_closed"]
