"""Export recordings as two tables: one CSV row per turn, one per session; or as rosbag2
bags for ROS tools.

    taskpref export out/studies/paper/recordings/*.mcap --out out/studies/paper/tables
    # -> turns.csv (one row per recorded action and the learner's turn after it)
    #    sessions.csv (one row per session)
    #    codebook.csv (every column of both: meaning, unit, when empty; columns.py)
    taskpref export out/recordings/*.mcap --rosbag2 bags/   # bags/<session>/ (rosbag2.py)

Both are plain CSV with a header (`pandas.read_csv` reads them as they are): an empty cell
is a value that does not apply (no question in that turn, no virtual person to measure the
KL divergence against); the codebook beside them says, per column, what it means, its unit
and when it is empty (tools/recordings/columns.py, the one place of the columns). A session
of a study (`taskpref study`) carries its participant and condition in its `SessionMeta`
(`taskpref/<robot>/<session>/meta`); other sessions have those columns empty. A session
recorded in several files (a recorder restarted, a study condition taken up again) is one
session: a message in two files counts once.

Per turn: the action and how the model before it foresaw it (ModelUpdated.prediction:
predicted, hit, log-loss); the question (text, kind, score, tau) or why there was none; the
answer taken, its button text, whether the learner expected it, and how many answers were
given (one that came too late is counted, not taken); the response time (question to
answer, on the recorder's clock); the model's total entropy after the action and after
the turn; with a virtual person, KL(truth || model) after each (the truth is the one its
virtual teacher answers from, rebuilt from the person and seed in the SessionMeta).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import sys
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import msgspec
from taskpref.schemas import keys
from taskpref.schemas.messages import (
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    DemoEnded,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    RecordingGap,
    SessionConfigured,
    SessionEnded,
    SessionMeta,
    TurnEnded,
)
from taskpref.tools.recordings.columns import SESSION_COLUMNS, TURN_COLUMNS, write_codebook
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.report.output import write_atomically

__all__ = ["TURN_COLUMNS", "SESSION_COLUMNS", "SessionRecord", "collect", "tables",
           "write_tables", "add_arguments", "run"]

@dataclass
class SessionRecord:
    """One session's recorded messages, decoded, each once, in the recorder's order."""

    robot: str
    session: str
    messages: list[tuple[int, str, Message]] = field(default_factory=list)  # log time, channel
    files: list[str] = field(default_factory=list)
    undecodable: int = 0
    problems: list[str] = field(default_factory=list)  # what could not be computed, and why

    def of(self, *types: type) -> list[tuple[int, Any]]:
        return [(t, m) for t, _, m in self.messages if isinstance(m, types)]


def write_bags(directory: Path, sessions: dict[tuple[str, str], SessionRecord]) -> None:
    """A rosbag2 per session (tools/recordings/rosbag2.py), each session's name its directory's."""
    from taskpref.tools.recordings.rosbag2 import ros_items, write_bag

    names = Counter(session for _, session in sessions)
    twice = sorted(n for n, count in names.items() if count > 1)
    if twice:
        raise ValueError(f"--rosbag2: sessions of several robots have the name(s)"
                         f" {', '.join(twice)}: export each robot's recordings apart")
    for (_, session), record in sorted(sessions.items()):
        items = ros_items(record.messages)
        bag = write_bag(directory, session, items)
        print(f"export: {bag}: {len(items)} messages (rosbag2, MCAP storage)")


def collect(paths: Iterable[str | Path]) -> dict[tuple[str, str], SessionRecord]:
    """Every session of the recordings, by (robot, session); RecordingError for a file that
    is not a usable recording (the message names it)."""
    sessions: dict[tuple[str, str], SessionRecord] = {}
    seen: set[tuple[str, int, bytes]] = set()
    for path in paths:
        with open_recording(path) as recording:
            for m in recording.messages():
                record = sessions.setdefault((m.robot, m.session),
                                             SessionRecord(m.robot, m.session))
                if str(path) not in record.files:
                    record.files.append(str(path))
                if (m.key, m.sequence, m.payload) in seen:
                    continue
                seen.add((m.key, m.sequence, m.payload))
                try:
                    message = keys.decoder_for(m.channel).decode(m.payload)
                except (msgspec.DecodeError, msgspec.ValidationError):
                    record.undecodable += 1  # the recorder refuses these: an edited file
                    continue
                record.messages.append((m.log_time_ns, m.channel, message))
    for record in sessions.values():
        record.messages.sort(key=lambda item: item[0])  # files may come in any order
    return sessions


def tables(sessions: dict[tuple[str, str], SessionRecord]
           ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(turn rows, session rows), sessions sorted by study, participant, position, name."""
    turns, rows = [], []
    for record in sorted(sessions.values(), key=_session_order):
        session_turns, row = _session_tables(record)
        turns += session_turns
        rows.append(row)
    return turns, rows


