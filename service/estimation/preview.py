"""Wheelbase preview: the road the steer axle met, for the axle groups behind it.

The rear axles of a tractor-semitrailer run in the steer axle's tracks, so the road
under the drive axle now is the road the steer axle met x_m = 3.8 m earlier (0.17 s
at 80 km/h), under the trailer group 11 m earlier (0.5 s). That is exactly what a
causal estimate from the rear axles' own 100 Hz levels lacks: the road a wheel met
since the last frame reaches its level signal only through the wheel's double
integral. The road-state Kalman filter (:mod:`service.estimation.observer.kalman`) therefore keeps a
**fixed-lag smoothed** estimate of the steer road, û_steer(k − L | k) with L =
:data:`PV_LAG` cycles (the lagged states of its own Kalman design: the steer road
estimated from L more cycles of levels, about a third of the filtered error), in a
ring indexed by the distance travelled (∫ speed dt), and uses it as a measurement of
the rear road states: p_i = û_steer(s − x_m,i), with the steady-state noise of the
smoother plus ``preview_track_m`` (what differs between the tracks: twin tyres,
lateral offset; not a speed-scale error, which grows with x_m), through an offset
state per rear wheel (a slow random walk) that takes up what the level sensors' zero
offsets make differ.

This module holds the preview state and its per-cycle kernels; the design is the
observer's (:func:`service.estimation.observer.kf_design`).

The preview state pv (:data:`PV_SIZE`,) float64: distance s [m], the last speed
[m/s], lag entries filled, ring head and count, whether the offsets were set since
the store was last emptied (1/0), the four offsets b [m] (drive L/R,
trailer L/R), then :data:`PV_LAG` lag entries (s, û_L, û_R) (newest first) and
:data:`PV_RING` ring entries (s, û_L, û_R) [m], written at least
:data:`PV_SPACING_M` apart so the ring covers ≥ 51 m at any speed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

N_PREVIEW = 4
"""Preview measurements: the drive and the trailer group's road, left and right (the
wheels 2..5)."""
PV_LAG = 4
"""Lag of the steer road's fixed-lag smoother [cycles] (3: 0.05 points worse on
straight-iso-c, 10: no better)."""
PV_RING = 1024
"""Entries of the distance-indexed ring of smoothed steer road."""
PV_SPACING_M = 0.05
"""Smallest distance between two ring entries [m] (at standstill nothing is written)."""
PV_MIN_SPEED_M_S = 1.0
"""Below this speed [m/s] no preview is used (the distance integral drifts, and there
is no road to preview)."""
PV_MIN_LOAD = 0.1
"""Share of its static load below which a steer wheel's road is not previewed [-]."""
PV_S, PV_V, PV_NLAG, PV_HEAD, PV_COUNT, PV_ON = range(6)
PV_B = 6
"""First of the N_PREVIEW offsets b in pv."""
PV_LAGS = PV_B + N_PREVIEW
PV_RING0 = PV_LAGS + 3 * PV_LAG
PV_SIZE = PV_RING0 + 3 * PV_RING


def preview_state() -> np.ndarray:
    """A fresh preview state (nothing travelled, nothing stored)."""
    return np.zeros(PV_SIZE)


@njit(cache=True)
def preview_advance(pv: np.ndarray, ur: np.ndarray, speed: float, dt: float) -> None:
    """Start a cycle of dt [s]: the lag entries move one back and the newest is the
    steer road now, û_r[0], û_r[1] [m] at distance s; then s advances by speed·dt. A
    speed that is not a finite non-negative number [m/s] empties the store: distances
    are unknown until the vehicle has driven past its axles again."""
    if not (math.isfinite(speed) and speed >= 0.0):
        pv[PV_V] = math.nan
        pv[PV_NLAG] = 0.0
        pv[PV_COUNT] = 0.0
        pv[PV_ON] = 0.0  # the offsets start again with the next preview
        return
    for j in range(PV_LAG - 1, 0, -1):
        for c in range(3):
            pv[PV_LAGS + 3 * j + c] = pv[PV_LAGS + 3 * (j - 1) + c]
    pv[PV_LAGS] = pv[PV_S]
    pv[PV_LAGS + 1] = ur[0]
    pv[PV_LAGS + 2] = ur[1]
    pv[PV_NLAG] = min(pv[PV_NLAG] + 1.0, float(PV_LAG))
    pv[PV_S] += speed * dt
    pv[PV_V] = speed


@njit(cache=True)
def _ring_s(pv: np.ndarray, k: int) -> float:
    """s of the k-th oldest stored ring entry [m]."""
    n = int(pv[PV_COUNT])
    j = (int(pv[PV_HEAD]) - n + 1 + k) % PV_RING
    return pv[PV_RING0 + 3 * j]


