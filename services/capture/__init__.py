"""The capture service: the action stream of the demonstrations.

What another service may use (the page's process, fed by the page's presses, and the ROS 2
node run a capture in-process): the names below. Everything else in this package is its own
(tests/test_layers.py).
"""

from typing import TYPE_CHECKING

from taskpref.services.core.lazy import lazy_face

if TYPE_CHECKING:  # imported when first used (services/core/lazy.py)
    from .given import GivenActions
    from .main import PresenceWatch, linger_for_recorder
    from .service import CaptureConfig, CaptureService
    from .sources import PersonActions, Signal
    from .web import Press, WebActions

__all__ = ["CaptureConfig", "CaptureService", "GivenActions", "PersonActions", "PresenceWatch",
           "Press", "Signal", "WebActions", "linger_for_recorder"]
__getattr__, __dir__ = lazy_face(__name__, __file__, __all__)
