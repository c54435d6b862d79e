"""A package's public face whose modules are imported when one of its names is first used.

A face (`__init__.py`) lists its names once, as imports under `if TYPE_CHECKING:` (what
readers, ruff and type checkers see) and in `__all__`; `lazy_face` reads those imports from
the face's source and gives the module its `__getattr__` and `__dir__` (PEP 562):

    from typing import TYPE_CHECKING

    from taskpref.services.core.lazy import lazy_face

    if TYPE_CHECKING:
        from .service import CaptureService

    __all__ = ["CaptureService"]
    __getattr__, __dir__ = lazy_face(__name__, __file__, __all__)

so that importing a package, or one light module of it, does not import what its other
modules need (numpy, numba, Zenoh, Rerun): `taskpref X --help` answers at once
(docs/development.md, "Layers"). Here, in the innermost layer, so that every layer's face
can use it.
"""

from __future__ import annotations

import ast
import importlib
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["lazy_face"]


def lazy_face(package: str, init_file: str,
              public: list[str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """`__getattr__` and `__dir__` of the package `package` whose face is `init_file`.

    Every name of `public` (its `__all__`) must be imported under the face's
    `if TYPE_CHECKING:`, and nothing else; ImportError naming the names otherwise."""
    where = _lazy_imports(Path(init_file))
    if set(where) != set(public):
        raise ImportError(f"{init_file}: __all__ and the imports under `if TYPE_CHECKING:`"
                          f" differ: {sorted(set(where) ^ set(public))}")

    def __getattr__(name: str) -> object:
        try:
            module, attribute = where[name]
        except KeyError:
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        value = getattr(importlib.import_module(module, package), attribute)
        setattr(sys.modules[package], name, value)  # asked once
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(where))

    return __getattr__, __dir__


def _lazy_imports(init_file: Path) -> dict[str, tuple[str, str]]:
    """name -> (module, as relative to the package, attribute) of every `from X import`
    under the face's `if TYPE_CHECKING:`."""
    where: dict[str, tuple[str, str]] = {}
    for node in ast.parse(init_file.read_text(), str(init_file)).body:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) \
                and node.test.id == "TYPE_CHECKING":
            for imp in node.body:
                if isinstance(imp, ast.ImportFrom):
                    module = "." * imp.level + (imp.module or "")
                    for alias in imp.names:
                        where[alias.asname or alias.name] = (module, alias.name)
    return where
