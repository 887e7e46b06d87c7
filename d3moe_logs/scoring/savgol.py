"""Savitzky-Golay filtering as fixed linear operators along time, equal to ``scipy.signal.savgol_filter``.

NAVSIM's comfort metrics smooth and differentiate every signal with ``savgol_filter(..., mode="interp")``
(``pdm_planner/scoring/pdm_comfort_metrics.py``). The scorer's series always have the same length (41 states),
so each filter is an (n, n) matrix built once: ``filtered = signal @ savgol_matrix(...).T``. The construction
follows scipy's documented behaviour: interior samples take the least-squares polynomial of the window centred
on them (for an even window the centre sits half a sample late, as scipy's convolution places it); the first
and last ``window // 2`` samples evaluate the polynomial fitted to the first / last full window. A test checks
the matrices against scipy when it is installed; the package itself needs only numpy.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np


def _row(n: int, window: int, poly: int, deriv: int, start: int, pos: float, pinv: np.ndarray) -> np.ndarray:
    k = np.arange(poly + 1)
    coef = np.array([math.factorial(j) / math.factorial(j - deriv) if j >= deriv else 0.0 for j in k])
    powers = np.array([pos ** (j - deriv) if j >= deriv else 0.0 for j in k])
    row = np.zeros(n)
    row[start : start + window] = (coef * powers) @ pinv
    return row


@lru_cache(maxsize=64)
def savgol_matrix(n: int, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """(n, n) operator of ``scipy.signal.savgol_filter(x, window, poly, deriv, delta, mode="interp")``.

    ``window`` is clipped to ``n`` as NAVSIM does (``min(window_length, n_time)``). Read-only; apply as
    ``x @ M.T`` on (..., n) arrays.
    """
    window = min(window, n)
    if poly >= window:
        raise ValueError(f"polynomial order {poly} must be less than the window length {window}")
    t = np.arange(window, dtype=np.float64)
    vander = t[:, None] ** np.arange(poly + 1)[None, :]  # (window, poly + 1)
    pinv = np.linalg.pinv(vander)  # (poly + 1, window): window samples -> polynomial coefficients
    half = window // 2
    m = np.zeros((n, n))
    for i in range(n):
        if i < half:
            m[i] = _row(n, window, poly, deriv, 0, float(i), pinv)
        elif i >= n - half:
            m[i] = _row(n, window, poly, deriv, n - window, float(i - (n - window)), pinv)
        elif window % 2:
            m[i] = _row(n, window, poly, deriv, i - half, float(half), pinv)
        else:  # even window: samples i - half + 1 .. i + half, evaluated at their middle
            m[i] = _row(n, window, poly, deriv, i - half + 1, (window - 1) / 2.0, pinv)
    m /= delta**deriv
    m.setflags(write=False)
    return m


def savgol(x: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """Filter (..., n) along the last axis."""
    arr = np.asarray(x, dtype=np.float64)
    return arr @ savgol_matrix(arr.shape[-1], window, poly, deriv, float(delta)).T
