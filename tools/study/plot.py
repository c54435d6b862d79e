"""A study's exported tables as one figure, by condition (`taskpref export --plot`).

Left: KL(truth || model) at the end of each demonstration when virtual people took part
(otherwise the model's total entropy), thin lines per session, the mean per condition thick.
Middle and right: the questions each session asked and the mean log-loss of its predictions,
a dot per session, the mean per condition as a bar.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_study"]


def plot_study(path: Path, turns: list[dict[str, Any]], sessions: list[dict[str, Any]]
               ) -> Path:
    import matplotlib

    matplotlib.use("Agg")  # here, not at import: importing this module must not switch backends
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    conditions = sorted({_condition(r) for r in sessions})
    colours = {c: plt.get_cmap("tab10")(n % 10) for n, c in enumerate(conditions)}
    with_kl = any(r["kl_after_turn"] is not None for r in turns)
    measure = "kl_after_turn" if with_kl else "entropy_after_turn"
    fig, (ax_curve, ax_q, ax_ll) = plt.subplots(1, 3, figsize=(15, 4.6),
                                                gridspec_kw={"width_ratios": [3, 2, 2]})
    curves: dict[str, list[list[float]]] = defaultdict(list)
    for rows in _by_session(turns).values():
        ends: dict[int, float] = {}
        for r in rows:
            if r[measure] is not None:
                ends[r["demo"]] = r[measure]  # the last turn of each demonstration
        curve = [ends[d] for d in sorted(ends)]
        condition = _condition(rows[0])
        curves[condition].append(curve)
        ax_curve.plot(range(1, len(curve) + 1), curve, color=colours[condition], lw=0.8,
                      alpha=0.35)
    for condition, lines in curves.items():
        n = min(len(c) for c in lines)
        mean = np.mean([c[:n] for c in lines], axis=0)
        ax_curve.plot(range(1, n + 1), mean, color=colours[condition], lw=2.5,
                      label=f"{condition} ({len(lines)} sessions)")
    ax_curve.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_curve.set_xlabel("demonstration")
    ax_curve.set_ylabel("KL(truth || model), nats" if with_kl else "total entropy, nats")
    ax_curve.set_title("the model at the end of each demonstration")
    ax_curve.legend(frameon=False)
    for ax, column, label in ((ax_q, "questions", "questions asked per session"),
                              (ax_ll, "mean_log_loss", "mean log-loss of the predictions")):
        for x, condition in enumerate(conditions):
            values = [r[column] for r in sessions if _condition(r) == condition
                      and r[column] is not None]
            if values:
                ax.bar(x, np.mean(values), color=colours[condition], alpha=0.35)
                ax.scatter(np.full(len(values), x), values, color=colours[condition], s=18,
                           zorder=3)
        ax.set_xticks(range(len(conditions)), conditions)
        ax.set_title(label)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _condition(row: dict[str, Any]) -> str:
    return row["condition"] or row.get("strategy") or "(no condition)"


def _by_session(turns: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in turns:
        out[(r["robot"], r["session"])].append(r)
    return out
