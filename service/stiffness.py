"""Onboard identification of the suspension's spring rate from the body's heave.

A spring rate in the parameter file that is off from the vehicle's (air springs
stiffen with the load; a replaced spring or a wrong file) makes the spring force the
observer subtracts from the wheel's motion wrong by the same fraction, and with it the
suspension's part of the lateral load transfer, which no sensor shows: with ks 20 %
low the load transfer while |LTR| ≥ 0.5 is about 0.055 off. The body's heave tells
the rate: summing the wheels' Newton equations, Ms·z̈ = −Σ_i Fs_i (MODEL.md §3's
note; the anti-roll bars cancel left against right), so with the file's rates and a
scale c on the springs and d on the dampers,

    Ms·z̈ = −c·Σ_i ks_i·q_i − d·Σ_i cs_i·q̇_i,

a linear regression in measured signals only: the heave z and the six levels q.
:func:`stiffness_update` forms both sides each cycle (z̈ a centred second difference,
q̇ a centred first difference, so both are one cycle old), passes the three signals
through the same 2 Hz low-pass (body bounce, not the sensors' noise) and 0.2 Hz
high-pass (no level bias or payload offset), started at rest (the spring sum at its
first value, the derivatives at zero: no step), and keeps the exponentially weighted
least-squares sums of stiffness_s. The estimate is the regularised solution with the
prior c = d = 1 worth
:data:`PRIOR_S` of a body bounce of :data:`PRIOR_ACCEL` (so weak excitation — a
smooth road, the first seconds — leaves the file's rate), held within 0.5 … 2.
Only d's regressor is there to keep the damper's part out of c; d is not used.

The chain restarts (filters and differences, not the sums) after a cycle without a
level or the heave, or one that is not the designed period (± 25 %); it does not run
below :data:`MIN_SPEED_M_S` or without a speed (at a standstill the levels carry only
their noise, which would pull c towards zero). The plant's progressive springs cancel
left against right in the sum and add about 0.3 % at a road's amplitudes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.signal import butter

from service.params import N_WHEELS, Vehicle

LOWPASS_HZ = 2.0
"""Corner of the regression's low-pass (2nd-order Butterworth) [Hz]."""
HIGHPASS_HZ = 0.2
"""Corner of its first-order high-pass [Hz]."""
PRIOR_ACCEL = 0.1
"""The prior's reference body bounce [m/s² RMS] ..."""
PRIOR_S = 0.25
"""... and its worth, in seconds of that bounce [s]."""
MIN_SPEED_M_S = 1.0
"""No identification below this speed [m/s]."""
WARM_CYCLES = 100
"""Cycles of a (re)started chain before it adds to the sums (the filters settle)."""
SCALE_LIMITS = (0.5, 2.0)
"""The spring scale is held within these [-]."""

# Entries of the identifier's state (SID_SIZE,): cycles since the chain started, the
# two previous heaves [m], the two previous damper sums Σ cs·q [N·s/m·m] and the
# previous spring sum Σ ks·q [N], the low-pass (2 each) and high-pass (input, output)
# states of the three signals, the sums S11, S12, S22, B1, B2, and c − 1.
N_RUN, Z1, Z2, C1, C2, K1 = range(6)
LP0, HP0, SUMS, DC = 6, 12, 18, 23
SID_SIZE = 24
# Entries of the identifier's table: row 0 the low-pass b0, b1, b2, a1, a2, the
# high-pass coefficient, 1/stiffness_s [1/s] (0: off), the prior's weight W0 [N²] and
# the designed period [s]; row 1 ks_i [N/m] (0..5) and cs_i [N·s/m] (6..11).
T_B, T_A, T_HP, T_RATE, T_W0, T_DT = 0, 3, 5, 6, 7, 8


def stiffness_table(vehicle: Vehicle, stiffness_s: float, cycle_s: float, cols: int) -> np.ndarray:
    """The identifier's rows (2, cols ≥ 12) for the file's vehicle, the time constant
    stiffness_s [s] (0: off) and the sample period cycle_s [s]."""
    t = np.zeros((2, cols))
    b, a = butter(2, LOWPASS_HZ, fs=1.0 / cycle_s)
    t[0, T_B : T_B + 3] = b
    t[0, T_A : T_A + 2] = a[1:]
    tau_h = 1.0 / (2.0 * math.pi * HIGHPASS_HZ)
    t[0, T_HP] = tau_h / (tau_h + cycle_s)
    if stiffness_s > 0:
        t[0, T_RATE] = 1.0 / stiffness_s
        ms = sum(ax.sprung_kg for ax in vehicle.axles)
        t[0, T_W0] = (PRIOR_ACCEL * ms) ** 2 * PRIOR_S / stiffness_s
    t[0, T_DT] = cycle_s
    for j, ax in enumerate(vehicle.axles):
        for i in (2 * j, 2 * j + 1):
            t[1, i] = ax.ks
            t[1, N_WHEELS + i] = ax.cs
    return t


