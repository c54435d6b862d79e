"""The demo's transcript: the session as it happens, one line per event, in causal order.

    person : (bread)                                  the action (capture)
    robot  : After taking the bread, do you ...?      the question, once said (dialogue)
    teacher: first                                    its answer (dialogue's answerer)
    robot  : I was not expecting this.                the feedback on it (dialogue)
    person : (butter)                                 the next action

The messages come from three processes on three channels, each on its own transport thread,
and a line goes out once said, so they arrive in any order: an answer before its question's
line, the feedback after the next action. The transcript puts each where it belongs, turn
by turn (an action, then what the learner decided for it: its question's line, the answer,
the feedback; or the line of no question), and one writer prints them, whole lines under
one lock. A line that never comes (a dialogue that died) is given up `grace_s` after the
next action, so the transcript never stalls; `close` flushes what is left.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

from taskpref.schemas.messages import (
    ActionObserved,
    AnswerGiven,
    Message,
    NoQuestion,
    QuestionAsked,
    TurnEnded,
    Utterance,
)

__all__ = ["Transcript", "CHANNELS"]

CHANNELS = ("action", "question", "speech", "answer")  # what the transcript follows

_NEW, _DECISION, _LINE, _ANSWER, _FEEDBACK, _DONE = range(6)  # a turn's stages, in order
_FEEDBACK_AFTER = ("answered",)  # a turn ending so gets a feedback line (dialogue service)


@dataclass
class _Turn:
    action: str
    stage: int = _NEW
    question_id: str | None = None
    decided: bool = False
    no_question_line: bool = False
    outcome: str | None = None
    next_at: float | None = None  # when the next action came (or the transcript closed)


@dataclass
class _Said:
    questions: dict[str, str] = field(default_factory=dict)  # question id -> its line
    answers: dict[str, str] = field(default_factory=dict)
    feedback: dict[str, list[str]] = field(default_factory=dict)
    no_question: deque[str] = field(default_factory=deque)


class Transcript:
    """Feed it every message of the session's action, question, speech and answer channels
    (`on`, from any thread); call `tick` now and then (a line given up prints the next) and
    `close` at the end."""

    def __init__(self, out: TextIO | None = None, *, grace_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic):
        self._out = out
        self._grace_s = grace_s
        self._clock = clock
        self._lock = threading.Lock()
        self._turns: list[_Turn] = []
        self._by_step: dict[tuple[int, int], _Turn] = {}
        self._cursor = 0
        self._said = _Said()
        self._closed = False

    def on(self, m: Message) -> None:
        with self._lock:
            self._take(m)
            self._advance()

    def tick(self) -> None:
        with self._lock:
            self._advance()

    def close(self, timeout_s: float = 2.0) -> None:
        """Wait up to timeout_s for the lines still to come, then print what is there."""
        deadline = self._clock() + timeout_s
        while self._clock() < deadline:
            with self._lock:
                self._advance()
                if self._cursor >= len(self._turns):
                    return
            time.sleep(0.05)
        with self._lock:
            self._closed = True
            self._advance()

    # -- what came ------------------------------------------------------------------------

    def _take(self, m: Message) -> None:
        said = self._said
        match m:
            case ActionObserved():
                if self._turns:
                    self._turns[-1].next_at = self._clock()
                turn = _Turn(m.action)
                self._turns.append(turn)
                self._by_step[(m.demo, m.step)] = turn
            case QuestionAsked():
                if (turn := self._by_step.get((m.demo, m.step))) is not None:
                    turn.decided, turn.question_id = True, m.question_id
            case NoQuestion():
                if (turn := self._by_step.get((m.demo, m.step))) is not None:
                    turn.decided, turn.no_question_line = True, bool(m.line)
            case TurnEnded():
                if (turn := self._by_step.get((m.demo, m.step))) is not None:
                    turn.outcome = m.outcome
            case AnswerGiven():
                said.answers.setdefault(m.question_id, m.answer)
            case Utterance(role="question", question_id=qid) if qid:
                said.questions[qid] = m.text
            case Utterance(role="feedback", question_id=qid) if qid:
                said.feedback.setdefault(qid, []).append(m.text)
            case Utterance(role="no_question"):
                said.no_question.append(m.text)
            case Utterance():  # a line of no turn ("what have you learned?"): as it comes
                self._print(f"  robot  : {m.text}")

    # -- what goes out --------------------------------------------------------------------

    def _advance(self) -> None:
        while self._cursor < len(self._turns):
            turn = self._turns[self._cursor]
            while turn.stage != _DONE and self._step(turn):
                pass
            if turn.stage != _DONE:
                return
            self._cursor += 1

    def _step(self, turn: _Turn) -> bool:
        """Print the turn's next line if it has come (or give it up); whether it moved on."""
        said, late, qid = self._said, self._given_up(turn), turn.question_id
        stage = turn.stage
        if stage == _NEW:
            self._print(f"  person : ({turn.action})")
            turn.stage = _DECISION
        elif stage == _DECISION:  # the learner's: a question, or none
            if turn.decided or late:
                turn.stage = _LINE if turn.decided else _DONE
        elif stage == _LINE and qid is None:  # no question: its line, if it has one
            if turn.no_question_line and said.no_question:
                self._print(f"  robot  : {said.no_question.popleft()}")
                turn.stage = _DONE
            elif not turn.no_question_line or late:
                turn.stage = _DONE
        elif stage == _LINE:  # the question, once said
            if qid in said.questions:
                self._print(f"  robot  : {said.questions.pop(qid)}")
                turn.stage = _ANSWER
            elif late:
                turn.stage = _ANSWER
        elif stage == _ANSWER:
            unanswered = turn.outcome is not None and turn.outcome not in (
                "answered", "dont_know", "refused")
            if qid in said.answers:
                self._print(f"  teacher: {said.answers[qid]}")
                turn.stage = _FEEDBACK
            elif unanswered or late:
                turn.stage = _DONE
        elif stage == _FEEDBACK:
            wants = turn.outcome in _FEEDBACK_AFTER or said.answers.get(qid) == "dont_know"
            if qid in said.feedback:
                for line in said.feedback.pop(qid):
                    self._print(f"  robot  : {line}")
                turn.stage = _DONE
            elif late or (turn.outcome is not None and not wants):
                turn.stage = _DONE
        return turn.stage != stage

    def _given_up(self, turn: _Turn) -> bool:
        if self._closed:
            return True
        return turn.next_at is not None and self._clock() - turn.next_at > self._grace_s

    def _print(self, line: str) -> None:
        print(line, file=self._out or sys.stdout, flush=True)
