"""One place that limits BLAS threads, for speed and for reproducible bits.

A matrix product's rounding depends on how BLAS splits it over threads, and near-tied
question scores can flip with it; the engines therefore run their products on one BLAS
thread, so a result does not depend on the machine's core count. The products are small
enough that more threads would mostly add overhead.
"""

from __future__ import annotations

from contextlib import nullcontext

from threadpoolctl import ThreadpoolController

__all__ = ["single_blas_thread"]

_CONTROLLER: ThreadpoolController | None = None
_BLAS: ThreadpoolController | None = None


def single_blas_thread():
    """A context limiting BLAS to one thread (the controller is built once: it scans libraries).

    Nothing to do when BLAS already runs one thread (simulate's workers, or an enclosing
    context): setting the limit costs more than a small update does.
    """
    global _CONTROLLER, _BLAS
    if _CONTROLLER is None:
        _CONTROLLER = ThreadpoolController()
        _BLAS = _CONTROLLER.select(user_api="blas")
    if all(lib.num_threads == 1 for lib in _BLAS.lib_controllers):
        return nullcontext()
    return _CONTROLLER.limit(limits=1, user_api="blas")
