"""One session of the learner as a state machine: decoded messages in, messages out, no bus.

`LearnerSession.take(channel, message)` checks the message against its publisher's stream,
changes the session and returns what to publish, in order, as `Out` tuples (channel, message
type, fields); the service numbers, persists and publishes them (service.py), and `replay
--relearn` drives the same machine. A message that cannot be taken raises `Refused` (an
ErrorCode and a reason) before anything changed.

    action observed  ->  [QuestionExpired(new_action), TurnEnded(expired)]  ModelUpdated(action)
                         QuestionAsked | NoQuestion, TurnEnded(no_question)
    answer given     ->  ModelUpdated(answer), TurnEnded(answered)
                         | TurnEnded(dont_know) | ErrorReported(not_folded_in), TurnEnded(refused)
    demo started, session ended
                     ->  [QuestionExpired(demo_ended), TurnEnded(expired)]
    demo ended       ->  [QuestionExpired(demo_ended), TurnEnded(expired)]
                         QuestionAsked(review) | NoQuestion(review), TurnEnded(no_question)
    answer given in the question phase
                     ->  ModelUpdated(answer), TurnEnded(answered, review),
                         QuestionAsked(review) | NoQuestion(review), TurnEnded(no_question)
    action retracted ->  [QuestionExpired(retracted)]  ModelUpdated(retracted),
                         TurnEnded(retracted)
    expire(timeout)  ->  QuestionExpired(timeout), TurnEnded(expired)

Every turn (the learner's part after one action) ends with exactly one TurnEnded: a peer
never infers how a turn ended from other messages.

The question phase (docs/architecture.md, "The question phase"): after a demonstration ends
the learner asks about any of its steps (`Learner.review()`, up to the options'
review_questions), one question per turn, without an action. The turns of the phase after
demonstration d with n actions are (d, n), (d, n + 1), ...: each asks one question
(QuestionAsked, phase "review") and ends when it is answered; the phase ends with the turn
that asks nothing (NoQuestion, TurnEnded(no_question)) or whose question expires. A learner
whose options ask nothing after a demonstration still ends the phase at once, so the capture
always waits for it before the next demonstration. The core learner begins the next
demonstration when the phase ends (as `simulate` does).

Taking an action back (ActionRetracted, docs/architecture.md): before each action the
session keeps what it was (`Before`: the core learner's state, its random streams, the raw
counts, where the demonstration stood), and a retraction of that action, while its
demonstration is open, puts all of it back: the model, the questions asked and every later
turn are then those of a session that never saw the action. Its question, if still pending,
is withdrawn; an answer already folded in goes with it. One action can be taken back, the
last one; a second retraction, or one after the demonstration ended, is refused.

Streams and owners (whose each publisher's stream of the session is, and what of it was
taken): streams.py, checked before anything changes.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from taskpref.schemas.messages import (
    WORDED_POOL,
    ActionObserved,
    ActionPrediction,
    ActionRetracted,
    AnswerGiven,
    AnswerOption,
    DemoEnded,
    DemoStarted,
    ErrorCode,
    ErrorReported,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    QuestionScore,
    SessionEnded,
    TurnEnded,
    TurnOutcome,
    now_ns,
)
from taskpref.schemas.questions import question_fields, question_key
from taskpref.services.core import (
    Learner,
    LearnerState,
    PoolScores,
    QueryEvaluation,
    Question,
    Strategy,
    Summary,
    Task,
    TaskModel,
    Turn,
    Watched,
    answer_options,
    word_question,
)
from taskpref.services.core.explain import explain_lines
from taskpref.services.core.questions import DONT_KNOW

from .streams import Owner, Refused, SourceAlive, Window, check_stream

if TYPE_CHECKING:
    from .snapshot import SessionSnapshot

__all__ = ["Out", "Refused", "Pending", "Before", "Asking", "LearnerSession"]


# (channel, message type, fields): a message to number and publish. An ErrorReported's
# fields name the input channel it is about as "about"; the service makes it the key.
Out = tuple[str, type[Message], dict[str, Any]]


@dataclass
class Pending:
    question_id: str
    question: Question
    evaluation: QueryEvaluation
    demo: int
    step: int
    asked_s: float  # the service clock
    asked_ns: int  # wall clock, for the snapshot
    review: bool = False  # asked in the question phase after demonstration `demo`


@dataclass
class Before:
    """The session just before the action `step` of `demo` (`action`) was counted: what a
    retraction of it puts back."""

    demo: int
    step: int
    action: str
    state: LearnerState
    rngs: tuple[np.random.Generator, np.random.Generator | None]  # the learner's, the engine's
    counts: TaskModel | None
    where: tuple[int, int, int | None]  # the session's step, actions, counted


class Asking(NamedTuple):
    """How the session asks now: the service clock, T's threshold (None for other
    learners) and the criterion, stated in its questions."""

    now_s: float
    tau: float | None
    criterion: str


@dataclass
class LearnerSession:
    """A session: its core learner and where the demonstrations and turns stand.

    demo, step:   the demonstration and step of the last action counted (or demo started).
    demo_open:    a demonstration is going on (started or acted on, not ended).
    actions:      actions counted in demonstration `demo`.
    turn_open:    the turn after the last action has not ended yet.
    demos_ended:  demonstrations ended so far.
    finished:     the capture said the session is over (SessionEnded).
    windows:      input channel -> publisher -> Window.
    owners:       publisher -> Owner: whose its stream is, over every channel.
    closed:       question id -> how it ended (for the error an answer to it gets).
    """

    name: str
    learner: Learner
    demo: int = 0
    step: int = 0
    demo_open: bool = False
    actions: int = 0
    turn_open: bool = False
    demos_ended: int = 0
    finished: bool = False
    pending: Pending | None = None
    closed: dict[str, str] = field(default_factory=dict)
    windows: dict[str, dict[str, Window]] = field(default_factory=dict)
    owners: dict[str, Owner] = field(default_factory=dict)
    counted: int | None = None  # the demonstration of the last action counted
    # Published messages kept for queries (set by the service once they are numbered):
    last_model: ModelUpdated | None = None
    last_question: QuestionAsked | None = None
    last_turn_end: TurnEnded | None = None
    configured: bool = False  # SessionConfigured published by this process
    active_s: float = 0.0  # service clock of the last message taken
    counts: TaskModel | None = None  # observed starts and transitions, for rpc/explain
    # The service's snapshot of the session after its last change (what a message whose
    # handling failed rolls it back to).
    checkpoint: SessionSnapshot | None = None
    before: Before | None = None  # the session before the last action (a retraction's)

    @property
    def task(self) -> Task:
        return self.learner.task

    # -- input ------------------------------------------------------------------------------

    def take(self, channel: str, message: Message, now_s: float, *, tau: float | None,
             criterion: str, source: str | None = None,
             alive: SourceAlive | None = None, identity: str | None = None) -> list[Out]:
        """Take one input message; Refused (nothing changed) if it cannot be taken.

        tau: learner T's threshold, stated in questions (None for other learners).
        source: who published it (None: not known); alive: whether the source holding a
        stream is still there (asked only of a newer epoch from another source; None: it
        is taken to be); identity: the certificate that signed its epoch (secure profile).
        """
        accept = self._check_stream(channel, message, source, alive, identity)
        match message:
            case ActionObserved():
                out = self._on_action(message, Asking(now_s, tau, criterion))
            case ActionRetracted():
                out = self._on_retract(message)
            case AnswerGiven():
                out = self._on_answer(message, Asking(now_s, tau, criterion))
            case DemoStarted():
                out = self._on_demo(message, begins=True)
            case DemoEnded():
                out = self._on_demo(message, begins=False, asking=Asking(now_s, tau, criterion))
            case SessionEnded():
                out = self._on_session_end()
            case _:
                raise Refused(ErrorCode.BAD_KEY, f"the learner does not take"
                                                 f" {type(message).__name__}")
        accept()
        self.active_s = now_s
        return out

    def expire_if_due(self, now_s: float, timeout_s: float) -> list[Out]:
        """The pending question withdrawn if unanswered for timeout_s (0: never)."""
        if self.pending is None or timeout_s <= 0 or now_s - self.pending.asked_s < timeout_s:
            return []
        review = self.pending.review
        out = self._expire("timeout")
        if review:  # the phase is over: nobody is answering
            self.learner.begin_demonstration()
        return out

    # -- streams ------------------------------------------------------------------------------

    def _check_stream(self, channel: str, m: Message, source: str | None,
                      alive: SourceAlive | None, identity: str | None = None):
        """Refused if m is not the next of its publisher's stream, or not from the component
        whose stream it is; else how to accept it (streams.py)."""
        return check_stream(self.windows, self.owners, channel, m, source, alive, identity)

    # -- handlers -------------------------------------------------------------------------------

    def _on_action(self, msg: ActionObserved, asking: Asking) -> list[Out]:
        try:
            action = self.task.index(msg.action)
        except KeyError as exc:
            raise Refused(ErrorCode.UNKNOWN_ACTION, str(exc.args[0])) from None
        out: list[Out] = []
        if msg.demo != self.demo or not self.demo_open:
            # Another demonstration than the session's (its DemoStarted is late, lost, or
            # came from a publisher that does not order its keys): it starts here.
            out += self._begin(msg.demo)
        if self.pending is not None:
            out += self._expire("new_action")
        self.before = self._keep(msg)
        # One call of the core: how the model foresaw the action, the action counted (in the
        # counts too; the core's pending question dropped), the turn after it, the model then.
        watched = self.learner.watch(action, self.counts)
        self.demo, self.step, self.counted = msg.demo, msg.step, msg.demo
        self.actions += 1
        self.demo_open = True
        self.turn_open = True
        out.append(("model", ModelUpdated, self.model_fields(
            "action", watched.summary, prediction=self._prediction(watched, action))))
        out += self._question(msg, action, watched.turn, asking)
        return out

    def _keep(self, msg: ActionObserved) -> Before:
        learner = self.learner
        engine_rng = getattr(learner.engine, "rng", None)
        return Before(msg.demo, msg.step, msg.action, learner.state(),
                      (copy.deepcopy(learner.rng), copy.deepcopy(engine_rng)),
                      None if self.counts is None else self.counts.copy(),
                      (self.step, self.actions, self.counted))

    def _on_retract(self, msg: ActionRetracted) -> list[Out]:
        b = self.before
        if b is None or not self.demo_open or (b.demo, b.step, b.action) != (
                msg.demo, msg.step, msg.action):
            last = ("nothing can be taken back now (only the last action of a demonstration"
                    " going on, once)" if b is None or not self.demo_open else
                    f"the last action is {b.action!r}, step {b.step} of demonstration {b.demo}")
            raise Refused(ErrorCode.NOT_RETRACTABLE,
                          f"cannot take back {msg.action!r}, step {msg.step} of demonstration"
                          f" {msg.demo}: {last}")
        out: list[Out] = []
        withdrawn = None
        if self.pending is not None:
            withdrawn = self.pending.question_id
            self.closed[withdrawn] = "was withdrawn: its action was taken back"
            self.pending = None
            out.append(("question", QuestionExpired, dict(question_id=withdrawn,
                                                          reason="retracted")))
        learner = self.learner
        learner.restore(b.state)
        learner.rng = copy.deepcopy(b.rngs[0])
        if b.rngs[1] is not None:
            learner.engine.rng = copy.deepcopy(b.rngs[1])
        self.counts = None if b.counts is None else b.counts.copy()
        self.step, self.actions, self.counted = b.where
        self.before = None
        self.turn_open = False
        out.append(("model", ModelUpdated, self.model_fields("retracted")))
        out.append(self._turn_end(TurnOutcome.RETRACTED, demo=msg.demo, step=msg.step,
                                  question_id=withdrawn, reason=f"taken back by the {msg.by}"))
        return out

    def _on_answer(self, msg: AnswerGiven, asking: Asking) -> list[Out]:
        pending, qid = self.pending, msg.question_id
        if pending is None or pending.question_id != qid:
            now = ("no question is pending" if pending is None
                   else f"the pending question is {pending.question_id!r}")
            how = self.closed.get(qid)
            if how is None:
                raise Refused(ErrorCode.UNKNOWN_QUESTION, f"unknown question {qid!r}; {now}")
            raise Refused(ErrorCode.QUESTION_CLOSED, f"question {qid!r} {how}; {now}")
        q = pending.question
        if msg.answer not in q.answers:
            raise Refused(ErrorCode.INVALID_ANSWER,
                          f"question {qid!r} ({q.kind}) accepts {', '.join(q.answers)};"
                          f" got {msg.answer!r}")
        reply = self.learner.answer(q, msg.answer)
        self.pending = None
        self.closed[qid] = "was already answered"
        ends = dict(question_id=qid, answer=msg.answer, expected=reply.expected,
                    demo=pending.demo, step=pending.step, phase=_phase(pending.review))
        if msg.answer == DONT_KNOW:
            out = [self._turn_end(TurnOutcome.DONT_KNOW, **ends)]
        elif reply.error is not None:
            # A valid answer the engine could not fold in: the model is unchanged, and
            # losing the answer is an error worth one report.
            reason = f"answer {msg.answer!r} to {qid!r} was not folded in: {reply.error}"
            out = [("error", ErrorReported, dict(about="answer", reason=reason,
                                                 code=ErrorCode.NOT_FOLDED_IN.value)),
                   self._turn_end(TurnOutcome.REFUSED, reason=reason, **ends)]
        else:
            out = [("model", ModelUpdated, self.model_fields("answer", question_id=qid,
                                                             answer=msg.answer)),
                   self._turn_end(TurnOutcome.ANSWERED, **ends)]
        if pending.review:  # the phase's next turn
            out += self._review(pending.demo, pending.step + 1, asking, reviewing=True)
        return out

    def _on_demo(self, msg: DemoStarted | DemoEnded, *, begins: bool,
                 asking: Asking | None = None) -> list[Out]:
        if msg.demo < self.demo or (begins and self.counted == msg.demo):
            # Overtaken by an action of a later demonstration (or of this one): the chain
            # was restarted by that action, and cutting it now would cut it in the middle.
            return []
        if begins:
            return self._begin(msg.demo)
        out = self._expire("demo_ended") if self.pending is not None else []
        self.before = None
        ended = self.demo_open and msg.demo == self.demo
        if self.demo_open or msg.demo > self.demo:
            self.demos_ended += 1
        self.demo, self.demo_open = msg.demo, False
        # The question phase about the demonstration just ended (none about one this
        # session did not see); both ends restart the chain when it is over: an interrupted
        # demonstration must not be continued by the next one's first action (a start,
        # counted in pi).
        step = self.actions if ended else msg.actions  # the turn after its last action
        return out + self._review(msg.demo, step, asking, reviewing=ended)

    def _on_session_end(self) -> list[Out]:
        out = self._expire("demo_ended") if self.pending is not None else []
        self.learner.begin_demonstration()
        self.before = None
        self.demo_open = False
        self.finished = True
        return out

    def _begin(self, demo: int) -> list[Out]:
        out = self._expire("demo_ended") if self.pending is not None else []
        self.learner.begin_demonstration()
        self.before = None
        self.demo, self.step, self.actions, self.demo_open = demo, 0, 0, True
        self.finished = False  # a session resumed with more demonstrations
        return out

    def _review(self, demo: int, step: int, asking: Asking, *, reviewing: bool) -> list[Out]:
        """The turn (demo, step) of the question phase after demonstration `demo`: its
        question, or (none, or not `reviewing`) the end of the phase."""
        learner = self.learner
        enough = learner.reviewed >= learner.options.review_questions
        turn = learner.review() if reviewing else Turn(question=None)
        if turn.question is None:
            learner.begin_demonstration()
            return self._nothing_asked(turn, demo, step, asking, "enough" if enough or not
                                       reviewing else "empty_pool", review=True)
        self.turn_open = True
        return [self._ask(turn, demo, step, asking, review=True)]

    # -- outgoing ---------------------------------------------------------------------------

    def _question(self, msg: ActionObserved, action: int, turn: Turn,
                  asking: Asking) -> list[Out]:
        if turn.question is None:
            return self._nothing_asked(turn, msg.demo, msg.step, asking,
                                       "end" if self.task.is_end(action) else "empty_pool")
        return [self._ask(turn, msg.demo, msg.step, asking)]

    def _nothing_asked(self, turn: Turn, demo: int, step: int, asking: Asking, otherwise: str,
                       *, review: bool = False) -> list[Out]:
        """NoQuestion and the end of the turn (demo, step): passive, threshold (the best
        score was not worth asking), else `otherwise`; the reason why the pool was empty."""
        if otherwise == "end":
            reason = otherwise
        elif self.learner.strategy is Strategy.PASSIVE:
            reason = "passive"
        elif turn.best_score is not None:
            reason = "threshold"
        else:
            reason = otherwise
        phase = _phase(review)
        return [("question", NoQuestion, dict(
            demo=demo, step=step, reason=reason, phase=phase,
            line=turn.line if reason == "threshold" else None,
            best_score=_finite(turn.best_score), tau=asking.tau, pool=self.pool(turn.scores),
        )), self._turn_end(TurnOutcome.NO_QUESTION, demo=demo, step=step, phase=phase)]

    def _ask(self, turn: Turn, demo: int, step: int, asking: Asking, *,
             review: bool = False) -> Out:
        """The turn's question, pending from now on."""
        task = self.task
        q, evaluation = turn.question, turn.evaluation
        qid = asked = f"q{self.learner.questions_asked}"
        again = 1
        while qid in self.closed:  # a number a retraction gave back: the id stays unique
            again += 1
            qid = f"{asked}-{again}"
        self.pending = Pending(qid, q, evaluation, demo, step, asking.now_s, now_ns(),
                               review)
        probabilities = {a: _probability(p) for a, p in
                         zip(evaluation.answers, evaluation.probability, strict=True)}
        return ("question", QuestionAsked, dict(
            question_id=qid,
            demo=demo,
            step=step,
            text=word_question(task, q),
            options=[AnswerOption(answer=a, text=t) for a, t in answer_options(task, q)],
            **question_fields(task, q),
            expected=evaluation.answers[int(np.argmax(evaluation.probability))],
            probabilities=probabilities,
            score=_finite(turn.score),
            tau=asking.tau,
            criterion=asking.criterion,
            pool=self.pool(turn.scores),
            phase=_phase(review),
        ))

    def pool(self, scores: PoolScores | None) -> list[QuestionScore]:
        """The pool's finite scores, the WORDED_POOL best (lowest) of them worded."""
        if scores is None:
            return []
        task = self.task
        scored = [(q, float(x)) for q, x in zip(scores.questions, scores.scores, strict=True)
                  if math.isfinite(x)]
        best = sorted(range(len(scored)), key=lambda n: scored[n][1])[:WORDED_POOL]
        return [QuestionScore(question_id=question_key(task, q), kind=str(q.kind), score=x,
                              text=word_question(task, q) if n in best else None)
                for n, (q, x) in enumerate(scored)]

    def model_fields(self, cause: str, summary: Summary | None = None, **extra) -> dict[str, Any]:
        """A ModelUpdated's fields; summary: the core's of the model now (asked if None)."""
        m, ids = self.learner.model, self.task.ids
        if summary is None:
            summary = self.learner.summary()
        h_start, h_rows = summary.start_entropy, summary.row_entropy
        return dict(
            cause=cause,
            demo=self.demo,
            step=self.step,
            actions=list(ids),
            start_alpha=m.start.tolist(),
            transition_alpha=m.transitions.tolist(),
            start_mean=np.clip(m.start_mean, 0.0, 1.0).tolist(),
            transition_mean=np.clip(m.transition_mean, 0.0, 1.0).tolist(),
            start_entropy=float(h_start),
            row_entropy=h_rows.tolist(),
            total_entropy=float(h_start + h_rows.sum()),
            questions_asked=self.learner.questions_asked,
            predicted_next=ids[summary.predicted_next],
            predicted_probability=_probability(summary.predicted_probability),
            explanation=explain_lines(self.task, m, self.counts),
            **extra,
        )

    def _prediction(self, watched: Watched, action: int) -> ActionPrediction:
        """How the model before `action` foresaw it."""
        ids, previous, p = self.task.ids, watched.previous, watched.prediction
        return ActionPrediction(
            previous=None if previous is None else ids[previous],
            observed=ids[action],
            predicted=ids[p.predicted],
            predicted_probability=_probability(p.predicted_probability),
            observed_probability=_probability(p.observed_probability), hit=p.hit,
            log_loss=max(p.log_loss, 0.0))

    def _expire(self, reason: str) -> list[Out]:
        """Withdraw the pending question: QuestionExpired, then the end of its turn."""
        p = self.pending
        self.pending = None
        self.closed[p.question_id] = f"has expired ({reason})"
        return [("question", QuestionExpired, dict(question_id=p.question_id, reason=reason)),
                self._turn_end(TurnOutcome.EXPIRED, question_id=p.question_id, reason=reason,
                               demo=p.demo, step=p.step, phase=_phase(p.review))]

    def _turn_end(self, outcome: TurnOutcome, *, demo: int | None = None,
                  step: int | None = None, **fields) -> Out:
        self.turn_open = False
        return ("question", TurnEnded, dict(
            demo=self.demo if demo is None else demo, step=self.step if step is None else step,
            outcome=outcome.value, **fields))

    # -- where the session stands (rpc/session) ----------------------------------------------

    def describe(self) -> dict[str, Any]:
        """Where the session stands, as JSON values: what a restarted peer needs."""
        return {
            "session": self.name,
            "demo": self.demo,
            "step": self.step,
            "demo_open": self.demo_open,
            "actions": self.actions,
            "demos_ended": self.demos_ended,
            "finished": self.finished,
            "turn_open": self.turn_open,
            "pending": None if self.pending is None else self.pending.question_id,
            # the turn of the question phase going on (its step), or None
            "review": (self.pending.step if self.pending is not None and self.pending.review
                       else None),
            "questions_asked": self.learner.questions_asked,
            "streams": {channel: {publisher: {"epoch": w.epoch, "seq": w.last}
                                  for publisher, w in streams.items()}
                        for channel, streams in self.windows.items()},
        }


def _phase(review: bool) -> str:
    return "review" if review else "watching"


def _probability(p: float) -> float:
    return float(min(1.0, max(0.0, p)))


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)
