"""What one session looks like in Rerun: each message becomes the entities of its panels.

The one code path of the dashboard: the live service and the offline writer both feed
`SessionPanels.log` and differ only in the RecordingStream's sink.

Entities (every action-indexed array in the order of ModelUpdated.actions):

    model/transition/matrix       Tensor (K x K, dims "after" x "next"): the posterior mean of T
    model/transition/heatmap      Image + Points2D: pi (top row, "start") and the same matrix
                                  as coloured cells, each row's top value (and a second
                                  one at least LABELLED, not beside it) printed on dark
                                  label boxes, the action names along both axes,
                                  a colour scale, rows without evidence greyed out and marked
                                  "not seen yet"
    model/start/<action>          Scalars: the posterior mean of pi, one named series each
    markov/chain                  GraphNodes + GraphEdges: actions (and "start") as nodes on
                                  a circle in the order of the likeliest path, the
                                  transitions the ChainRule picks as edges through a small
                                  node (a tangled chain: each row's likeliest only, untangled);
                                  each row's likeliest edge carries its probability
    uncertainty/rows/<action>, uncertainty/start
                                  Scalars: each row's (and pi's) expected KL from its mean,
                                  in bits (readings.expected_kl_bits)
    entropy/rows/<action>, entropy/start, entropy/total
                                  Scalars: the differential entropy of each row's (and pi's)
                                  Dirichlet and their sum, in nats, as the learner publishes
                                  them (ModelUpdated.row_entropy, start_entropy,
                                  total_entropy): what the question selector's Delta H
                                  changes; negative once a row is concentrated
    prediction/hit_rate           Scalars: running share of actions the model foresaw, per
                                  demonstration; prediction/hits, prediction/misses: 1 or 0
    prediction/log_loss/observed  Scalars: -ln p(observed action) before it was counted;
                                  prediction/log_loss/uniform: ln K, a uniform guess's
    questions/pool/<question id>  Scalars (points): each pool question's score (Delta H or -I)
    questions/tau                 Scalars: learner T's threshold, drawn beside the scores
    questions/chosen              Scalars: the score of the question asked
    questions/top                 TextDocument: the best few questions in English, the asked
                                  one marked
    questions/asked               Scalars: questions asked so far
    session/log                   TextLog: actions, predictions, questions, answers, lines
    session/learned               TextDocument: "What have you learned?" (the learner's words)
    session/demo                  StateChange: "demo <n>" (from 1) from DemoStarted to DemoEnded
    kl/truth                      Scalars: KL(truth || model) when a virtual user is known

Timelines: "step" counts the session's actions (demonstration after demonstration, from 0)
and "time" is the wall clock at which the message was received (or recorded). Text numbers
demonstrations and their actions from 1, as the capture and the transcript do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import rerun as rr
from matplotlib import colormaps
from taskpref.schemas.messages import (
    WORDED_POOL,
    ActionObserved,
    ActionRetracted,
    AnswerGiven,
    DemoEnded,
    DemoStarted,
    ErrorReported,
    Message,
    ModelUpdated,
    NoQuestion,
    QuestionAsked,
    QuestionExpired,
    SessionConfigured,
    Utterance,
)
from taskpref.schemas.questions import from_fields, key_of
from taskpref.services.core import Task
from taskpref.services.core.model import TaskModel
from taskpref.services.core.prediction import running_hit_rate

from .chain import START_NODE, between, circle, likeliest_path, untangled
from .readings import ChainRule, chain_edges, expected_kl_bits, kl_from_truth, top_questions

__all__ = ["STEP", "TIME", "TOP_QUESTIONS", "UNSEEN_MARK", "StepClock", "SessionPanels",
           "heatmap_rgb", "labelled"]

STEP = "step"
TIME = "time"
TOP_QUESTIONS = WORDED_POOL  # questions named in English beside the scores (the learner's)
UNSEEN_MARK = "not seen yet"
NO_EXPLANATION = ("(the learner published no explanation with this model: a recording made"
                  " before it did)")
LABELLED = 0.15  # heatmap cells at least this likely have their value printed

_VIRIDIS = colormaps["viridis"]
_TAU_COLOR = [220, 50, 47]
_POOL_COLOR = [150, 150, 150]
_CHOSEN_COLOR = [38, 139, 210]
_HIT_COLOR = [133, 153, 0]
_UNSEEN_COLOR = [70, 70, 70]


def heatmap_rgb(matrix: np.ndarray) -> np.ndarray:
    """(K, K, 3) uint8 viridis colours of probabilities in [0, 1]."""
    return (_VIRIDIS(np.clip(matrix, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


class StepClock:
    """The session-wide step of a (demo, step-within-demo) pair: demonstrations in order,
    each one starting where the previous one's last step ended."""

    def __init__(self):
        self._offsets: dict[int, int] = {}
        self._length: dict[int, int] = {}
        self.current = 0

    def at(self, demo: int, step: int) -> int:
        if demo not in self._offsets:
            earlier = [d for d in self._offsets if d < demo]
            last = max(earlier) if earlier else None
            self._offsets[demo] = (
                0 if last is None else self._offsets[last] + self._length.get(last, 0))
        self._length[demo] = max(self._length.get(demo, 0), step + 1)
        self.current = self._offsets[demo] + step
        return self.current

    def after(self, demo: int) -> int:
        """The step the question phase after `demo` is shown at: its last action's (where
        the models of the phase's answers are too)."""
        if demo not in self._offsets:
            return self.at(demo, 0)
        self.current = self._offsets[demo] + max(self._length[demo] - 1, 0)
        return self.current

    def end_of(self, demo: int, actions: int) -> int:
        """The step after the last of `actions` actions of `demo`."""
        offset = self.next_demo_start(demo)
        return offset + max(actions, self._length.get(demo, 0))

    def next_demo_start(self, demo: int) -> int:
        """The step a DemoStarted of `demo` is shown at: after the previous demo's steps."""
        if demo in self._offsets:
            return self._offsets[demo]
        if not self._offsets:
            return 0
        last = max(self._offsets)
        return self._offsets[last] + self._length.get(last, 0)


