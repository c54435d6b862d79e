"""What the page sends over its websocket: one JSON object per press, decoded once here.

    {"type": "start",  "demo": 0, "step": 0}                      start demonstration 1
    {"type": "action", "demo": 0, "step": 2, "action": "ham"}     the person added ham
    {"type": "end",    "demo": 0, "step": 5}                      end the demonstration
    {"type": "answer", "question_id": "q3", "answer": "yes"}      an answer to question q3
    {"type": "undo",   "demo": 0, "step": 3}                      "That was a mistake": the
                                                                  last action (step 2) back
    {"type": "explain"}                                           "What have you learned?"
    {"type": "shown", "phase": "done"}        the page shows the last state (not a press)

demo and step are where the page stood when the button was pressed (a press that comes
after the session moved on is refused, not taken for the next action). Anything else is
refused with a reason naming the field (`CommandError`).
"""

from __future__ import annotations

from typing import Annotated

import msgspec

__all__ = ["Start", "End", "Perform", "Answer", "Undo", "Explain", "Shown", "Command",
           "CommandError", "decode_command", "MAX_COMMAND_BYTES"]

MAX_COMMAND_BYTES = 4096  # a press is a few dozen bytes

Count = Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)]
Text = Annotated[str, msgspec.Meta(min_length=1, max_length=200)]


class _Command(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="type"):
    pass


class Start(_Command, tag="start"):
    demo: Count
    step: Count


class End(_Command, tag="end"):
    demo: Count
    step: Count


class Perform(_Command, tag="action"):
    demo: Count
    step: Count
    action: Text


class Answer(_Command, tag="answer"):
    question_id: Text
    answer: Text


class Undo(_Command, tag="undo"):
    """Take the last action back; demo and step: where the page stood (the step after it).
    `by` is "experimenter" for `taskpref undo` (never sent by the page)."""

    demo: Count
    step: Count
    by: str = "person"


class Explain(_Command, tag="explain"):
    pass


class Shown(_Command, tag="shown"):
    """The page shows the state of `phase` (sent for the last state, before the system
    stops: services/ui/server.py's `farewell`)."""

    phase: Text


Command = Start | End | Perform | Answer | Undo | Explain | Shown

_decoder = msgspec.json.Decoder(Command)


class CommandError(ValueError):
    """A message from the page that is not a command; the reason names what is wrong."""


def decode_command(data: str | bytes) -> Command:
    if len(data) > MAX_COMMAND_BYTES:
        raise CommandError(f"{len(data)} bytes; a command is at most {MAX_COMMAND_BYTES}")
    try:
        return _decoder.decode(data)
    except msgspec.DecodeError as exc:
        raise CommandError(str(exc)) from None
