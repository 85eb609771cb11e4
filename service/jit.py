"""How the service calls its compiled rules from Python, and the helpers they share.

Each rule is one function, compiled with numba. The live objects call the compiled
form where it works on the packed state arrays (a frame's whole parse and cycle step
is one call). A small rule on plain floats called from Python costs more in dispatch
(the boxing of each argument) than its body does uncompiled; such a caller takes
:func:`plain` of it. One definition either way.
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