class SessionPanels:
    """One session's panels on one RecordingStream, drawn from what the messages say: the
    models' numbers, the questions' and summaries' words as the learner published them.

    task: the session's task (its end action and priors: which rows have evidence).
    truth: the virtual user's ground truth (a TaskModel over `truth_actions`), or None.
    chain: which transitions the Markov-chain panel draws.
    """

    def __init__(self, rec: rr.RecordingStream, session: str, *, task: Task | None = None,
                 truth: TaskModel | None = None, truth_actions: Sequence[str] = (),
                 chain: ChainRule | None = None):
        self.rec = rec
        self.session = session
        self.task = task
        self.truth = truth
        self.truth_actions = list(truth_actions)
        self.chain = chain or ChainRule()
        self.clock = StepClock()
        self.actions: list[str] | None = None
        self._styled: set[str] = set()
        self._question_steps: dict[str, int] = {}
        # Lines about a question that came before the question itself (other keys, other
        # publishers: no order between them), shown at the question's step once it comes.
        self._early: dict[str, list[tuple[int, str, str]]] = {}
        self._time_ns = 0
        self.logged = 0
        # (K,) rows of T an observed action came out of, from the models' predictions
        self._rows_seen: np.ndarray | None = None
        self._counted: set[tuple[int, int]] = set()  # (demo, step) already counted
        self._hits: dict[int, list[bool]] = {}  # per demonstration
        self._static()

    # -- the entry point ----------------------------------------------------------------------

    def log(self, message: Message, log_time_ns: int) -> bool:
        """Log one message at its step and at `log_time_ns`; False if it shows nowhere."""
        handler = _HANDLERS.get(type(message))
        if handler is None:
            return False
        self._set_time(log_time_ns)
        handler(self, message)
        self.logged += 1
        return True

    def _at(self, step: int) -> None:
        self.rec.set_time(STEP, sequence=step)

    def _set_time(self, log_time_ns: int) -> None:
        self._time_ns = int(log_time_ns)
        self.rec.set_time(TIME, timestamp=np.datetime64(self._time_ns, "ns"))

    # -- static styles ------------------------------------------------------------------------

    def _static(self) -> None:
        rec = self.rec
        rec.log("questions/tau", rr.SeriesLines(names="tau", colors=_TAU_COLOR, widths=3.0),
                static=True)
        rec.log("questions/chosen", rr.SeriesPoints(names="asked", colors=_CHOSEN_COLOR,
                                                    marker_sizes=7.0), static=True)
        rec.log("questions/asked", rr.SeriesLines(names="questions asked"), static=True)
        rec.log("uncertainty/start", rr.SeriesLines(names="start (pi)", colors=[255, 255, 255],
                                                    widths=2.5), static=True)
        rec.log("kl/truth", rr.SeriesLines(names="KL(truth || model)"), static=True)
        rec.log("entropy/start", rr.SeriesLines(names="start (pi)", colors=[255, 255, 255],
                                                widths=2.5), static=True)
        rec.log("entropy/total", rr.SeriesLines(names="total (pi and every row)",
                                                colors=_CHOSEN_COLOR, widths=2.5), static=True)
        rec.log("prediction/hit_rate", rr.SeriesLines(names="hit rate in this demonstration",
                                                      colors=_CHOSEN_COLOR, widths=2.5),
                static=True)
        rec.log("prediction/hits", rr.SeriesPoints(names="hit", colors=_HIT_COLOR,
                                                   markers="circle", marker_sizes=5.0),
                static=True)
        rec.log("prediction/misses", rr.SeriesPoints(names="miss", colors=_TAU_COLOR,
                                                     markers="cross", marker_sizes=5.0),
                static=True)
        rec.log("prediction/log_loss/observed",
                rr.SeriesLines(names="-ln p(observed action)", colors=_CHOSEN_COLOR,
                               widths=2.0), static=True)
        rec.log("prediction/log_loss/uniform",
                rr.SeriesLines(names="a uniform guess", colors=_POOL_COLOR, widths=1.0),
                static=True)

    def _style_once(self, path: list[str] | str, style) -> None:
        key = "/".join(path) if isinstance(path, list) else path
        if key not in self._styled:
            self._styled.add(key)
            self.rec.log(path, style, static=True)

    def _on_actions(self, actions: list[str]) -> None:
        """Names along the heatmap's axes, its colour scale and the graph's node positions,
        once per K."""
        if self.actions == actions:
            return
        self.actions = actions
        k = len(actions)
        self._rows_seen = np.zeros(k, dtype=bool)
        # row 0 is pi ("start"), row i + 1 is T[i]
        rows = [(-0.9, i + 0.5) for i in range(k + 1)]  # clear of the first column's values
        columns = [(j + 0.5, -0.45 - 0.5 * (j % 2)) for j in range(k)]  # staggered: no overlap
        self.rec.log("model/transition/heatmap/rows",
                     rr.Points2D(rows, radii=0.01, labels=[START_NODE, *actions],
                                 show_labels=True, colors=[255, 255, 255]), static=True)
        self.rec.log("model/transition/heatmap/columns",
                     rr.Points2D(columns, radii=0.01, labels=actions, show_labels=True,
                                 colors=[255, 255, 255]), static=True)
        self._colour_scale(k + 1, k)
        for n, a in enumerate(actions):
            color = (np.array(_VIRIDIS(n / max(k - 1, 1))[:3]) * 255).astype(np.uint8)
            self._style_once(["model", "start", a], rr.SeriesLines(names=a, colors=color))
            self._style_once(["uncertainty", "rows", a], rr.SeriesLines(names=a, colors=color))
            self._style_once(["entropy", "rows", a], rr.SeriesLines(names=a, colors=color))

    def _colour_scale(self, height: int, k: int) -> None:
        """A vertical viridis bar right of the cells: 1 at the top, 0 at the bottom."""
        n = 64
        bar = heatmap_rgb(np.linspace(1.0, 0.0, n)[:, None])  # (n, 1, 3)
        path = "model/transition/heatmap/scale"
        self.rec.log(path, rr.Transform3D(translation=[k + 0.3, 0.0, 0.0],
                                          scale=[0.35, height / n, 1.0]), static=True)
        self.rec.log(f"{path}/bar", rr.Image(bar), static=True)
        ticks = [(k + 1.0, height * (1 - v)) for v in (1.0, 0.5, 0.0)]
        self.rec.log("model/transition/heatmap/ticks",
                     rr.Points2D(ticks, radii=0.01, labels=["1.0", "0.5", "0.0"],
                                 show_labels=True, colors=[255, 255, 255]), static=True)

    # -- handlers -----------------------------------------------------------------------------

    def _model(self, m: ModelUpdated) -> None:
        self._at(self.clock.at(m.demo, m.step))
        self._on_actions(list(m.actions))
        rec = self.rec
        if m.cause == "action" and m.prediction is not None:
            self._prediction(m)
        matrix = np.asarray(m.transition_mean, dtype=np.float64)
        start = np.asarray(m.start_mean, dtype=np.float64)
        rec.log("model/transition/matrix", rr.Tensor(matrix, dim_names=["after", "next"]))
        self._heatmap(start, matrix, np.asarray(m.transition_alpha, dtype=np.float64))
        for a, p in zip(m.actions, start, strict=True):
            rec.log(["model", "start", a], rr.Scalars(p))
        bits = expected_kl_bits(np.asarray(m.transition_alpha, dtype=np.float64))
        for i in range(len(m.actions)):
            if i not in self._end_rows(m.actions):
                rec.log(["uncertainty", "rows", m.actions[i]], rr.Scalars(bits[i]))
        rec.log("uncertainty/start", rr.Scalars(expected_kl_bits(np.asarray(m.start_alpha))))
        for i, h in enumerate(m.row_entropy):
            if i not in self._end_rows(m.actions):
                rec.log(["entropy", "rows", m.actions[i]], rr.Scalars(h))
        rec.log("entropy/start", rr.Scalars(m.start_entropy))
        rec.log("entropy/total", rr.Scalars(m.total_entropy))
        rec.log("questions/asked", rr.Scalars(m.questions_asked))
        self._graph(list(m.actions), start, matrix)
        if self.truth is not None:
            rec.log("kl/truth", rr.Scalars(self._kl(m)))
        self._learned(m)

    def _end_rows(self, actions: Sequence[str]) -> list[int]:
        """The end action's row (nothing follows it), if the task is known."""
        if self.task is None or self.task.end_action is None:
            return []
        end = self.task.end_action
        return [actions.index(end)] if end in actions else []

    def visited_rows(self, alpha: np.ndarray) -> np.ndarray:
        """(K,) bool: rows of T with evidence: an observed action came out of them, or an
        answer changed them (their alphas (K, K) are not the task's prior)."""
        seen = self._rows_seen.copy()
        if self.task is not None and self.task.transition_prior.shape == alpha.shape:
            seen |= np.any(np.abs(alpha - self.task.transition_prior) > 1e-9, axis=1)
        return seen

    def _heatmap(self, start: np.ndarray, matrix: np.ndarray, alpha: np.ndarray) -> None:
        """pi (the top row, "start") above the rows of T: the cells, the values that matter
        in a colour readable on each, and rows without evidence greyed out and marked (a
        uniform row there is the prior, not something learned)."""
        k = matrix.shape[0]
        visited = self.visited_rows(alpha)
        end_rows = self._end_rows(self.actions)
        cells = np.vstack([start[None, :], matrix])  # (K + 1, K)
        shown_rows = [True, *visited]
        rgb = heatmap_rgb(cells)
        unseen = [i for i in range(k) if not visited[i]]
        rgb[[i + 1 for i in unseen]] = _UNSEEN_COLOR
        self.rec.log("model/transition/heatmap/cells", rr.Image(rgb))
        shown = [(r, j) for r in range(k + 1) if shown_rows[r] for j in labelled(cells[r])]
        values = np.array([cells[r, j] for r, j in shown])
        self.rec.log("model/transition/heatmap/values",
                     rr.Points2D([(j + 0.5, r + 0.5) for r, j in shown], radii=0.01,
                                 labels=[f"{p:.2f}" for p in values], show_labels=True,
                                 colors=[255, 255, 255]))  # on the label's dark box
        marks = [(k / 2, i + 1.5) for i in unseen]
        words = ["end: nothing follows" if i in end_rows else UNSEEN_MARK for i in unseen]
        self.rec.log("model/transition/heatmap/unseen",
                     rr.Points2D(marks, radii=0.01, labels=words, show_labels=True,
                                 colors=[230, 230, 230]))

    def _prediction(self, m: ModelUpdated) -> None:
        """The hit or miss, the log-loss and the running hit rate of this demonstration."""
        p = m.prediction
        if (m.demo, m.step) in self._counted:
            return  # the same action again (a learner that restarted): counted once
        self._counted.add((m.demo, m.step))
        actions = list(m.actions)
        actions.index(p.observed)  # ValueError: not one of the model's actions
        if p.previous is not None:
            self._rows_seen[actions.index(p.previous)] = True
        hits = self._hits.setdefault(m.demo, [])
        hits.append(p.hit)
        rec = self.rec
        rec.log("prediction/hit_rate", rr.Scalars(running_hit_rate(hits)[-1]))
        rec.log("prediction/hits" if p.hit else "prediction/misses",
                rr.Scalars(1.0 if p.hit else 0.0))
        rec.log("prediction/log_loss/observed", rr.Scalars(p.log_loss))
        rec.log("prediction/log_loss/uniform", rr.Scalars(math.log(len(actions))))
        verdict = "hit" if p.hit else "miss"
        self._text(f"learner expected {p.predicted} ({p.predicted_probability:.0%}), saw"
                   f" {p.observed} ({p.observed_probability:.0%}): {verdict},"
                   f" log-loss {p.log_loss:.2f}", "PREDICTION")

    def _learned(self, m: ModelUpdated) -> None:
        """"What have you learned?": the learner's own explanation of this model."""
        if m.explanation:
            lines = list(m.explanation)
            where = (f"*after demonstration {m.demo + 1}, action {m.step + 1}"
                     f"{', an answer' if m.cause == 'answer' else ''}*\n\n")
        else:
            lines, where = [NO_EXPLANATION], ""
        text = "### What have you learned?\n\n" + where + "\n".join(f"- {x}" for x in lines)
        self.rec.log("session/learned", rr.TextDocument(text, media_type="text/markdown"))

    def _graph(self, actions: list[str], start: np.ndarray, matrix: np.ndarray) -> None:
        """The chain's nodes on a circle in the order of its likeliest path (so that path
        runs round the circle, not across it, however tangled the rest), each drawn edge
        through a small node; only each row's likeliest edge carries its probability."""
        ids, labels, positions, radii, colors = [], [], [], [], []
        nodes = circle(likeliest_path(actions, start, matrix, self._end_rows(actions)))
        for a in [START_NODE, *actions]:
            ids.append(a)
            labels.append(a)
            positions.append(nodes[a])
            radii.append(18.0)
            colors.append([38, 139, 210] if a != START_NODE else [88, 110, 117])
        edges = []
        drawn = untangled(chain_edges(start, matrix, self.chain,
                                      skip_rows=self._end_rows(actions)), len(actions))
        best: dict[int | None, float] = {}
        for row, _, p in drawn:
            best[row] = max(best.get(row, 0.0), p)
        for row, j, p in drawn:
            a, b = START_NODE if row is None else actions[row], actions[j]
            via = f"{a}->{b}"
            ids.append(via)
            labels.append(f"{p:.2f}" if p == best[row] else "")
            positions.append(between(nodes[a], nodes[b]))
            radii.append(2.0)
            colors.append([200, 200, 200])
            edges += [(a, via), (via, b)]
        self.rec.log("markov/chain",
                     rr.GraphNodes(ids, labels=labels, positions=positions, radii=radii,
                                   colors=colors, show_labels=True),
                     rr.GraphEdges(edges, graph_type="directed"))

    def _kl(self, m: ModelUpdated) -> float:
        if sorted(m.actions) != sorted(self.truth_actions):
            raise ValueError(f"the model's actions {m.actions} are not the virtual user's"
                             f" task's {self.truth_actions}")
        order = [m.actions.index(a) for a in self.truth_actions]
        start = np.asarray(m.start_mean)[order]
        transitions = np.asarray(m.transition_mean)[np.ix_(order, order)]
        return kl_from_truth(self.truth, start, transitions)

    def _turn(self, m: QuestionAsked | NoQuestion) -> tuple[int, str]:
        """The step a turn's question is shown at, and where it is in words."""
        if m.phase == "review":
            return self.clock.after(m.demo), f"after demonstration {m.demo + 1}"
        return self.clock.at(m.demo, m.step), f"demonstration {m.demo + 1}, action {m.step + 1}"

    def _question(self, m: QuestionAsked) -> None:
        step, where = self._turn(m)
        self._question_steps[m.question_id] = step
        self._at(step)
        self._pool(m.pool, m.tau, where, asked=_pool_key(m), asked_text=m.text)
        if m.score is not None:
            self.rec.log("questions/chosen", rr.Scalars(m.score))
        parts = [f"{name} {v:.3f}" for name, v in (("score", m.score), ("tau", m.tau))
                 if v is not None]
        suffix = f" ({', '.join(parts)})" if parts else ""
        self._text(f"learner asks {m.question_id} [{m.kind}]: {m.text}{suffix}", "QUESTION")
        self._flush_early(m.question_id)

    def _no_question(self, m: NoQuestion) -> None:
        step, where = self._turn(m)
        self._at(step)
        self._pool(m.pool, m.tau, where, asked=None)
        best = "" if m.best_score is None else f", best score {m.best_score:.3f}"
        tau = "" if m.tau is None else f", tau {m.tau:.3f}"
        self._text(f"no question ({m.reason}{best}{tau})", "NO_QUESTION")

    def _pool(self, pool, tau: float | None, where: str, asked: str | None,
              asked_text: str | None = None) -> None:
        """Every pool score as a point (a question scored once is still seen), tau as a line,
        and the best few questions in the learner's English (their keys in recordings made
        before it was published), the asked one marked."""
        scored = [(s.question_id, float(s.score)) for s in pool if math.isfinite(s.score)]
        words = {s.question_id: s.text or s.question_id for s in pool}
        if asked is not None and asked_text:
            words[asked] = asked_text
        for qid, score in scored:
            path = ["questions", "pool", qid]
            self._style_once(path, rr.SeriesPoints(names=qid, colors=_POOL_COLOR,
                                                   marker_sizes=2.0))
            self.rec.log(path, rr.Scalars(score))
        if tau is not None:
            self.rec.log("questions/tau", rr.Scalars(tau))
        if scored:
            self._top(scored, words, tau, where, asked)

    def _top(self, scored, words: dict[str, str], tau, where: str, asked: str | None) -> None:
        lines = [f"*{where}: {len(scored)} questions"
                 f" scored{'' if tau is None else f', tau {tau:.3f}'} (lower is better)*", ""]
        for rank, qid, score in top_questions(scored, asked, TOP_QUESTIONS):
            line = f"{rank}. `{score:+.3f}` {words[qid]}"
            lines.append(f"{rank}. **`{score:+.3f}` {words[qid]} — asked**" if qid == asked
                         else line)
        if asked is None:
            lines += ["", "*none asked*"]
        self.rec.log("questions/top", rr.TextDocument(
            "\n".join(lines), media_type="text/markdown"))

    def _action(self, m: ActionObserved) -> None:
        self._at(self.clock.at(m.demo, m.step))
        self._text(f"person: {m.action} (demonstration {m.demo + 1}, action {m.step + 1})",
                   "ACTION")

    def _retracted(self, m: ActionRetracted) -> None:
        """An action taken back: the line says so; the learner's ModelUpdated(retracted)
        that follows puts the model from before it back on the panels."""
        self._at(self.clock.at(m.demo, m.step))
        self._text(f"taken back by the {m.by}: {m.action} (demonstration {m.demo + 1}, action"
                   f" {m.step + 1}) was a mistake; the model is the one from before it",
                   "RETRACTED")

    def _answer(self, m: AnswerGiven) -> None:
        self._about(m.question_id, f"{m.source} answers {m.answer!r} to {m.question_id}",
                    "ANSWER")

    def _utterance(self, m: Utterance) -> None:
        self._about(m.question_id, f"robot says: {m.text}", m.role.upper())

    def _expired(self, m: QuestionExpired) -> None:
        self._about(m.question_id, f"question {m.question_id} expired ({m.reason})", "EXPIRED")

    def _about(self, question_id: str | None, text: str, level: str) -> None:
        """A line at its question's step; held back until the question if it is early."""
        if question_id is None:
            self._at(self.clock.current)
        elif question_id in self._question_steps:
            self._at(self._question_steps[question_id])
        else:
            self._early.setdefault(question_id, []).append((self._time_ns, text, level))
            return
        self._text(text, level)

    def _flush_early(self, question_id: str | None = None) -> None:
        """Show the held-back lines of one question (at the current step), or all of them."""
        ids = list(self._early) if question_id is None else [question_id]
        now = self._time_ns
        for qid in ids:
            for time_ns, text, level in self._early.pop(qid, []):
                self._set_time(time_ns)
                self._text(text, level)
        self._set_time(now)

    def _demo_started(self, m: DemoStarted) -> None:
        self._at(self.clock.next_demo_start(m.demo))
        self.rec.log("session/demo", rr.StateChange(state=f"demo {m.demo + 1}"))
        self._text(f"demonstration {m.demo + 1} starts", "DEMO")

    def _demo_ended(self, m: DemoEnded) -> None:
        # At the step after its last action (where the next demonstration starts), not at
        # the latest step seen: the demo key's messages may overtake the model's.
        self._at(self.clock.end_of(m.demo, m.actions))
        self.rec.log("session/demo", rr.StateChange(state=""))
        self._text(f"demonstration {m.demo + 1} ends ({m.actions} actions)", "DEMO")
        self._flush_early()  # lines about questions never seen (asked before we started)

    def _error(self, m: ErrorReported) -> None:
        self._at(self.clock.current)
        self._text(f"{m.service} rejected {m.key}: {m.reason}", "ERROR")

    def _configured(self, m: SessionConfigured) -> None:
        self._at(self.clock.current)
        settings = ", ".join(f"{k} {v}" for k, v in sorted(m.config.items()))
        self._text(f"{m.service} learns task {m.task!r}: {settings}", "CONFIG")

    def _text(self, text: str, level: str) -> None:
        self.rec.log("session/log", rr.TextLog(text, level=level))


