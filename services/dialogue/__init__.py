"""The dialogue service: words and speaks questions, collects answers.

What another service may use (the page's process, answered on the page, and the ROS 2 node
run a dialogue in-process): the names below. Everything else in this package is its own
(tests/test_layers.py).
"""

from typing import TYPE_CHECKING

from taskpref.services.core.lazy import lazy_face

if TYPE_CHECKING:  # imported when first used (services/core/lazy.py)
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
__getattr__, __dir__ = lazy_face(__name__, __file__, __all__)