@njit(cache=True)
def preview_lookup(pv: np.ndarray, x_m: np.ndarray, yp: np.ndarray) -> bool:
    """The previewed road under wheels 2..5, the smoothed steer road at s − x_m,i of the
    same side, interpolated linearly in distance, into yp (4,) [m]; x_m (6,) the
    wheels' distance behind the steer axle [m]. False (yp all NaN) when the ring does
    not cover every target, an entry used is unknown or the speed is below
    :data:`PV_MIN_SPEED_M_S`."""
    for r in range(N_PREVIEW):
        yp[r] = np.nan
    n = int(pv[PV_COUNT])
    if n < 2 or not pv[PV_V] >= PV_MIN_SPEED_M_S:
        return False
    lo_s, hi_s = _ring_s(pv, 0), _ring_s(pv, n - 1)
    for r in range(N_PREVIEW):
        target = pv[PV_S] - x_m[2 + r]
        if target < lo_s or target > hi_s:
            for rr in range(N_PREVIEW):
                yp[rr] = np.nan
            return False
        lo, hi = 0, n - 1  # the entries bracketing target: s[lo] <= target <= s[hi]
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if _ring_s(pv, mid) <= target:
                lo = mid
            else:
                hi = mid
        s0, s1 = _ring_s(pv, lo), _ring_s(pv, hi)
        a = (target - s0) / (s1 - s0) if s1 > s0 else 0.0
        head, side = int(pv[PV_HEAD]), 1 + r % 2
        j0 = PV_RING0 + 3 * ((head - n + 1 + lo) % PV_RING)
        j1 = PV_RING0 + 3 * ((head - n + 1 + hi) % PV_RING)
        yp[r] = (1.0 - a) * pv[j0 + side] + a * pv[j1 + side]
    for r in range(N_PREVIEW):  # a side marked unknown (a lifted steer wheel): none
        if not np.isfinite(yp[r]):
            for rr in range(N_PREVIEW):
                yp[rr] = np.nan
            return False
    return True


@njit(cache=True)
def preview_starts(pv: np.ndarray, ok: bool) -> bool:
    """Whether the preview starts this cycle (ok: there is one, for the first time since
    the store was last emptied; a pause, such as the road under a lifted steer wheel,
    keeps the offsets); then the observer sets the offsets b to the differences
    between its predicted rear road states and the previewed road (the level sensors'
    zeros, a payload: what differs at low frequency), so that the preview adds only the
    road the rear levels have not seen yet; they then follow their slow random walk."""
    start = ok and pv[PV_ON] == 0.0
    if ok:
        pv[PV_ON] = 1.0
    return start


@njit(cache=True)
def preview_smooth(
    pv: np.ndarray, k_lag: np.ndarray, phi: np.ndarray, store: bool, fn: np.ndarray, fc: np.ndarray
) -> None:
    """End a cycle: the lag entries corrected by the cycle's level innovations
    (k_lag (2·PV_LAG, ≥ 8) the design's lag rows, phi (8,) the injected innovations);
    a steer wheel whose load fn [N] is below :data:`PV_MIN_LOAD` of its static load fc
    [N] (lifting: the road under it is not seen) marks its side's newest entry
    unknown (NaN, no preview from it); with store (the observer has converged: a
    wrong start's road must not come back to the rear axles later), the oldest, once
    the lag is full, stored in the ring if it is at least :data:`PV_SPACING_M`
    beyond the newest stored entry."""
    if pv[PV_NLAG] <= 0.0:
        return
    for r in range(2 * PV_LAG):
        dx = 0.0
        for j in range(phi.shape[0]):
            dx += k_lag[r, j] * phi[j]
        pv[PV_LAGS + 3 * (r // 2) + 1 + r % 2] += dx
    for side in range(2):
        if not fn[side] >= PV_MIN_LOAD * fc[side]:
            pv[PV_LAGS + 1 + side] = np.nan
    if pv[PV_NLAG] < PV_LAG or not store:
        return
    old = PV_LAGS + 3 * (PV_LAG - 1)
    n = int(pv[PV_COUNT])
    if n > 0 and pv[old] - pv[PV_RING0 + 3 * int(pv[PV_HEAD])] < PV_SPACING_M:
        return
    head = (int(pv[PV_HEAD]) + 1) % PV_RING if n > 0 else 0
    for c in range(3):
        pv[PV_RING0 + 3 * head + c] = pv[old + c]
    pv[PV_HEAD] = head
    pv[PV_COUNT] = min(n + 1, PV_RING)
