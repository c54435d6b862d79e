"""Progress of long tool runs: a rich bar when stderr is a terminal, else nothing here.

Tools print their own plain lines when there is no bar (so CI logs still show progress);
this class owns the bar's life: built only for a terminal, started and stopped by `with`.
"""

from __future__ import annotations

import sys

__all__ = ["TerminalBar"]


class TerminalBar:
    """`bar` is a rich Progress with one task `task`, or None when quiet or not a terminal."""

    def __init__(self, description: str, total: int, quiet: bool, *, remaining: bool = True,
                 transient: bool = True, extra_columns=(), fields: dict | None = None):
        """extra_columns: rich columns after the standard ones; fields: the task's initial
        fields, for columns such as TextColumn("{task.fields[last]}")."""
        self.quiet = quiet
        self.bar = None
        self.task = None
        if quiet or not sys.stderr.isatty():
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn()]
        if remaining:
            columns.append(TimeRemainingColumn())
        self.bar = Progress(*columns, *extra_columns, console=Console(stderr=True),
                            transient=transient)
        self.task = self.bar.add_task(description, total=total, **(fields or {}))

    def __enter__(self):
        if self.bar is not None:
            self.bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()
