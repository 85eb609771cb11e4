"""The rollover band: the causal low-pass through which warnings see the LTR.

A heavy vehicle rolls over on its body's roll mode (about 1.7 Hz for the default truck)
and a driver's steering; the wheel hop above it (9–10 Hz, ``rollover params``) moves the raw
LTR by ±0.1 on a rough road without bringing the vehicle any closer to rolling. The
warning therefore decides on the LTR through a Butterworth low-pass of order
:data:`BAND_ORDER` at :data:`BAND_HZ` (the band ``eval`` scores the estimators in),
run per cycle at the nominal sensor cycle. The coefficients are scipy's
(``scipy.signal.butter``, bilinear with the corner pre-warped); the per-cycle step is
the transposed direct form II that ``scipy.signal.lfilter`` uses, so a cycle-by-cycle
run equals ``lfilter`` over the whole series (``tests/test_band.py``), started at rest
at its first value (``lfilter_zi``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.signal import butter, lfilter_zi

BAND_HZ = 2.0
"""Corner of the rollover band [Hz]."""
BAND_ORDER = 2
"""Order of the band's Butterworth low-pass [-]."""
BAND_CYCLE_S = 0.01
"""The sensor cycle the band's coefficients are designed for [s] (CAN.md: 10 ms)."""


def band_coefficients(
    hz: float = BAND_HZ, order: int = BAND_ORDER, cycle_s: float = BAND_CYCLE_S
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(b, a, zi) of the band low-pass: numerator and denominator (order + 1,), a[0] = 1,
    and the state (order,) of a filter at rest at input 1 (multiply by the first value)."""
    b, a = butter(order, hz, fs=1.0 / cycle_s)
    return b, a, lfilter_zi(b, a)


@njit(cache=True)
def band_step(x: float, z: np.ndarray, b: np.ndarray, a: np.ndarray) -> float:
    """One sample x through the filter (b, a), state z (order,) updated in place
    (transposed direct form II, as ``scipy.signal.lfilter``); returns the output."""
    n = z.shape[0]
    y = b[0] * x + z[0]
    for i in range(n - 1):
        z[i] = b[i + 1] * x - a[i + 1] * y + z[i + 1]
    z[n - 1] = b[n] * x - a[n] * y
    return y
