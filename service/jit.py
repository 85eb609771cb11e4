"""How the service calls its compiled rules from Python.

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


def plain(rule: Callable[..., Any]) -> Callable[..., Any]:
    """The plain Python body of a compiled rule (the rule itself when numba's JIT is
    disabled, ``NUMBA_DISABLE_JIT=1``)."""
    return getattr(rule, "py_func", rule)
