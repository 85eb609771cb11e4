"""How the service calls its compiled rules from Python, and the helpers they share.

Each rule of the frame chain (the time gate, the plausibility limits, the estimator's
time) is one function, compiled with numba for the analysis kernels that loop over
blocks. Called once per frame from Python, the compiled form costs more in dispatch
(argument boxing: about 0.35 µs) than its body does in plain Python on plain floats
and lists (about 0.1 µs), so the live objects call the same body uncompiled:
:func:`plain`. One definition either way; the kernels' parity tests hold both.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit


def plain(rule: Callable[..., Any]) -> Callable[..., Any]:
    """The plain Python body of a compiled rule (the rule itself when numba's JIT is
    disabled, ``NUMBA_DISABLE_JIT=1``)."""
    return getattr(rule, "py_func", rule)


@njit(cache=True)
def all_finite(x: np.ndarray) -> bool:
    """Every entry of the 1-D array x finite (``np.isfinite(x).all()`` without the
    temporary array, in compiled code)."""
    for v in x:  # noqa: SIM110 (all() of a generator does not compile)
        if not np.isfinite(v):
            return False
    return True


def as_vector(x: object, n: int) -> np.ndarray:
    """x as a C-contiguous float array of n entries, or n NaN if it has another shape (an
    estimator with no such figure): what the compiled rules take."""
    a = np.ascontiguousarray(x, dtype=float)
    return a if a.shape == (n,) else np.full(n, np.nan)
