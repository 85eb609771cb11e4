"""How the service calls its compiled rules from Python.

Each rule is one function, compiled with numba. The live objects call the compiled
form where it works on the packed state arrays (a frame's whole parse and cycle step
is one call). A small rule on plain floats called from Python costs more in dispatch
(argument boxing: about 0.2-0.4 µs an argument) than its body does uncompiled (about
0.1 µs); such a caller takes :func:`plain` of it. One definition either way.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def plain(rule: Callable[..., Any]) -> Callable[..., Any]:
    """The plain Python body of a compiled rule (the rule itself when numba's JIT is
    disabled, ``NUMBA_DISABLE_JIT=1``)."""
    return getattr(rule, "py_func", rule)
