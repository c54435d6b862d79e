"""The blueprint: every panel of a session on one screen, so a newcomer sees it all at once.

    +-------------------------+----------------------+-------------------------+
    | transition matrix       | Markov chain         | dialogue log            |
    | (heatmap | tensor)      | (likely transitions) | (actions, questions,    |
    |                         |                      |  answers, robot lines)  |
    +-------------------------+----------------------+-------------------------+
    | start probabilities pi  | entropy of each row  | question scores, tau    |
    |                         | and of pi; total     |                         |
    +-------------------------+----------------------+-------------------------+
    | demonstrations (state lanes) | questions asked | KL to the ground truth  |
    +-------------------------+----------------------+-------------------------+
"""

from __future__ import annotations

import rerun.blueprint as rrb
from rerun.blueprint.archetypes import TextLogColumns
from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

from .panels import STEP, TIME

__all__ = ["blueprint"]


def blueprint() -> rrb.Blueprint:
    heatmap = rrb.Tabs(
        rrb.Spatial2DView(name="transition matrix T (row: after, column: next)",
                          origin="model/transition/heatmap"),
        rrb.TensorView(name="T as a tensor", origin="model/transition/matrix"),
        name="transition matrix",
    )
    graph = rrb.GraphView(  # the nodes sit on a circle of radius 200 (panels._circle)
        name="Markov chain (transitions >= 0.2)", origin="markov/chain",
        visual_bounds=rrb.VisualBounds2D(x_range=[-290, 290], y_range=[-250, 250]),
    )
    text = rrb.TextLogView(
        name="dialogue", origin="session/log",
        columns=TextLogColumns(
            timeline_columns=[TimelineColumn(STEP), TimelineColumn(TIME, visible=False)],
            text_log_columns=[TextLogColumn("EntityPath", visible=False),
                              TextLogColumn("LogLevel"), TextLogColumn("Body")]),
    )
    start = rrb.TimeSeriesView(name="start probabilities pi", origin="model/start")
    entropy = rrb.Vertical(
        rrb.TimeSeriesView(name="entropy of each row of T and of pi", origin="entropy",
                           contents=["+ entropy/rows/**", "+ entropy/start"]),
        rrb.TimeSeriesView(name="total entropy", origin="entropy/total"),
        row_shares=[2, 1],
    )
    scores = rrb.TimeSeriesView(
        name="expected entropy change of each question, and tau", origin="questions",
        contents=["+ questions/pool/**", "+ questions/tau", "+ questions/chosen"],
        plot_legend=rrb.PlotLegend(visible=False),
    )
    demos = rrb.StateTimelineView(name="demonstrations", origin="session/demo")
    asked = rrb.TimeSeriesView(name="questions asked", origin="questions/asked")
    kl = rrb.TimeSeriesView(name="KL divergence to the virtual user", origin="kl")
    grid = rrb.Grid(heatmap, graph, text, start, entropy, scores, demos, asked, kl,
                    grid_columns=3, row_shares=[3, 2, 1])
    return rrb.Blueprint(
        grid,
        rrb.TimePanel(timeline=STEP, play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
