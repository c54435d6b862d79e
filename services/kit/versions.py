"""The software versions that shape a learner's behaviour or a recording's bytes."""

from __future__ import annotations

import importlib.metadata
import platform

__all__ = ["software_versions"]

_DISTRIBUTIONS = {"taskpref": "taskpref", "numpy": "numpy", "scipy": "scipy",
                  "msgspec": "msgspec", "zenoh": "eclipse-zenoh", "mcap": "mcap",
                  "zstandard": "zstandard"}


def software_versions() -> dict[str, str]:
    """Versions of python and of the packages above ("unknown" for one not installed)."""
    versions = {"python": platform.python_version()}
    for name, dist in _DISTRIBUTIONS.items():
        try:
            versions[name] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "unknown"
    return versions
