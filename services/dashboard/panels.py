"""What one session looks like in Rerun: each message becomes the entities of its panels.

The one code path of the dashboard: the live service and the offline writer both feed
`SessionPanels.log` and differ only in the RecordingStream's sink.

Entities (every action-indexed array in the order of ModelUpdated.actions):

    model/transition/matrix       Tensor (K x K, dims "after" x "next"): the posterior mean of T
    model/transition/heatmap      Image + Points2D: the same matrix as coloured cells with its
                                  value in each cell and the action names along both axes
    model/start/<action>          Scalars: the posterior mean of pi, one named series each
    markov/chain                  GraphNodes + GraphEdges: actions (and "start") as nodes, the
                                  transitions of probability >= LIKELY as edges through a small
                                  node that carries the probability
    entropy/rows/<action>, entropy/start, entropy/total        Scalars
    questions/pool/<question id>  Scalars: each pool question's score (Delta H or -I)
    questions/tau                 Scalars: learner T's threshold, drawn beside the scores
    questions/chosen              Scalars: the score of the question asked
    questions/asked               Scalars: questions asked so far
    session/log                   TextLog: actions, questions, answers, the robot's lines
    session/demo                  StateChange: "demo <n>" from DemoStarted to DemoEnded
    kl/truth                      Scalars: KL(truth || model) when a virtual user is known

Timelines: "step" counts the session's actions (demonstration after demonstration, from 0)
and "time" is the wall clock at which the message was received (or recorded).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import rerun as rr
from matplotlib import colormaps
from taskpref.schemas.messages import (
    ActionObserved,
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
from taskpref.services.learner.core.model import TaskModel

__all__ = ["LIKELY", "STEP", "TIME", "StepClock", "SessionPanels", "heatmap_rgb"]

STEP = "step"
TIME = "time"
LIKELY = 0.2  # a transition at least this likely is an edge of the Markov-chain graph

_VIRIDIS = colormaps["viridis"]
_TAU_COLOR = [220, 50, 47]
_POOL_COLOR = [150, 150, 150]
_CHOSEN_COLOR = [38, 139, 210]
_START_NODE = "start"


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
    """One session's panels on one RecordingStream.

    truth: the virtual user's ground truth (a TaskModel over `truth_actions`), or None.
    """

    def __init__(self, rec: rr.RecordingStream, session: str, *,
                 truth: TaskModel | None = None, truth_actions: Sequence[str] = ()):
        self.rec = rec
        self.session = session
        self.truth = truth
        self.truth_actions = list(truth_actions)
        self.clock = StepClock()
        self.actions: list[str] | None = None
        self._styled: set[str] = set()
        self._question_steps: dict[str, int] = {}
        # Lines about a question that came before the question itself (other keys, other
        # publishers: no order between them), shown at the question's step once it comes.
        self._early: dict[str, list[tuple[int, str, str]]] = {}
        self._time_ns = 0
        self.logged = 0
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
                                                    marker_sizes=6.0), static=True)
        rec.log("questions/asked", rr.SeriesLines(names="questions asked"), static=True)
        rec.log("entropy/start", rr.SeriesLines(names="pi", colors=[255, 255, 255], widths=2.5),
                static=True)
        rec.log("entropy/total", rr.SeriesLines(names="total"), static=True)
        rec.log("kl/truth", rr.SeriesLines(names="KL(truth || model)"), static=True)

    def _style_once(self, path: list[str] | str, style) -> None:
        key = "/".join(path) if isinstance(path, list) else path
        if key not in self._styled:
            self._styled.add(key)
            self.rec.log(path, style, static=True)

    def _on_actions(self, actions: list[str]) -> None:
        """Names along the heatmap's axes and the graph's node positions, once per K."""
        if self.actions == actions:
            return
        self.actions = actions
        k = len(actions)
        rows = [(-0.55, i + 0.5) for i in range(k)]
        columns = [(j + 0.5, -0.2) for j in range(k)]
        self.rec.log("model/transition/heatmap/rows",
                     rr.Points2D(rows, radii=0.01, labels=actions, show_labels=True,
                                 colors=[255, 255, 255]), static=True)
        self.rec.log("model/transition/heatmap/columns",
                     rr.Points2D(columns, radii=0.01, labels=actions, show_labels=True,
                                 colors=[255, 255, 255]), static=True)
        self._nodes = _circle(actions)
        for n, a in enumerate(actions):
            color = (np.array(_VIRIDIS(n / max(k - 1, 1))[:3]) * 255).astype(np.uint8)
            self._style_once(["model", "start", a], rr.SeriesLines(names=a, colors=color))
            self._style_once(["entropy", "rows", a], rr.SeriesLines(names=f"row {a}",
                                                                    colors=color))

    # -- handlers -----------------------------------------------------------------------------

    def _model(self, m: ModelUpdated) -> None:
        self._at(self.clock.at(m.demo, m.step))
        self._on_actions(list(m.actions))
        rec = self.rec
        matrix = np.asarray(m.transition_mean, dtype=np.float64)
        rec.log("model/transition/matrix", rr.Tensor(matrix, dim_names=["after", "next"]))
        k = len(m.actions)
        rec.log("model/transition/heatmap/cells", rr.Image(heatmap_rgb(matrix)))
        centers = [(j + 0.5, i + 0.5) for i in range(k) for j in range(k)]
        rec.log("model/transition/heatmap/values",
                rr.Points2D(centers, radii=0.01, labels=[f"{p:.2f}" for p in matrix.ravel()],
                            show_labels=True, colors=[255, 255, 255]))
        for a, p in zip(m.actions, m.start_mean, strict=True):
            rec.log(["model", "start", a], rr.Scalars(p))
        for a, h in zip(m.actions, m.row_entropy, strict=True):
            rec.log(["entropy", "rows", a], rr.Scalars(h))
        rec.log("entropy/start", rr.Scalars(m.start_entropy))
        rec.log("entropy/total", rr.Scalars(m.total_entropy))
        rec.log("questions/asked", rr.Scalars(m.questions_asked))
        self._graph(list(m.actions), np.asarray(m.start_mean), matrix)
        if self.truth is not None:
            rec.log("kl/truth", rr.Scalars(self._kl(m)))

    def _graph(self, actions: list[str], start: np.ndarray, matrix: np.ndarray) -> None:
        ids, labels, positions, radii, colors = [], [], [], [], []
        for a in [_START_NODE, *actions]:
            ids.append(a)
            labels.append(a)
            positions.append(self._nodes[a])
            radii.append(18.0)
            colors.append([38, 139, 210] if a != _START_NODE else [88, 110, 117])
        edges = []
        likely = [(_START_NODE, actions[j], float(p)) for j, p in enumerate(start) if p >= LIKELY]
        likely += [(actions[i], actions[j], float(matrix[i, j]))
                   for i in range(len(actions)) for j in range(len(actions))
                   if matrix[i, j] >= LIKELY]
        for a, b, p in likely:
            via = f"{a}->{b}"
            ids.append(via)
            labels.append(f"{p:.2f}")
            positions.append(_between(self._nodes[a], self._nodes[b]))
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
        start = np.asarray(m.start_alpha)[order]
        transitions = np.asarray(m.transition_alpha)[np.ix_(order, order)]
        return TaskModel(start, transitions).kl_from(self.truth)

    def _question(self, m: QuestionAsked) -> None:
        step = self.clock.at(m.demo, m.step)
        self._question_steps[m.question_id] = step
        self._at(step)
        self._pool(m.pool, m.tau)
        if m.score is not None:
            self.rec.log("questions/chosen", rr.Scalars(m.score))
        parts = [f"{name} {v:.3f}" for name, v in (("score", m.score), ("tau", m.tau))
                 if v is not None]
        suffix = f" ({', '.join(parts)})" if parts else ""
        self._text(f"learner asks {m.question_id} [{m.kind}]: {m.text}{suffix}", "QUESTION")
        self._flush_early(m.question_id)

    def _no_question(self, m: NoQuestion) -> None:
        self._at(self.clock.at(m.demo, m.step))
        self._pool(m.pool, m.tau)
        best = "" if m.best_score is None else f", best score {m.best_score:.3f}"
        tau = "" if m.tau is None else f", tau {m.tau:.3f}"
        self._text(f"no question ({m.reason}{best}{tau})", "NO_QUESTION")

    def _pool(self, pool, tau: float | None) -> None:
        for s in pool:
            path = ["questions", "pool", s.question_id]
            self._style_once(path, rr.SeriesLines(names=s.question_id, colors=_POOL_COLOR,
                                                  widths=1.0))
            if math.isfinite(s.score):
                self.rec.log(path, rr.Scalars(s.score))
        if tau is not None:
            self.rec.log("questions/tau", rr.Scalars(tau))

    def _action(self, m: ActionObserved) -> None:
        self._at(self.clock.at(m.demo, m.step))
        self._text(f"person: {m.action} (demo {m.demo}, step {m.step})", "ACTION")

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
        self.rec.log("session/demo", rr.StateChange(state=f"demo {m.demo}"))
        self._text(f"demonstration {m.demo} starts", "DEMO")

    def _demo_ended(self, m: DemoEnded) -> None:
        # At the step after its last action (where the next demonstration starts), not at
        # the latest step seen: the demo key's messages may overtake the model's.
        self._at(self.clock.end_of(m.demo, m.actions))
        self.rec.log("session/demo", rr.StateChange(state=""))
        self._text(f"demonstration {m.demo} ends ({m.actions} actions)", "DEMO")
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
    AnswerGiven: SessionPanels._answer,
    Utterance: SessionPanels._utterance,
    DemoStarted: SessionPanels._demo_started,
    DemoEnded: SessionPanels._demo_ended,
    ErrorReported: SessionPanels._error,
    SessionConfigured: SessionPanels._configured,
}


def _circle(actions: list[str], radius: float = 200.0) -> dict[str, tuple[float, float]]:
    """Actions on a circle (the first at the top, clockwise), "start" at the centre."""
    k = len(actions)
    nodes = {_START_NODE: (0.0, 0.0)}
    for n, a in enumerate(actions):
        angle = 2 * math.pi * n / k - math.pi / 2
        nodes[a] = (radius * math.cos(angle), radius * math.sin(angle))
    return nodes


def _between(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    """Where an edge's probability sits: a third of the way from a to b, off to the side
    (so a -> b and b -> a do not share a point); outside the circle for a self-loop."""
    if a == b:
        return (a[0] * 1.25, a[1] * 1.25)
    dx, dy = b[0] - a[0], b[1] - a[1]
    length = math.hypot(dx, dy)
    side = 12.0 / length
    return (a[0] + dx * 0.45 - dy * side, a[1] + dy * 0.45 + dx * side)
