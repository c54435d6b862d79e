"""What every process does first: its log lines on stderr, in one format."""

from __future__ import annotations

import logging
import sys

__all__ = ["configure_logging"]

FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def configure_logging(level: int = logging.INFO) -> None:
    """INFO lines on stderr, unless the program (or a test) configured logging already."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=level, stream=sys.stderr, format=FORMAT)
