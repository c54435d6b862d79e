"""exp, log and log1p whose bits do not depend on the CPU's SIMD level.

numpy runs its own float64 exp and log loops on CPUs with AVX-512, and the C library's
elsewhere: the same inputs give other last bits on another CPU. These run the C library's
functions element by element (compiled, so as fast as numpy's loop over them), and an
answer's update reads only numbers made by them, the compiled kernels and scipy: its
alphas are the same on any CPU with the same C library (docs/numerics.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["exp", "log", "log1p"]


@njit(cache=True, nogil=True)
def _exp(x: np.ndarray, out: np.ndarray) -> None:
    for i in range(x.size):
        out[i] = math.exp(x[i])


@njit(cache=True, nogil=True)
def _log(x: np.ndarray, out: np.ndarray) -> None:
    for i in range(x.size):
        v = x[i]
        # The C library's log: -inf at 0, nan below (as numpy's, without its warnings).
        out[i] = math.log(v) if v > 0.0 else (-math.inf if v == 0.0 else math.nan)


@njit(cache=True, nogil=True)
def _log1p(x: np.ndarray, out: np.ndarray) -> None:
    for i in range(x.size):
        v = x[i]
        out[i] = math.log1p(v) if v > -1.0 else (-math.inf if v == -1.0 else math.nan)


def _apply(kernel, x: np.ndarray | float, out: np.ndarray | None) -> np.ndarray:
    x = np.asarray(x, dtype=float, order="C")  # 0-d stays 0-d
    if out is not None and out.flags.c_contiguous and out.shape == x.shape:
        kernel(x.reshape(-1), out.reshape(-1))
        return out
    result = np.empty_like(x)
    kernel(x.reshape(-1), result.reshape(-1))
    if out is None:
        return result
    out[...] = result
    return out


def exp(x: np.ndarray | float, out: np.ndarray | None = None) -> np.ndarray:
    """np.exp(x) with the C library's exp (overflow gives inf, without a warning)."""
    return _apply(_exp, x, out)


def log(x: np.ndarray | float, out: np.ndarray | None = None) -> np.ndarray:
    """np.log(x) with the C library's log."""
    return _apply(_log, x, out)


def log1p(x: np.ndarray | float, out: np.ndarray | None = None) -> np.ndarray:
    """np.log1p(x) with the C library's log1p."""
    return _apply(_log1p, x, out)


def warm_up() -> None:
    x = np.ones(2)
    frozen = x.copy()
    frozen.flags.writeable = False  # read-only arrays are a version of their own (kernels.py)
    for f in (exp, log, log1p):
        f(x)
        f(frozen)
