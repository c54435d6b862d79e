"""The demo's transcript (tools/run/transcript.py) prints each turn in causal order whatever
order its messages come in: the action, the question's line, the answer, the feedback, then
the next action; a line of no question in its turn; a line that never comes is given up
after the next action, and the transcript goes on. The whole demo's transcript is checked
in tests/test_up.py (`_causal`)."""

from __future__ import annotations

import io

from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    NoQuestion,
    QuestionAsked,
    TurnEnded,
    Utterance,
)
from taskpref.tools.run.transcript import Transcript

S = "s1"


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _m(cls, **fields):
    return cls(session=S, seq=1, stamp_ns=1, **fields)


def _question(qid: str, demo: int, step: int, text: str) -> QuestionAsked:
    return _m(QuestionAsked, question_id=qid, demo=demo, step=step, kind="PFQ", text=text,
              options=[])


def test_a_turns_lines_come_out_in_its_order_whatever_order_they_arrive_in():
    out, clock = io.StringIO(), Clock()
    t = Transcript(out, clock=clock)
    t.on(_m(AnswerGiven, question_id="q1", answer="first"))  # before its question's line
    t.on(_m(ActionObserved, demo=0, step=0, action="bread"))
    t.on(_m(Utterance, text="Butter or mayo?", role="question", question_id="q1"))
    t.on(_question("q1", 0, 0, "Butter or mayo?"))
    t.on(_m(TurnEnded, demo=0, step=0, outcome="answered", question_id="q1", answer="first"))
    t.on(_m(ActionObserved, demo=0, step=1, action="butter"))  # before the feedback line
    t.on(_m(NoQuestion, demo=0, step=1, reason="threshold", line="Okay!"))
    t.on(_m(Utterance, text="Okay!", role="no_question"))
    t.on(_m(Utterance, text="I knew it!", role="feedback", question_id="q1"))
    t.on(_m(ActionObserved, demo=0, step=2, action="ham"))
    t.on(_m(NoQuestion, demo=0, step=2, reason="end"))
    t.close(0.0)
    assert out.getvalue().splitlines() == [
        "  person : (bread)", "  robot  : Butter or mayo?", "  teacher: first",
        "  robot  : I knew it!", "  person : (butter)", "  robot  : Okay!",
        "  person : (ham)"]


def test_a_line_that_never_comes_is_given_up_after_the_next_action():
    out, clock = io.StringIO(), Clock()
    t = Transcript(out, grace_s=2.0, clock=clock)
    t.on(_m(ActionObserved, demo=0, step=0, action="bread"))
    t.on(_question("q1", 0, 0, "Butter or mayo?"))  # its line is never said
    t.on(_m(ActionObserved, demo=0, step=1, action="butter"))
    t.tick()
    assert out.getvalue().splitlines() == ["  person : (bread)"]  # waiting for the line
    clock.now = 2.5
    t.tick()
    assert out.getvalue().splitlines() == ["  person : (bread)", "  person : (butter)"]
