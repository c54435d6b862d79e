"""The dialogue service: words and speaks questions, collects answers.

What another service may use (the page's process, answered on the page, and the ROS 2 node
run a dialogue in-process): the names below. Everything else in this package is its own
(tests/test_layers.py).
"""

from .answerers import Answer, GivenAnswerer, Prompt, WebAnswerer
from .service import DialogueConfig, DialogueService
from .speech import Closing, SpeechConfig, add_speech_arguments, speech_from_args
from .voice import make_voice

__all__ = [
    "Answer",
    "Closing",
    "DialogueConfig",
    "DialogueService",
    "GivenAnswerer",
    "Prompt",
    "SpeechConfig",
    "WebAnswerer",
    "add_speech_arguments",
    "make_voice",
    "speech_from_args",
]
