"""What the person reads on the page besides the robot's lines: set by whoever runs it.

A participant must not learn the condition from the page: the page shows no session or
condition id, only a title (the study's, or "Teach the robot"), the robot's opening line
(which promises questions only where the learner asks them) and, where the study offers
it, "What have you learned?". docs/page.md says where each comes from.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PageTexts", "DEFAULT_TITLE", "ASKING_OPENING", "SHOWING_OPENING", "opening_for",
           "MAX_TEXT"]

DEFAULT_TITLE = "Teach the robot"
ASKING_OPENING = "Show me how you do it, and I will ask you about it."
SHOWING_OPENING = "Show me how you do it."  # a learner that asks nothing (strategy P)
MAX_TEXT = 200


def opening_for(strategy: str) -> str:
    """The opening line that promises what the learner of `strategy` does."""
    return SHOWING_OPENING if strategy == "P" else ASKING_OPENING


@dataclass(frozen=True)
class PageTexts:
    """The page's own words; checked once, at construction."""

    title: str = DEFAULT_TITLE
    opening: str = ASKING_OPENING
    explain: bool = True  # whether "What have you learned?" is offered

    def __post_init__(self):
        for name in ("title", "opening"):
            value = getattr(self, name)
            if not value.strip():
                raise ValueError(f"--{name} must not be empty")
            if len(value) > MAX_TEXT:
                raise ValueError(f"--{name}: {len(value)} characters; at most {MAX_TEXT}")