def _session_order(record: SessionRecord) -> tuple:
    meta = _first(record, SessionMeta)
    if meta is None:
        return ("", "", 0, record.robot, record.session)
    return (meta.study, meta.participant, meta.position, record.robot, record.session)


def _first(record: SessionRecord, typ: type) -> Any:
    found = record.of(typ)
    return found[0][1] if found else None


# -- one session ---------------------------------------------------------------------------


def _session_tables(record: SessionRecord) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    from taskpref.schemas.files import FileFormatError

    meta: SessionMeta | None = _first(record, SessionMeta)
    configured: SessionConfigured | None = _first(record, SessionConfigured)
    try:
        kl = _KL.of(meta, configured)
    except FileFormatError as exc:  # a recording edited by hand: the rest is still there
        record.problems.append(f"session {record.session}: no KL: {exc}")
        kl = _KL()
    t0 = record.messages[0][0] if record.messages else 0
    by_turn = _Turns(record)
    actions = by_turn(record.of(ActionObserved))
    retracted = by_turn(record.of(ActionRetracted))
    models = [(t, m) for t, m in record.of(ModelUpdated) if m.cause != "restore"]
    after_action = by_turn([(t, m) for t, m in models if m.cause == "action"])
    after_answer = {m.question_id: m for _, m in models if m.cause == "answer"}
    questions = {m.question_id: (t, m) for t, m in reversed(record.of(QuestionAsked))}
    asked_in = by_turn(record.of(QuestionAsked), last=True)
    none_in = by_turn(record.of(NoQuestion))
    ended = by_turn(record.of(TurnEnded))
    answers: dict[str, list[tuple[int, AnswerGiven]]] = {}
    for t, a in record.of(AnswerGiven):
        answers.setdefault(a.question_id, []).append((t, a))
    common = _identity(meta, record)
    before = _ModelBefore(record, configured)
    # The question phases' turns that asked (their steps follow their demonstration's actions)
    phase = {by_turn.key(t, m): (t, m) for t, m in record.of(QuestionAsked)
             if m.phase == "review"}
    turns = []
    for turn in sorted(set(actions) | set(phase)):
        t_action, action = actions.get(turn, phase.get(turn))
        if isinstance(action, QuestionAsked):
            action = None  # a turn of the question phase: no action
        end: TurnEnded | None = ended.get(turn, (0, None))[1]
        qid = end.question_id if end is not None and end.question_id else None
        if qid is None and turn in asked_in:
            qid = asked_in[turn][1].question_id
        t_question, question = questions.get(qid, (None, None)) if qid else (None, None)
        answer, t_answer = _answer_taken(end, answers.get(qid, []) if qid else [])
        model = after_action.get(turn, (0, None))[1]
        final = after_answer.get(qid) if qid else None
        final = final or model
        prediction = model.prediction if model is not None else None
        no_question = none_in.get(turn, (0, None))[1]
        retraction = retracted.get(turn, (0, None))[1]
        turns.append({
            **common,
            "demo": turn[0], "step": turn[1], "phase": "watching" if action else "review",
            "action": action.action if action else None,
            "time_s": (t_action - t0) / 1e9,
            "previous": prediction.previous if prediction else None,
            "predicted": prediction.predicted if prediction else None,
            "predicted_ties": before.ties(t_action, prediction) if prediction else None,
            "predicted_probability": prediction.predicted_probability if prediction else None,
            "observed_probability": prediction.observed_probability if prediction else None,
            "hit": prediction.hit if prediction else None,
            "log_loss": prediction.log_loss if prediction else None,
            "outcome": end.outcome if end is not None else None,
            "question_id": qid,
            "question_kind": question.kind if question else None,
            "question_text": question.text if question else None,
            "question_score": question.score if question else (
                no_question.best_score if no_question else None),
            "tau": question.tau if question else (no_question.tau if no_question else None),
            "no_question_reason": no_question.reason if no_question else None,
            "answer": answer,
            "answer_text": _option_text(question, answer),
            "answer_expected": end.expected if end is not None else None,
            "answers_given": len(answers.get(qid, [])) if qid else 0,
            "response_time_s": (t_answer - t_question) / 1e9
            if t_answer is not None and t_question is not None else None,
            "questions_asked": final.questions_asked if final else None,
            "entropy_after_action": model.total_entropy if model else None,
            "entropy_after_turn": final.total_entropy if final else None,
            "kl_after_action": kl(model),
            "kl_after_turn": kl(final),
            "retracted": retraction is not None,
            "retracted_by": retraction.by if retraction is not None else None,
        })
    outcomes = [e.outcome for _, e in record.of(TurnEnded)]
    predictions = [r for r in turns if r["hit"] is not None and not r["retracted"]]
    last = models[-1][1] if models else None
    config = configured.config if configured is not None else {}
    strategy = config.get("strategy", meta.strategy if meta else None)
    row = {
        **common,
        "order": " ".join(meta.condition_order) if meta else None,
        "consent": meta.consent if meta else None,
        "notes": meta.notes if meta else None,
        "virtual": meta.virtual if meta else None,
        "user": meta.user if meta else None,
        "user_seed": meta.seed if meta else None,
        "strategy": strategy,
        "tau": config.get("tau", meta.tau if meta else None) if strategy == "T" else None,
        "alternate": config.get("alternate_families", meta.alternate if meta else None),
        "criterion": config.get("criterion"),
        "engine": config.get("engine"),
        "learner_seed": config.get("seed"),
        "task": configured.task if configured else (meta.task if meta else None),
        "demos": len(record.of(DemoEnded)),
        "complete": bool(record.of(SessionEnded)),
        "turns": len(turns),
        "questions": len(record.of(QuestionAsked)),
        "answers": len(record.of(AnswerGiven)),
        **{o: outcomes.count(o) for o in ("answered", "dont_know", "expired", "refused",
                                          "no_question", "retracted")},
        "hit_rate": _mean([float(r["hit"]) for r in predictions]),
        "mean_log_loss": _mean([r["log_loss"] for r in predictions]),
        "final_entropy": last.total_entropy if last else None,
        "final_kl": kl(last),
        "lost_messages": sum(g.missed for _, g in record.of(RecordingGap)),
        "started_ns": t0 if record.messages else None,
        "started_utc": _utc(t0) if record.messages else None,
        "duration_s": (record.messages[-1][0] - t0) / 1e9 if record.messages else None,
        "recordings": " ".join(record.files),
    }
    return turns, row


