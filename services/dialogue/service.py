"""The dialogue service's logic: speak each question, collect its answer, say the feedback.

Consumes, for every session of one robot:
    taskpref/<robot>/*/question   QuestionAsked | NoQuestion | QuestionExpired | TurnEnded
                                  (learner)
Produces:
    taskpref/<robot>/<session>/speech   Utterance      what the robot says, once said;
                                                       spoken: a sound was made (speech.py)
    taskpref/<robot>/<session>/answer   AnswerGiven    the answer (source "virtual"/"terminal")
    taskpref/<robot>/<session>/error    ErrorReported  an input it rejected

Per question: the line is said and the answerer is asked; its answer goes out as
AnswerGiven while the question is still open. The voice (voice.py) says the lines one at a
time while the worker goes on; each line's Utterance goes out once it has been said. The
learner ends the turn with TurnEnded: on "answered" the robot says its feedback line (an
"expected" line iff the answer was the one the learner found most likely); "I don't know"
gets the apology at once. QuestionExpired or any other end closes a question: an answer that
comes later is not sent. NoQuestion's line, if any, is said (role="no_question").

Restarts, on either side. A dialogue that starts asks the learner for the questions pending
now (rpc/status, rpc/session) and asks them, so a question survives a dialogue's restart.
Questions the learner stamped before that moment (by its own clock) and that were not
pending then are history, which a new subscriber is given from the learner's cache (the
publishers' caches fill a late subscriber's gap, services/runtime/zenoh_bus.py): they are
not asked again, and NoQuestion lines of then are not said again.
An answer stays unconfirmed until its TurnEnded; when the learner's token comes up again (a
restart), or the same QuestionAsked comes again (a restarted learner asking again), an
unconfirmed answer the learner has not taken is published again, byte for byte.

Bad input (not JSON, not a message of the channel, a session that differs from the key's, a
question that does not fit the task) is reported once, as ErrorReported and one log line,
and changes nothing.
"""

from __future__ import annotations

import json
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from taskpref.schemas.keys import (
    UNKNOWN_SESSION,
    alive_key,
    channel_key,
    check_name,
    input_key,
    parse_channel_key,
    rpc_key,
)
from taskpref.schemas.messages import (
    AnswerGiven,
    ErrorCode,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    TurnEnded,
    Utterance,
    encode,
)
from taskpref.schemas.questions import read_question
from taskpref.schemas.topology import DIALOGUE, LEARNER, ROLES
from taskpref.services.core.questions import DONT_KNOW, Question
from taskpref.services.core.task import Task
from taskpref.services.core.wording import APOLOGY_LINE, feedback_line
from taskpref.services.kit.boundary import Malformed, RefusalLog, decode
from taskpref.services.kit.bus import Bus, MessageWriter, query_json, query_json_all
from taskpref.services.kit.liveliness import LearnerWatch
from taskpref.services.sim.experiment import TeacherConfig
from taskpref.services.sim.virtual_users import VirtualUser

from .answerers import Answer, Answerer, Prompt
from .speech import SpeechConfig
from .voice import Line, Voice

__all__ = [
    "SERVICE",
    "ANSWERERS",
    "DialogueConfig",
    "DialogueService",
]

log = logging.getLogger(__name__)

SERVICE = DIALOGUE  # LEARNER: the service whose questions it asks
# web: the page of `taskpref ui`; zenoh: answer ids on taskpref/<robot>/<session>/replied;
# ros2: `taskpref ros2`'s answer topic (docs/robots.md)
ANSWERERS = ("virtual", "terminal", "web", "zenoh", "ros2")
MAX_TEXT = 200  # Utterance.text is at most 200 characters on the wire
SEEN_QUESTIONS = 4096  # question ids remembered, so a repeated QuestionAsked is not re-answered
RECHECK_AGE_S = 1.0  # an answer this young may still be on its way: not given again yet


