"""The blueprint: every panel of a session on one screen, read at a glance.

    +-------------------------+----------------------+-------------------------+
    | transition matrix       | Markov chain         | dialogue log            |
    | (heatmap | tensor)      | (likely transitions) | (actions, predictions,  |
    |                         |                      |  questions, answers)    |
    +-------------------------+----------------------+-------------------------+
    | prediction: hit rate    | uncertainty of each  | question scores, tau    |
    | log-loss                | row, in bits; its    | the best questions now  |
    |                         | entropy, per row and |                         |
    |                         | in total (nats)      |                         |
    +-------------------------+----------------------+-------------------------+
    | what have you learned?  | start probabilities  | demonstrations          |
    |                         | pi                   | questions asked; KL     |
    +-------------------------+----------------------+-------------------------+
"""

from __future__ import annotations

import rerun.blueprint as rrb
from rerun.blueprint.archetypes import TextLogColumns
from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

from .panels import STEP, TIME

__all__ = ["blueprint"]


def blueprint(*, kl: bool = True, chain: str = "likely transitions",
              k: int | None = None) -> rrb.Blueprint:
    """The dashboard's one screen. kl: show the KL panel (a virtual user is known);
    chain: the Markov-chain panel's rule, in words (readings.ChainRule.describe); k: the
    task's number of actions, to frame the heatmap (pi's row and K rows of T, the names
    left and above, the colour scale right) and not the view's loose default."""
    framed = None if k is None else rrb.VisualBounds2D(x_range=[-1.9, k + 1.6],
                                                       y_range=[-1.5, k + 1.6])
    heatmap = rrb.Tabs(
        rrb.Spatial2DView(name="pi (start) and T (row: after, column: next)",
                          origin="model/transition/heatmap", visual_bounds=framed),
        rrb.TensorView(name="T as a tensor", origin="model/transition/matrix"),
        name="transition matrix",
    )
    graph = rrb.GraphView(  # the nodes sit on a circle of radius 200 (panels._circle)
        name=f"Markov chain: {chain}; tangled: 1 per row",
        origin="markov/chain",
        visual_bounds=rrb.VisualBounds2D(x_range=[-290, 290], y_range=[-250, 250]),
    )
    text = rrb.TextLogView(
        name="dialogue", origin="session/log",
        columns=TextLogColumns(
            timeline_columns=[TimelineColumn(STEP), TimelineColumn(TIME, visible=False)],
            text_log_columns=[TextLogColumn("EntityPath", visible=False),
                              TextLogColumn("LogLevel"), TextLogColumn("Body")]),
    )
    prediction = rrb.Vertical(
        rrb.TimeSeriesView(
            name="prediction of each action: hit 1, miss 0; hit rate per demonstration",
            origin="prediction", contents=["+ prediction/hit_rate", "+ prediction/hits",
                                           "+ prediction/misses"],
            axis_y=rrb.ScalarAxis(range=(-0.1, 1.1), zoom_lock=True),
            plot_legend=rrb.PlotLegend(visible=False)),
        rrb.TimeSeriesView(
            name="log-loss -ln p(observed action), nats (blue); a uniform guess's (grey)",
            origin="prediction/log_loss",
            plot_legend=rrb.PlotLegend(visible=False)),
        name="prediction",
    )
    uncertainty = rrb.Vertical(
        rrb.TimeSeriesView(
            name="uncertainty: expected KL of each row from its mean, bits (0 = learned)",
            origin="uncertainty",
            # every row starts at its prior's value and falls: the lower left stays empty
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftBottom)),
        rrb.TimeSeriesView(
            name="entropy per row, as the question selector sees it: nats, below 0 once sure",
            origin="entropy", contents=["+ entropy/rows/**", "+ entropy/start"],
            plot_legend=rrb.PlotLegend(visible=False)),
        rrb.TimeSeriesView(
            name="total entropy (pi and every row), nats: differential, so it goes negative",
            origin="entropy/total", plot_legend=rrb.PlotLegend(visible=False)),
        row_shares=[1.4, 1, 0.8],
        name="uncertainty and entropy",
    )
    scores = rrb.Vertical(
        rrb.TimeSeriesView(
            name="question scores (dots), the asked one (blue), tau (red): lower is better",
            origin="questions", contents=["+ questions/pool/**", "+ questions/tau",
                                          "+ questions/chosen"],
            plot_legend=rrb.PlotLegend(visible=False)),
        rrb.TextDocumentView(name="the best questions now", origin="questions/top"),
        row_shares=[1, 1.2],
        name="questions",
    )
    learned = rrb.Tabs(
        rrb.TextDocumentView(name="what have you learned?", origin="session/learned"),
        rrb.TimeSeriesView(name="start probabilities pi", origin="model/start",
                           axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                           plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop)),
        name="learned")
    demos = rrb.StateTimelineView(name="demonstrations", origin="session/demo")
    asked = rrb.TimeSeriesView(name="questions asked", origin="questions/asked",
                               plot_legend=rrb.PlotLegend(visible=False))
    last = [demos, asked]
    if kl:
        last.append(rrb.TimeSeriesView(name="KL divergence to the virtual user", origin="kl",
                                       plot_legend=rrb.PlotLegend(visible=False)))
    grid = rrb.Vertical(
        rrb.Horizontal(heatmap, graph, text),
        rrb.Horizontal(prediction, uncertainty, scores),
        rrb.Horizontal(learned, rrb.Vertical(*last), column_shares=[2, 1]),
        row_shares=[3, 2.4, 2.2],
    )
    return rrb.Blueprint(
        grid,
        rrb.TimePanel(timeline=STEP, play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