def _identity(meta: SessionMeta | None, record: SessionRecord) -> dict[str, Any]:
    return {"study": meta.study if meta else None,
            "participant": meta.participant if meta else None,
            "condition": meta.condition if meta else None,
            "position": meta.position + 1 if meta else None,  # from 1, as `study status`
            "robot": record.robot, "session": record.session}


class _Turns:
    """A session's turns: one per recorded action. An action taken back (ActionRetracted)
    and the one given at its step after it are two turns of the same (demo, step): a
    message of that step belongs to the last action of it recorded before the message."""

    def __init__(self, record: SessionRecord):
        self._actions: dict[tuple[int, int], list[int]] = {}  # log times of the actions
        for t, m in record.of(ActionObserved):
            self._actions.setdefault((m.demo, m.step), []).append(t)

    def key(self, t: int, m: Any) -> tuple[int, int, int]:
        times = self._actions.get((m.demo, m.step), [])
        before = sum(1 for x in times if x <= t)
        return (m.demo, m.step, max(before - 1, 0))

    def __call__(self, items: list[tuple[int, Any]], *, last: bool = False
                 ) -> dict[tuple[int, int, int], Any]:
        """(log time, message) by the message's turn: the first one (or the last)."""
        out: dict[tuple[int, int, int], Any] = {}
        for t, m in items:
            turn = self.key(t, m)
            if last or turn not in out:
                out[turn] = (t, m)
        return out


class _ModelBefore:
    """The model a session's learner held before an action: the last model recorded before
    it, or, before the first one, the task's prior (from the task file SessionConfigured
    carries)."""

    def __init__(self, record: SessionRecord, configured: SessionConfigured | None):
        self._models = [(t, m) for t, m in record.of(ModelUpdated)]
        self._prior = None
        if configured is not None and configured.task_toml is not None:
            from taskpref.schemas.files import FileFormatError, parse_task

            try:
                task = parse_task(configured.task_toml, path=f"<task of {record.session}>")
            except FileFormatError:  # said by _KL.of for the same file
                return
            self._prior = (list(task.ids), task.start_prior, task.transition_prior)

    def ties(self, t_action: int, prediction) -> int | None:
        """How many other actions that model found exactly as likely as the predicted one
        (services/core/prediction.py scores on the same posterior means)."""
        import numpy as np
        from taskpref.services.core import dirichlet

        earlier = [m for t, m in self._models if t < t_action]
        if earlier:
            m = earlier[-1]
            actions, start, transitions = m.actions, m.start_alpha, m.transition_alpha
        elif self._prior is not None:
            actions, start, transitions = self._prior
        else:
            return None
        if prediction.predicted not in actions or (
                prediction.previous is not None and prediction.previous not in actions):
            return None
        row = start if prediction.previous is None else \
            transitions[actions.index(prediction.previous)]
        p = dirichlet.mean(np.asarray(row, float))
        return int(np.count_nonzero(p == p[actions.index(prediction.predicted)])) - 1


def _utc(ns: int) -> str:
    """An ISO 8601 time in UTC, to the microsecond."""
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="microseconds")


