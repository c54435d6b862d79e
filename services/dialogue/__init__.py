"""The dialogue service: words and speaks questions, collects answers.

What another service may use (the page's process runs a dialogue in-process, answered on
the page): the names below. Everything else in this package is its own (tests/test_layers.py).
"""

from .answerers import Answer, Prompt, WebAnswerer
from .service import DialogueConfig, DialogueService
from .speech import Closing, add_speech_arguments, speech_from_args
from .voice import make_voice

__all__ = [
    "Answer",
    "Closing",
    "DialogueConfig",
    "DialogueService",
    "Prompt",
    "WebAnswerer",
    "add_speech_arguments",
    "make_voice",
    "speech_from_args",
]