_HANDLERS = {
    ModelUpdated: SessionPanels._model,
    QuestionAsked: SessionPanels._question,
    NoQuestion: SessionPanels._no_question,
    QuestionExpired: SessionPanels._expired,
    ActionObserved: SessionPanels._action,
    ActionRetracted: SessionPanels._retracted,
    AnswerGiven: SessionPanels._answer,
    Utterance: SessionPanels._utterance,
    DemoStarted: SessionPanels._demo_started,
    DemoEnded: SessionPanels._demo_ended,
    ErrorReported: SessionPanels._error,
    SessionConfigured: SessionPanels._configured,
}


def labelled(row: np.ndarray) -> list[int]:
    """The cells of a heatmap row whose value is printed: the row's largest (if above the
    row's floor, what nobody has shown yet), and the second largest if at least LABELLED
    and not next to it (a label is wider than its cell: two side by side would overlap).
    However many cells qualify, a row prints at most two, so every value stays legible; the
    colour says the rest."""
    order = [int(j) for j in np.argsort(-row, kind="stable") if row[j] > row.min() + 1e-9]
    if not order:
        return []
    shown = order[:1]
    for j in order[1:]:
        if row[j] >= LABELLED and abs(j - shown[0]) > 1:
            shown.append(j)
            break
    return sorted(shown)


def _pool_key(m: QuestionAsked) -> str | None:
    """The asked question's key in its pool (taskpref.schemas.questions); None if its fields
    do not make a question."""
    try:
        return key_of(from_fields(m.kind, m.pre, m.post, m.adverb, m.choices))
    except ValueError:
        return None
