"""A recorded session into an .rrd file, through the live dashboard's own logging code.

    n = write_rrd(records, Path("session.rrd"), user=USERS.path("classic"))  # schemas/shipped.py

records: (key, payload, log_time_ns) in log-time order, e.g. read from an MCAP recording;
keys that are not dashboard channels are skipped. The first session goes into `out`; any
further session into `<out stem>.<session>.rrd` beside it (one Rerun recording per file).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from .readings import ChainRule
from .service import Dashboard, TruthSource
from .viewers import Viewer, ViewerOptions

__all__ = ["write_rrd"]


def write_rrd(
    records: Iterable[tuple[str, bytes, int]],
    out: Path,
    *,
    user: Path | None = None,
    application_id: str = "taskpref",
    seed: int = 0,
    truth_demonstrations: int = 200,
    task: Path | None = None,
    chain: ChainRule | None = None,
) -> int:
    """Log every dashboard message of `records` into `out`; returns how many were logged.

    user/seed/truth_demonstrations/task: the virtual user behind the session (the
    dialogue's --user, --seed, --truth-demos), for the KL divergence; none without `user`.
    """
    out = Path(out)
    truth = None if user is None else TruthSource(Path(user), seed, truth_demonstrations, task)
    with Viewer(ViewerOptions(mode="save", out=out.parent,
                              application_id=application_id)) as viewer:
        files: list[Path] = []

        def recording(session: str, *, partial: bool = False, layout=None):
            path = out if not files else out.with_name(f"{out.stem}.{session}{out.suffix}")
            files.append(path)
            return viewer.recording(session, out=path, layout=layout)

        dashboard = Dashboard(recording, truth, task=task, chain=chain)
        return sum(dashboard.handle(key, payload, log_time_ns)
                   for key, payload, log_time_ns in records)
