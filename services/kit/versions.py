"""The software versions and the machine that shape a learner's numbers or a recording's bytes.

The learning core's last bits depend on more than its own code: OpenBLAS picks its matrix
kernels for the CPU at load time, numpy picks its exp and log loops by the CPU's SIMD level,
and numba compiles for the host CPU. A learner records all of it (SessionConfigured.versions
and .machine) so that relearning a session elsewhere can say why its numbers differ
(docs/recordings.md, "Relearning on another machine").
"""

from __future__ import annotations

import functools
import importlib.metadata
import platform
from pathlib import Path

__all__ = ["software_versions", "machine", "NUMERIC_VERSIONS"]

_DISTRIBUTIONS = {"taskpref": "taskpref", "numpy": "numpy", "scipy": "scipy",
                  "numba": "numba", "msgspec": "msgspec", "zenoh": "eclipse-zenoh",
                  "mcap": "mcap", "zstandard": "zstandard"}
# The versions whose change may change a learner's numbers.
NUMERIC_VERSIONS = ("taskpref", "python", "numpy", "scipy", "numba")


def software_versions() -> dict[str, str]:
    """Versions of python and of the packages above ("unknown" for one not installed)."""
    versions = {"python": platform.python_version()}
    for name, dist in _DISTRIBUTIONS.items():
        try:
            versions[name] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "unknown"
    return versions


@functools.cache
def machine() -> dict[str, str]:
    """What of this machine chooses the core's kernels: "cpu" (its model name), "arch",
    "blas" (library, version and the kernels it chose), "numpy_simd" (the loops numpy's exp
    and log run) and "compiled_for" (the CPU numba compiles for); "unknown" where a part
    cannot be told."""
    return {"cpu": _cpu_model(), "arch": platform.machine() or "unknown", "blas": _blas(),
            "numpy_simd": _numpy_simd(), "compiled_for": _numba_cpu()}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() in ("model name", "Model", "cpu model") and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _blas() -> str:
    """numpy's BLAS (the core's products are numpy's; scipy may load another)."""
    try:
        import numpy
        from threadpoolctl import threadpool_info
    except ImportError:
        return "unknown"
    where = Path(numpy.__file__).parent
    libs = [i for i in threadpool_info() if i.get("user_api") == "blas"]
    # numpy's own first: in its package or beside it in numpy.libs (wheels).
    libs.sort(key=lambda i: not _in_numpy(Path(i.get("filepath", "")), where))
    if not libs:
        return "unknown"
    lib = libs[0]
    return " ".join(str(lib.get(k)) for k in ("internal_api", "version", "architecture")
                    if lib.get(k))


def _in_numpy(path: Path, numpy_dir: Path) -> bool:
    return numpy_dir in path.parents or path.parent.name == numpy_dir.name + ".libs"


def _numpy_simd() -> str:
    try:
        from numpy.lib.introspect import opt_func_info

        return opt_func_info(func_name="^exp$", signature="float64")["exp"]["dd"]["current"]
    except (ImportError, KeyError, TypeError, ValueError):
        return "unknown"


def _numba_cpu() -> str:
    try:
        from numba.core import config

        if config.CPU_NAME:
            return str(config.CPU_NAME)
        import llvmlite.binding

        return llvmlite.binding.get_host_cpu_name()
    except ImportError:
        return "unknown"