@dataclass(frozen=True)
class DialogueConfig:
    """Validated once, at construction.

    answerer: "virtual" (a teacher on the ground truth of `user`, drawn from `seed`),
              "terminal" (a person types the answers), "web" (the page), "zenoh" (another
              program puts answer ids on the session's `replied` key) or "ros2" (ANSWERERS).
    teacher:  the virtual teacher: kind "expert" or "noisy", slip and don't-know rates.
    truth_demonstrations: demonstrations of `user` behind the ground truth (method §7: 200).
    speech: the robot's voice (`speech.SpeechConfig`: espeak-ng, text or none).
    seed: also seeds the choice among the feedback lines.
    session: answer this session only (the page of `taskpref ui` teaches one); None: every
             session of the robot.
    """

    robot: str
    task: Task
    answerer: str = "virtual"
    user: VirtualUser | None = None
    seed: int = 0
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    truth_demonstrations: int = 200
    speech: SpeechConfig = field(default_factory=SpeechConfig)
    session: str | None = None

    def __post_init__(self):
        check_name("robot", self.robot)
        if self.session is not None:
            check_name("session", self.session)
        if self.answerer not in ANSWERERS:
            raise ValueError(
                f"answerer must be one of {', '.join(ANSWERERS)}, got {self.answerer!r}"
            )
        if self.answerer == "virtual":
            if self.user is None:
                raise ValueError("the virtual answerer needs a virtual user")
            self.user.check(self.task)
        for name in ("slip_rate", "dont_know_rate"):
            value = getattr(self.teacher, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.truth_demonstrations < 1:
            raise ValueError(
                f"truth_demonstrations must be >= 1, got {self.truth_demonstrations}"
            )

    def describe(self) -> str:
        """One line for the log."""
        who = {"web": "a person on the page", "terminal": "a person at the terminal",
               "zenoh": f"answer ids on {input_key(self.robot, '*', 'replied')}",
               "ros2": "answer ids on a ROS 2 topic"}.get(self.answerer)
        if self.answerer == "virtual":
            t = self.teacher
            who = f"virtual {t.kind} teacher of user {self.user.name!r}, seed {self.seed}"
            if t.kind == "noisy":
                who += f", slip {t.slip_rate}, don't know {t.dont_know_rate}"
        return (f"robot {self.robot!r}, task {self.task.name!r}, answers from {who},"
                f" {self.speech.describe()}")


def _check_options(q: Question, m: QuestionAsked) -> tuple[tuple[str, str], ...]:
    options = tuple((o.answer, o.text) for o in m.options)
    ids = [a for a, _ in options]
    if not ids:
        raise ValueError("no answer options")
    if len(set(ids)) != len(ids):
        raise ValueError(f"answer options repeat: {', '.join(ids)}")
    unknown = [a for a in ids if a not in q.answers]
    if unknown:
        raise ValueError(
            f"{q.kind} accepts {', '.join(q.answers)}; options offer {', '.join(unknown)}"
        )
    return options


@dataclass
class _Open:
    """A question between QuestionAsked and the end of its turn."""

    prompt: Prompt
    expected: str | None
    answered: str | None = None
    sent: tuple[str, int, bytes] | None = None  # the AnswerGiven: key, seq, payload
    sent_s: float = 0.0  # when (monotonic)


class DialogueService:
    """The dialogue's state, driven one message at a time by one worker thread.

    bus:      where it publishes (subscriptions are the caller's: `subscriptions()`).
    answerer: VirtualTeacher or TerminalAnswerer (or any `Answerer`).
    voice:    says the lines (`voice.make_voice`); `finish()` stops it.
    """

    def __init__(self, config: DialogueConfig, bus: Bus, answerer: Answerer, voice: Voice):
        self.config = config
        self.task = config.task
        self.answerer = answerer
        self.voice = voice
        self.writer = MessageWriter(bus, publisher=SERVICE)
        self.refusals = RefusalLog(log, SERVICE)
        self.rng = np.random.default_rng(config.seed)
        self.learner_alive_key = alive_key(config.robot, LEARNER)
        self._open: dict[tuple[str, str], _Open] = {}
        self._seen: OrderedDict[tuple[str, str], None] = OrderedDict()  # asked, newest last
        self._history_before_ns: int | None = None  # the learner's clock when this started
        self._sessions_seen: set[str] = set()  # sessions with a question asked here
        self._learners = LearnerWatch(config.robot)
        self._lines = 0  # lines said, for their WAV files' names
        # history: questions and lines from before this dialogue started, not asked or said
        self.counts = {"questions": 0, "answers": 0, "feedback": 0, "expired": 0, "errors": 0,
                       "resent": 0, "history": 0}

    def subscriptions(self) -> list[str]:
        """What its role subscribes to (schemas/topology.py), of its session or all."""
        return ROLES[SERVICE].subscription_keys(self.config.robot, self.config.session or "*")

    # -- the worker's entry points ----------------------------------------------------------

    def start(self) -> None:
        """Ask the questions the learners have pending now (a dialogue started mid-question)."""
        statuses = query_json_all(self.writer.bus, rpc_key(self.config.robot, "status"),
                                  service=LEARNER)
        for status in statuses:
            for session, payload in self._pending_questions(status):
                key = channel_key(self.config.robot, session, "question")
                log.info("question pending in session %s before this dialogue started: asking"
                         " it", session)
                self.on_message(key, payload)
        clocks = [s["now_ns"] for s in statuses if isinstance(s.get("now_ns"), int)]
        if clocks:  # of several learners, the earliest clock: nothing pending is history
            self._history_before_ns = min(clocks)

    def on_message(self, key: str, payload: bytes) -> None:
        if self._learners.is_token(key):
            if self._learners.came(payload, time.monotonic()):
                self._learner_back()
            return
        try:
            _, session, channel = parse_channel_key(key)
        except ValueError as exc:
            self._report(key, None, str(exc), ErrorCode.BAD_KEY)
            return
        try:
            message = decode(channel, payload)
        except Malformed as exc:
            self._report(key, session, f"not a {channel} message: {exc}", ErrorCode.MALFORMED)
            return
        if message.session != session:
            self._report(key, session, f"message of session {message.session!r} on this key",
                         ErrorCode.SESSION_MISMATCH)
            return
        match message:
            case QuestionAsked():
                self._on_question(key, message)
            case NoQuestion(line=line) if line:
                if self._is_history(message):
                    self.counts["history"] += 1
                else:
                    self._say(session, line, "no_question")
            case QuestionExpired(question_id=qid):
                self._close(session, qid, "expired")
            case TurnEnded(question_id=qid) if qid:
                self._on_turn_end(message)
        self._send_answers()
        self._publish_said()

    def tick(self, now_s: float) -> None:
        if self._learners.due(now_s) and self._learner_back(min_age_s=RECHECK_AGE_S):
            self._learners.answered()
        self._send_answers()
        self._publish_said()

    def finish(self) -> None:
        """The end (after the worker's last message): the line being said is finished and
        published, and so is every line still waiting, unspoken."""
        self._publish(self.voice.stop())

    def refuse(self, key: str, reason: str, code: ErrorCode = ErrorCode.MALFORMED) -> None:
        """An input refused before it reached on_message (run_service: too large, ...)."""
        try:
            session = parse_channel_key(key)[1]
        except ValueError:
            session = None
        self._report(key, session, reason, code)

    def status(self, key: str, parameters: str, payload: bytes | None) -> bytes:
        """rpc/status reply: who this is and what it has done (JSON object)."""
        return json.dumps({
            "service": SERVICE,
            "robot": self.config.robot,
            "answerer": self.answerer.source,
            "open_questions": len(self._open),
            **self.counts,
            "unsaid": self.voice.unsaid,
        }).encode()

    # -- handlers ----------------------------------------------------------------------------

    def _on_question(self, key: str, m: QuestionAsked) -> None:
        ref = (m.session, m.question_id)
        if ref in self._seen:
            state = self._open.get(ref)
            if state is not None and state.sent is not None:
                # Asked again: a restarted learner, which may lack the answer.
                self._give_again_if_lacking(state)
            else:
                log.debug("question %s/%s again: ignored", *ref)
            return
        if self._is_history(m):
            self.counts["history"] += 1
            log.debug("question %s/%s was asked before this dialogue started: not again", *ref)
            return
        try:
            question = read_question(self.task, m)
            options = _check_options(question, m)
        except ValueError as exc:
            self._report(key, m.session, f"question {m.question_id!r}: {exc}",
                         ErrorCode.INVALID_QUESTION)
            return
        self._seen[ref] = None
        self._sessions_seen.add(m.session)
        while len(self._seen) > SEEN_QUESTIONS:
            self._seen.popitem(last=False)
        prompt = Prompt(m.session, m.question_id, m.text, options, question)
        self._open[ref] = _Open(prompt, m.expected)
        self.counts["questions"] += 1
        self._say(m.session, m.text, "question", m.question_id)
        self.answerer.ask(prompt)

    def _send_answers(self) -> None:
        for a in self.answerer.poll():
            self._send_answer(a)
        for e in self.answerer.errors():  # an answer id the question does not offer, ...
            self._report(e.where, e.session, e.reason, e.code)

    def _send_answer(self, a: Answer) -> None:
        state = self._open.get((a.session, a.question_id))
        if state is None or state.answered is not None:
            log.info("answer %r to %s/%s not sent: the question is closed",
                     a.answer, a.session, a.question_id)
            return
        offered = [o for o, _ in state.prompt.options]
        if a.answer not in offered:
            self._report(
                channel_key(self.config.robot, a.session, "question"), a.session,
                f"question {a.question_id!r} offers {', '.join(offered)}; the"
                f" {self.answerer.source} answer {a.answer!r} is not among them, not sent",
                ErrorCode.UNANSWERABLE,
            )
            self._close(a.session, a.question_id, "unanswerable")
            return
        state.answered = a.answer
        key = channel_key(self.config.robot, a.session, "answer")
        message = self.writer.send(key, AnswerGiven, a.session, question_id=a.question_id,
                                   answer=a.answer, source=self.answerer.source)
        state.sent = (key, message.seq, encode(message))
        state.sent_s = time.monotonic()
        self.counts["answers"] += 1
        if a.answer == DONT_KNOW:
            self._say(a.session, APOLOGY_LINE, "feedback", a.question_id)

    def _on_turn_end(self, m: TurnEnded) -> None:
        state = self._open.pop((m.session, m.question_id), None)
        if state is None:
            return
        self.answerer.withdraw(m.session, m.question_id)  # answered elsewhere (a GUI) counts
        if m.outcome == "answered":
            self._say(m.session, feedback_line(bool(m.expected), self.rng), "feedback",
                      m.question_id)
            self.counts["feedback"] += 1
        elif m.outcome == "expired":
            self.counts["expired"] += 1

    def _close(self, session: str, qid: str, why: str) -> None:
        if self._open.pop((session, qid), None) is not None:
            self.answerer.withdraw(session, qid)
            if why == "expired":
                self.counts["expired"] += 1
            log.debug("question %s/%s closed: %s", session, qid, why)

    # -- the learner's restarts ----------------------------------------------------------

    def _learner_back(self, min_age_s: float = 0.0) -> bool:
        """A learner's token came up: give it again an answer it has not taken (one sent at
        least min_age_s ago). False if a session's learner did not answer, or an answer was
        too young to judge."""
        answered, now = True, time.monotonic()
        for state in list(self._open.values()):
            if state.sent is None:
                continue
            if now - state.sent_s < min_age_s:
                answered = False
                continue
            answered = self._give_again_if_lacking(state) and answered
        return answered

    def _give_again_if_lacking(self, state: _Open) -> bool:
        """Publish the answer again if the learner has its question pending and has not
        taken the answer (rpc/session says both); if it lacks the question, it will ask it
        again, and that brings the answer back here. False if no learner answered."""
        session, qid = state.prompt.session, state.prompt.question_id
        where = self._query_json(f"{rpc_key(self.config.robot, 'session')}?session={session}")
        if where is None:
            return False
        if where.get("pending") != qid:
            return True
        taken = where.get("streams", {}).get("answer", {}).get(SERVICE) or {}
        key, seq, payload = state.sent
        if taken.get("epoch") == self.writer.epoch and int(taken.get("seq", -1)) >= seq:
            return True
        log.warning("answer to %s/%s published again: the learner has not taken it", session,
                    qid)
        self.writer.bus.publish(key, payload)
        self.counts["resent"] += 1
        return True

    def _pending_questions(self, status: dict) -> list[tuple[str, bytes]]:
        """(session, QuestionAsked payload) of every question the learner has pending
        (status: its rpc/status reply)."""
        out = []
        for entry in status.get("pending_questions", []):
            session = entry.get("session") if isinstance(entry, dict) else None
            if not isinstance(session, str) or self.config.session not in (None, session):
                continue
            where = self._query_json(f"{rpc_key(self.config.robot, 'session')}?session={session}")
            if isinstance(where, dict) and isinstance(where.get("question"), dict):
                out.append((session, json.dumps(where["question"]).encode()))
        return out

    def _is_history(self, m: QuestionAsked | NoQuestion) -> bool:
        """Stamped before this dialogue started (and, a question, not pending then)."""
        before = self._history_before_ns
        return before is not None and m.stamp_ns < before

    def _query_json(self, selector: str) -> dict | None:
        """The learner's reply to a query (None if it gave none)."""
        return query_json(self.writer.bus, selector, service=LEARNER)

    # -- output ------------------------------------------------------------------------------

    def say(self, session: str, text: str, role: str) -> None:
        """Say a line that is not about a question (a page's "what have you learned?")."""
        self._say(session, text, role)

    def _say(self, session: str, text: str, role: str, question_id: str | None = None) -> None:
        text = text if len(text) <= MAX_TEXT else text[: MAX_TEXT - 3] + "..."
        self._lines += 1
        self.voice.say(Line(session, text, role, question_id,
                            f"{session}-{self._lines:04d}-{role}"))
        self._publish_said()

    def _publish_said(self) -> None:
        self._publish(self.voice.said())

    def _publish(self, said: list[tuple[Line, bool]]) -> None:
        """Each line once said: `spoken` tells whether a sound was made (speech.py)."""
        for line, spoken in said:
            self.writer.send(
                channel_key(self.config.robot, line.session, "speech"), Utterance,
                line.session, ordered=False, text=line.text, role=line.role,
                question_id=line.question_id, spoken=spoken,
            )

    def _report(self, key: str, session: str | None, reason: str, code: ErrorCode) -> None:
        """The one place an input error is handled: one ErrorReported, one log line."""
        self.counts["errors"] += 1
        self.refusals.refused(key, reason)
        # On the session's error key only for a session asked about here: a flood of made-up
        # session names must not make a publisher (a cache and a heartbeat) per name.
        if session not in self._sessions_seen:
            session = UNKNOWN_SESSION
        self.writer.error(channel_key(self.config.robot, session, "error"), session, SERVICE,
                          key, reason, code)
