"""The capture service: the action stream of the demonstrations.

What another service may use (the page's process runs a capture in-process, fed by the
page's presses): the names below. Everything else in this package is its own
(tests/test_layers.py).
"""

from .service import CaptureConfig, CaptureService, PersonActions, Signal
from .web import Press, WebActions

__all__ = ["CaptureConfig", "CaptureService", "PersonActions", "Press", "Signal", "WebActions"]
