"""The columns of `taskpref export`'s tables, each with what it means, its unit and when its
cell is empty: the one place the writer's headers and the codebook beside them come from.

    turns.csv      TURNS, one row per recorded action and the learner's turn after it
    sessions.csv   SESSIONS, one row per session
    codebook.csv   table, column, meaning, unit, empty_when: a row per column of both

The model's entropy (`entropy_after_action`, `entropy_after_turn`, `final_entropy`) is the
sum of the differential entropies of the Dirichlet posteriors of pi and of every row of T, in
nats: it falls as the model grows sure and has no floor at 0 (a Dirichlet concentrated on a
small region of the simplex has a negative differential entropy), so only its changes and
comparisons within one task mean something (docs/studies.md, "Export to tables").
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from taskpref.tools.report.output import write_atomically

__all__ = ["Column", "TURNS", "SESSIONS", "TURN_COLUMNS", "SESSION_COLUMNS", "CODEBOOK_COLUMNS",
           "ENTROPY", "write_codebook"]


@dataclass(frozen=True)
class Column:
    name: str
    meaning: str
    unit: str = ""  # "" when the value has none (a name, a text, a count)
    empty: str = "never"  # when the cell is empty


NOT_STUDY = "the session is not a study's (no SessionMeta recorded)"
NO_PREDICTION = "the recording holds no prediction of the action (made before predictions)"
NO_QUESTION = "no question was asked in the turn"
NO_KL = ("no virtual person to measure against (a real person taught, or the recording"
         " lacks the user or the task file)")
ENTROPY = ("the model's total entropy: the sum of the differential entropies of the Dirichlet"
           " posteriors of pi and of every row of T; lower is surer; it has no floor at 0 and"
           " turns negative as the model grows sure (a concentrated Dirichlet's differential"
           " entropy is negative), so only changes and comparisons within one task mean"
           " something")

_IDENTITY = (
    Column("study", "the study's name (taskpref study)", empty=NOT_STUDY),
    Column("participant", "the participant's id", empty=NOT_STUDY),
    Column("condition", "the condition's id", empty=NOT_STUDY),
    Column("position", "the condition's place in the participant's order, counted from 1 as"
           " `taskpref study status` shows it", "position (1 = first)", NOT_STUDY),
)
_SESSION_NAME = (
    Column("robot", "the robot's name (the key's second chunk)"),
    Column("session", "the session's name"),
)

TURNS = (
    *_IDENTITY, *_SESSION_NAME,
    Column("demo", "the demonstration's index, counted from 0 as in the recorded messages",
           "index (0 = first)"),
    Column("step", "the action's index in its demonstration, counted from 0; an action taken"
           " back and the one given after it have the same step; in the question phase the"
           " turn's, numbered on from the demonstration's actions", "index (0 = first)"),
    Column("phase", "watching: an action and the learner's turn after it; review: a question"
           " the learner asked after the demonstration ended (the question phase,"
           " docs/architecture.md), with no action"),
    Column("action", "the action's id as recorded (ActionObserved.action)",
           empty="a question of the phase after the demonstration"),
    Column("time_s", "when the action (in the question phase, the question) was recorded,"
           " after the session's first recorded message (the recorder's clock)", "s"),
    Column("previous", "the action before it in the demonstration, which the prediction was"
           " made from", empty="the action starts its demonstration (the prediction is pi's),"
           " or " + NO_PREDICTION),
    Column("predicted", "the action the model before this one found most likely; on a tie the"
           " first of the tied ones in the task's order (predicted_ties says how many tied)",
           empty=NO_PREDICTION),
    Column("predicted_ties", "how many other actions the model before this one found exactly as"
           " likely as `predicted`: 0 = no tie (at a session's first action, under a uniform"
           " prior, every other action ties)", "actions",
           "as `predicted`, or the model before the action is not in the recording"),
    Column("predicted_probability", "the posterior-mean probability the model before gave to"
           " `predicted`", "probability (0-1)", NO_PREDICTION),
    Column("observed_probability", "the posterior-mean probability the model before gave to"
           " the action observed", "probability (0-1)", NO_PREDICTION),
    Column("hit", "True when `predicted` is the observed action and no other action was as"
           " likely (a tie is never a hit)", "True/False", NO_PREDICTION),
    Column("log_loss", "-ln(observed_probability)", "nats", NO_PREDICTION),
    Column("outcome", "how the learner's turn after the action ended (its first TurnEnded):"
           " answered, dont_know, expired, refused, no_question or retracted (taken back"
           " before the turn ended); an action taken back after its turn keeps its turn's"
           " outcome and has `retracted` True",
           empty="the turn's end is not in the recording (the session stopped mid-turn, or a"
           " recording made before turns ended explicitly)"),
    Column("question_id", "the id of the question asked in the turn", empty=NO_QUESTION),
    Column("question_kind", "the question's kind: PFQ, FFQ, PDQ, FDQ, SFQ or SDQ"
           " (docs/method.md)", empty=NO_QUESTION),
    Column("question_text", "the question in the robot's words", empty=NO_QUESTION),
    Column("question_score", "the asked question's score under the learner's criterion, or,"
           " with no question, the best score the learner did not find worth asking (lower"
           " is better)", "nats (criterion entropy: expected entropy change; mutual"
           " information: -I)", "no question and no score published (learner P, end action)"),
    Column("tau", "learner T's threshold on the score, as that turn used it",
           "as question_score", "the learner is not T, or nothing was scored"),
    Column("no_question_reason", "why nothing was asked: passive, threshold, end or"
           " empty_pool", empty="a question was asked (or the turn's end is not recorded)"),
    Column("answer", "the answer the learner took (an option's key, or dont_know)",
           empty="no question, or no answer taken (expired, or the session stopped)"),
    Column("answer_text", "the taken answer's button text", empty="as `answer`"),
    Column("answer_expected", "True when the answer taken was the one the learner found most"
           " likely", "True/False", "as `answer`"),
    Column("answers_given", "how many answers were recorded for the question (a late one is"
           " counted, not taken)", "answers"),
    Column("response_time_s", "from the question to the answer taken (the recorder's clock)",
           "s", "as `answer`"),
    Column("questions_asked", "the questions the learner had asked in the session by the end"
           " of the turn", "questions", "no model after the action is in the recording"),
    Column("entropy_after_action", ENTROPY + "; after the action was counted", "nats",
           "no model after the action is in the recording"),
    Column("entropy_after_turn", ENTROPY + "; after the turn (the answer folded in)", "nats",
           "no model after the action is in the recording"),
    Column("kl_after_action", "KL(truth || model) on posterior means after the action, the"
           " truth the virtual person's (its teacher answers from it)", "nats", NO_KL),
    Column("kl_after_turn", "KL(truth || model) after the turn", "nats", NO_KL),
    Column("retracted", "True when the action was taken back afterwards (ActionRetracted):"
           " the learner's model is the one that never saw it, and the next row with the"
           " same demo and step is the action given in its place", "True/False"),
    Column("retracted_by", "who took it back: person (the page) or experimenter (taskpref"
           " undo)", empty="the action was not taken back"),
)

SESSIONS = (
    *_IDENTITY,
    Column("order", "the participant's condition order, space-separated", empty=NOT_STUDY),
    *_SESSION_NAME,
    Column("consent", "whether the participant's consent was recorded", "True/False",
           NOT_STUDY),
    Column("notes", "the experimenter's notes for the session", empty=NOT_STUDY + ", or none"),
    Column("virtual", "True when a virtual person taught", "True/False", NOT_STUDY),
    Column("user", "the virtual person's name", empty="a real person taught, or " + NOT_STUDY),
    Column("user_seed", "the virtual person's seed", empty="as `user`"),
    Column("strategy", "the learner's strategy: P, A, R or T",
           empty="no SessionConfigured and no SessionMeta recorded"),
    Column("tau", "learner T's threshold", "as question_score", "the learner is not T"),
    Column("alternate", "whether the learner alternated frequency and disambiguation"
           " questions", "True/False", "no SessionConfigured and no SessionMeta recorded"),
    Column("criterion", "the learner's question score: entropy or mutual_information",
           empty="no SessionConfigured recorded"),
    Column("engine", "the learner's engine: exact or montecarlo",
           empty="no SessionConfigured recorded"),
    Column("learner_seed", "the learner's seed", empty="no SessionConfigured recorded"),
    Column("task", "the task's name", empty="no SessionConfigured and no SessionMeta recorded"),
    Column("demos", "demonstrations ended (DemoEnded)", "demonstrations"),
    Column("complete", "True when the session's end (SessionEnded) is recorded", "True/False"),
    Column("turns", "rows of turns.csv for the session (taken-back actions and the question"
           " phases' questions included)",
           "turns"),
    Column("questions", "questions asked (QuestionAsked)", "questions"),
    Column("answers", "answers recorded (AnswerGiven), late ones included", "answers"),
    *(Column(outcome, f"turns that ended {outcome} (TurnEnded.outcome)", "turns")
      for outcome in ("answered", "dont_know", "expired", "refused", "no_question",
                      "retracted")),
    Column("hit_rate", "the share of hits among the predicted actions not taken back",
           "share (0-1)", "no prediction recorded"),
    Column("mean_log_loss", "the mean log_loss of those actions", "nats",
           "no prediction recorded"),
    Column("final_entropy", ENTROPY + "; the last model's", "nats", "no model recorded"),
    Column("final_kl", "KL(truth || model) of the last model", "nats", NO_KL),
    Column("lost_messages", "messages lost in transport (RecordingGap)", "messages"),
    Column("started_ns", "when the session's first message was recorded (the recorder's"
           " clock, Unix time)", "ns since 1970-01-01 UTC", "no message recorded"),
    Column("started_utc", "started_ns as an ISO 8601 date and time in UTC", "ISO 8601",
           "no message recorded"),
    Column("duration_s", "from the session's first recorded message to its last", "s",
           "no message recorded"),
    Column("recordings", "the files the session was read from, space-separated"),
)

TURN_COLUMNS = tuple(c.name for c in TURNS)
SESSION_COLUMNS = tuple(c.name for c in SESSIONS)
CODEBOOK_COLUMNS = ("table", "column", "meaning", "unit", "empty_when")


def write_codebook(path: Path) -> Path:
    """codebook.csv: a row per column of turns.csv, then of sessions.csv, in their order."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(CODEBOOK_COLUMNS)
    for table, columns in (("turns.csv", TURNS), ("sessions.csv", SESSIONS)):
        for c in columns:
            writer.writerow((table, c.name, c.meaning, c.unit, c.empty))
    data = text.getvalue().encode()
    return write_atomically(path, lambda f: f.write(data))