def _answer_taken(end: TurnEnded | None, given: list[tuple[int, AnswerGiven]]
                  ) -> tuple[str | None, int | None]:
    """The answer the learner took (its TurnEnded says which) and when it was recorded; a
    turn without a TurnEnded (a recording made before turns ended explicitly) takes the
    first answer given."""
    if end is not None and end.answer is not None:
        times = [t for t, a in given if a.answer == end.answer]
        return end.answer, times[0] if times else None
    if end is None and given:
        return given[0][1].answer, given[0][0]
    return None, None


def _option_text(question: QuestionAsked | None, answer: str | None) -> str | None:
    if question is None or answer is None:
        return None
    if answer == "dont_know":
        return "I don't know"
    return next((o.text for o in question.options if o.answer == answer), None)


def _mean(values: list[float]) -> float | None:
    import numpy as np

    return float(np.mean(values)) if values else None


class _KL:
    """KL(truth || model) on posterior means, the truth being the virtual person's (as its
    virtual teacher and the dashboard build it); None without a virtual person."""

    def __init__(self, truth=None, actions: list[str] | None = None):
        self.truth = truth
        self.actions = actions or []

    @classmethod
    def of(cls, meta: SessionMeta | None, configured: SessionConfigured | None) -> _KL:
        if meta is None or meta.user_toml is None or configured is None or \
                configured.task_toml is None:
            return cls()
        from taskpref.schemas.files import parse_task, parse_user
        from taskpref.services.sim.experiment import virtual_truth

        task = parse_task(configured.task_toml, path=f"<task of session {meta.session}>")
        user = parse_user(meta.user_toml, task, path=f"<user of session {meta.session}>")
        return cls(virtual_truth(task, user, meta.seed or 0), list(task.ids))

    def __call__(self, m: ModelUpdated | None) -> float | None:
        if self.truth is None or m is None or sorted(m.actions) != sorted(self.actions):
            return None
        import numpy as np
        from taskpref.services.core import TaskModel

        order = [m.actions.index(a) for a in self.actions]
        start = np.asarray(m.start_alpha)[order]
        transitions = np.asarray(m.transition_alpha)[np.ix_(order, order)]
        return TaskModel(start, transitions).kl_from(self.truth)


# -- files ---------------------------------------------------------------------------------


def write_tables(out: Path, turns: list[dict[str, Any]], sessions: list[dict[str, Any]]
                 ) -> tuple[Path, Path, Path]:
    """turns.csv, sessions.csv and their codebook.csv in `out`, each written atomically."""
    return (_write_csv(out / "turns.csv", TURN_COLUMNS, turns),
            _write_csv(out / "sessions.csv", SESSION_COLUMNS, sessions),
            write_codebook(out / "codebook.csv"))


def _write_csv(path: Path, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> Path:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: _cell(row.get(c)) for c in columns})
    data = text.getvalue().encode()
    return write_atomically(path, lambda f: f.write(data))


def _cell(value: Any) -> Any:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, float):
        return repr(value)  # every digit: the tables say what the recording says
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", type=Path, metavar="RECORDING.mcap",
                        help="recordings of the recorder (taskpref record, up, demo, study)")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="where turns.csv, sessions.csv and codebook.csv go (created)")
    parser.add_argument("--rosbag2", type=Path, metavar="DIR",
                        help="a rosbag2 per session in DIR/<session>/ (MCAP storage,"
                             " std_msgs/String on the topics of `taskpref ros2`: actions, the"
                             " robot's lines, questions, answers)")
    parser.add_argument("--plot", action="store_true",
                        help="also DIR/study.png: KL (or entropy) per demonstration, questions"
                             " and log-loss per session, by condition")


def run(args: argparse.Namespace) -> int:
    if args.out is None and args.rosbag2 is None:
        raise ValueError("give --out DIR (the tables), --rosbag2 DIR (the bags), or both")
    sessions = collect(args.recordings)
    if args.rosbag2 is not None:
        write_bags(args.rosbag2, sessions)
    if args.out is None:
        return 0
    turns, rows = tables(sessions)
    turns_csv, sessions_csv, codebook = write_tables(args.out, turns, rows)
    print(f"export: {len(rows)} sessions, {len(turns)} turns from {len(args.recordings)}"
          f" recording(s): {turns_csv}, {sessions_csv} (their columns: {codebook})")
    if args.plot:
        from taskpref.tools.study.plot import plot_study

        print(f"export: {plot_study(args.out / 'study.png', turns, rows)}")
    for record in sessions.values():
        for problem in record.problems:
            print(f"export: {problem}", file=sys.stderr)
    undecodable = sum(r.undecodable for r in sessions.values())
    if undecodable:
        print(f"export: {undecodable} recorded message(s) did not decode and are left out")
    return 0
