"""The Zenoh runtime: the one place that imports zenoh."""

from typing import TYPE_CHECKING

from taskpref.services.core.lazy import lazy_face

if TYPE_CHECKING:  # imported when first used (services/core/lazy.py)
    from taskpref.services.kit.signals import StopSignal  # a process's, not zenoh's: named here too

    from .config import (
        DEFAULT_ROBOT,
        DEFAULT_ROUTER_ENDPOINT,
        ZenohOptions,
        add_zenoh_arguments,
        build_config,
        check_endpoint,
        zenoh_options,
    )
    from .zenoh_bus import (
        QueryError,
        SessionOpenError,
        ZenohBus,
        open_bus,
        open_session,
        wait_for_liveliness,
    )

__all__ = [
    "DEFAULT_ROBOT",
    "DEFAULT_ROUTER_ENDPOINT",
    "ZenohOptions",
    "add_zenoh_arguments",
    "build_config",
    "check_endpoint",
    "zenoh_options",
    "StopSignal",
    "QueryError",
    "SessionOpenError",
    "ZenohBus",
    "open_bus",
    "open_session",
    "wait_for_liveliness",
]
__getattr__, __dir__ = lazy_face(__name__, __file__, __all__)
