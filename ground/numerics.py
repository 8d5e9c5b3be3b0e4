"""Compiled numeric checks used on every tick by the law, the peer packet and the harnesses."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def all_finite(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    """True if every element of the four arrays is finite (one compiled call per measurement)."""
    for arr in (a, b, c, d):
        for v in arr.flat:
            if not math.isfinite(v):
                return False
    return True
