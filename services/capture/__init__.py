"""The capture service: the action stream of the demonstrations.

What another service may use (the page's process runs a capture in-process): the names
below. Everything else in this package is its own (tests/test_layers.py).
"""

from .service import CaptureConfig, CaptureService, PersonActions, Signal

__all__ = ["CaptureConfig", "CaptureService", "PersonActions", "Signal"]