@njit(cache=True, inline="always")
def _filter(v: np.ndarray, k: int, tab: np.ndarray, x: float) -> float:
    """Signal k's low-pass then high-pass of x, states in v (updated)."""
    lp, hp = LP0 + 2 * k, HP0 + 2 * k
    y = tab[0, T_B] * x + v[lp]
    v[lp] = tab[0, T_B + 1] * x - tab[0, T_A] * y + v[lp + 1]
    v[lp + 1] = tab[0, T_B + 2] * x - tab[0, T_A + 1] * y
    out = tab[0, T_HP] * (v[hp + 1] + y - v[hp])
    v[hp], v[hp + 1] = y, out
    return out


@njit(cache=True, inline="always")
def _settle(v: np.ndarray, k: int, tab: np.ndarray, x: float) -> None:
    """Signal k's filters at rest on the constant x (output 0, no step)."""
    lp, hp = LP0 + 2 * k, HP0 + 2 * k
    v[lp + 1] = (tab[0, T_B + 2] - tab[0, T_A + 1]) * x
    v[lp] = (tab[0, T_B + 1] - tab[0, T_A]) * x + v[lp + 1]
    v[hp], v[hp + 1] = x, 0.0


@njit(cache=True)
def spring_scale(sid: np.ndarray) -> float:
    """The identified scale c on the file's spring rates [-] (1 until identified)."""
    return 1.0 + sid[DC]


@njit(cache=True)
def stiffness_update(
    sid: np.ndarray, tab: np.ndarray, y: np.ndarray, dt: float, speed: float, ms: float
) -> float:
    """One cycle of dt [s] with the measurement y (8,) [m, m, rad] (raw: NaN where
    missing), the vehicle speed [m/s] and the sprung mass ms [kg] (weighed); state sid
    (SID_SIZE,) updated in place; returns the spring scale c [-]."""
    if tab[0, T_RATE] <= 0.0:
        return 1.0
    period = tab[0, T_DT]
    ok = math.isfinite(speed) and speed >= MIN_SPEED_M_S and abs(dt - period) <= 0.25 * period
    for j in range(N_WHEELS + 1):
        if not math.isfinite(y[j]):
            ok = False
    if not ok:
        sid[N_RUN] = 0.0
        return spring_scale(sid)
    pk, pc = 0.0, 0.0
    for i in range(N_WHEELS):
        pk += tab[1, i] * y[i]
        pc += tab[1, N_WHEELS + i] * y[i]
    z = y[N_WHEELS]
    n = sid[N_RUN]
    if n >= 2:
        rz = ms * (z - 2.0 * sid[Z1] + sid[Z2]) / (period * period)
        rk = -sid[K1]
        rc = -(pc - sid[C2]) / (2.0 * period)
        if n == 2:  # the derivatives have no constant part, the spring sum has
            _settle(sid, 0, tab, 0.0)
            _settle(sid, 1, tab, rk)
            _settle(sid, 2, tab, 0.0)
        fz = _filter(sid, 0, tab, rz)
        fk = _filter(sid, 1, tab, rk)
        fc = _filter(sid, 2, tab, rc)
        if n >= WARM_CYCLES:
            a = min(1.0, dt * tab[0, T_RATE])
            s = SUMS
            sid[s] += a * (fk * fk - sid[s])
            sid[s + 1] += a * (fk * fc - sid[s + 1])
            sid[s + 2] += a * (fc * fc - sid[s + 2])
            sid[s + 3] += a * (fk * fz - sid[s + 3])
            sid[s + 4] += a * (fc * fz - sid[s + 4])
            w0 = tab[0, T_W0]
            a11, a12, a22 = sid[s] + w0, sid[s + 1], sid[s + 2] + w0
            r1, r2 = sid[s + 3] + w0, sid[s + 4] + w0
            c = (r1 * a22 - a12 * r2) / (a11 * a22 - a12 * a12)
            sid[DC] = min(SCALE_LIMITS[1], max(SCALE_LIMITS[0], c)) - 1.0
    sid[Z2], sid[Z1] = sid[Z1], z
    sid[C2], sid[C1] = sid[C1], pc
    sid[K1] = pk
    sid[N_RUN] = n + 1.0
    return spring_scale(sid)
