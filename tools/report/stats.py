"""The figures of a report: a summary of measurements, the machine they were taken on, and the
table they are printed in (the benchmarks and `taskpref simulate` print theirs this way).

    s = summary(latencies_ms)       # {"n", "median", "p90", "p99", "max", "min", "mean"}
    t = table("Latency, ms", ["measure", "n", "median", "p99"])
    t.add_row("action -> question", str(s["n"]), ms(s["median"]), ms(s["p99"]))
    show(t)

Percentiles interpolate linearly between the closest ranks (numpy's default). numpy and rich
are imported when a figure is made or a table printed, not with this module.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table

__all__ = ["FIGURES", "console", "load_average", "machine", "ms", "show", "summary", "table"]

FIGURES = ("n", "median", "p90", "p99", "max", "min", "mean")
LOG_WIDTH = 132  # columns of a table printed to a file or a pipe: one line per row in logs


def summary(values: Iterable[float]) -> dict[str, Any]:
    """n, median, p90, p99, max, min and mean of the values; each figure but n is None when
    there are none."""
    import numpy as np

    x = np.asarray(list(values), dtype=float)
    if not x.size:
        return {"n": 0, **dict.fromkeys(FIGURES[1:])}
    return {"n": int(x.size), "median": float(np.median(x)),
            "p90": float(np.percentile(x, 90)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "min": float(x.min()), "mean": float(x.mean())}


def ms(x: float | None) -> str:
    """A duration in milliseconds with the digits that matter: 123, 12.3, 1.23; "-" for None."""
    if x is None:
        return "-"
    return f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:.2f}"


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the system has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def machine() -> dict[str, Any]:
    """Where a measurement ran: Python, the platform, the CPUs and those this process may use."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"host": platform.node(), "python": platform.python_version(),
            "platform": platform.platform(), "cpu_count": os.cpu_count(), "usable_cpus": usable}


def table(title: str, columns: Sequence[str], *, caption: str | None = None,
          text: Sequence[str] = ()) -> Table:
    """A report's table: the first column (what a row is) and the `text` ones on the left,
    the figures on the right."""
    from rich import box
    from rich.table import Table

    t = Table(title=title, caption=caption, box=box.SIMPLE_HEAD)
    for i, name in enumerate(columns):
        t.add_column(name, justify="left" if i == 0 or name in text else "right")
    return t


def console() -> Console:
    """stdout; LOG_WIDTH columns at least when it is not a terminal, so that rows stay whole."""
    from rich.console import Console

    out = Console(highlight=False)
    if not out.is_terminal:
        out.width = max(out.width, LOG_WIDTH)
    return out


def show(t: Table) -> None:
    console().print(t)
