"""Onboard identification of the suspension's spring rate and progression from the
body's heave.

A spring rate in the parameter file that is off from the vehicle's (air springs
stiffen with the load; a replaced spring or a wrong file) makes the spring force the
observer subtracts from the wheel's motion wrong by the same fraction, and with it the
suspension's part of the lateral load transfer, which no sensor shows: with ks 20 %
low the load transfer while |LTR| ≥ 0.5 is about 0.055 off. So is a progressive
spring taken as linear: on a slow ramp to lift-off most of the rollover band's error
(ramp-turn seed 3 vehicle band 0.0101 with the plant's progressive springs, 0.0051
with linear ones). The body's heave tells both: summing the wheels' Newton equations,
Ms·z̈ = −Σ_i Fs_i (MODEL.md §3's note; the anti-roll bars cancel left against
right), so with the file's rates, a scale c on the springs, a cubic term β (tangent
rate c·ks·(1 + 3β·δ²), δ the level from its axle group's mean) and a scale d on the
dampers,

    Ms·z̈ = −c·Σ_i ks_i·q_i − c·β·Σ_i ks_i·δ_i³ − d·Σ_i cs_i·q̇_i,

a linear regression in (c, c·β, d) on measured signals only: the heave z and the six
levels q. The cubic sum is excited by heave while the body is rolled (δ_L³ + δ_R³ =
(δ_L + δ_R)·(δ_L² − δ_L·δ_R + δ_R²)), which a linear fit would read as c rising with
the roll (1.08 through the ramp-turn). :func:`stiffness_update` forms the sides each
cycle (z̈ a centred second difference, q̇ a centred first difference, so all are one
cycle old), passes the four signals through the same 2 Hz low-pass (body bounce, not
the sensors' noise) and 0.5 Hz high-pass (no level bias or payload offset), started
with the spring sums' filters at rest on their first values and the derivatives' at
zero (the first second difference of a noisy heave is no value to rest on); the
high-pass forgets the spring sums' start within :data:`WARM_CYCLES`, after which the
exponentially weighted least-squares sums of stiffness_s are kept. The estimate is the
regularised solution with the prior c = d = 1, β = 0 (the file's linear springs),
weighed by the heave sensor's noise (:func:`stiffness_table`: weak excitation — a
smooth road, the first seconds — leaves the file's springs); c is held within 0.5 …
2 and used less a dead band (:data:`DEADBAND`), β within :data:`BETA_LIMITS`. Only
d's regressor is there to keep the damper's part out of c; d is not used.

A missing reading is filled for up to :data:`MAX_FILL` cycles in a row (a level
held, the heave extrapolated); the chain restarts (filters and differences, not the
sums) after more, after a cycle that is not the designed period (± 25 %) and after
the observer's restart (:func:`restart_chain`). The sums do not take a cycle (the
chain runs on), nor :data:`SETTLE_CYCLES` after, in a hard turn
(:data:`LATERAL_LIMIT`), with a level beyond :data:`LINEAR_RANGE_M` of its group's
mean, below :data:`MIN_SPEED_M_S` or without a speed (at a standstill the levels
carry only their noise). Nothing runs without the onboard weighing (the regression's
mass: with the file's, a mass 20 % off reads as springs 20 % off).

Not modelled: asymmetric dampers (their |q̇| part lines up with q over a few seconds:
c ≈ 0.85 over a lane-change's first 1.5 s with the right file, before the prior;
≈ 1.0 after 10 s), the levels' noise in the regressors (its part of the sums is
0.2 % of the prior's weight), one scale and one progression for all axles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.signal import butter, lfilter

from service.vehicle.params import N_WHEELS, Vehicle

LOWPASS_HZ = 2.0
"""Corner of the regression's low-pass (2nd-order Butterworth) [Hz]."""
HIGHPASS_HZ = 0.5
"""Corner of its first-order high-pass [Hz]."""
PRIOR_SIGMA = 0.1
"""The prior: the file's spring rates are right to this fraction (one σ) [-] ..."""
PRIOR_BETA = 30.0
"""... and linear to this cubic coefficient (one σ) [1/m²]: an air spring with tangent
rate ks·(1 + (δ/q_p)²) has β = 1/(3·q_p²), 33 /m² for q_p = 0.1 m."""
BETA_LIMITS = (0.0, 100.0)
"""β is held within these [1/m²] (100: q_p = 5.8 cm)."""
MIN_SPEED_M_S = 1.0
"""No identification below this speed [m/s]."""
LATERAL_LIMIT = 3.0
"""Nor while the lateral specific force exceeds this [m/s²]: towards a lift-off the
roll's dynamics break the heave law's fit (a higher limit let the fishhook's first
turn in, and its reversal pulled the scale off and cost accuracy: docs/studies.md)."""
LINEAR_RANGE_M = 0.05
"""Nor while a level is further than this from its axle group's mean [m]: the stops
(not in the file) are near (the default vehicle's bump gaps: 70–80 mm)."""
WARM_CYCLES = 150
"""Cycles of a (re)started chain before it adds to the sums: the high-pass (τ 0.32 s)
has forgotten the spring sums' start to 1 % (a slower high-pass and fewer cycles left
much of it, and biased the scale; many more cycles would miss a double-lane-change's
first turn: docs/studies.md)."""
SETTLE_CYCLES = 100
"""Cycles in a row the sums must have been open before they take one: the filters
still hold what closed them (without this the fishhook's reversal moved the scale
in an instant)."""
MAX_FILL = 2
"""Cycles in a row with a reading missing that are filled (a level held, the heave
extrapolated) before the chain restarts: CAN.md's random frame losses would
otherwise restart it every few dozen cycles."""
DEADBAND = 0.03
"""Deviations of the identified scale from 1 up to this are not used, larger ones less
this [-]: with the file right the identification scatters by a few % over a
manoeuvre's 10–20 s (the heave law's unmodelled parts, not the sensors' noise), and
at |LTR| ≥ 0.5 a scale off by that scatter costs more band error than the file's
rate does (the figures: docs/studies.md)."""
SCALE_LIMITS = (0.5, 2.0)
"""The spring scale is held within these [-]."""

# Entries of the identifier's state (SID_SIZE,): cycles since the chain started, the
# two previous heaves [m], the two previous damper sums Σ cs·q [N] (times 1 s), the
# previous spring sum Σ ks·q and cubic sum Σ ks·δ³ [N, N·m²], the low-pass (2 each)
# and high-pass (input, output) states of the four signals (heave, springs, dampers,
# cubic), the sums S00, S01, S02, S11, S12, S22, B0, B1, B2 of the regressors
# (springs [N], cubic [N·m²], dampers [N]; so N², N²·m², …), c − 1, β [1/m²], the
# cycles filled in a row, the
# levels last used (6,) [m] and the cycles the sums have been open in a row.
N_RUN, Z1, Z2, C1, C2, K1, P1 = range(7)
LP0, HP0, SUMS, DC, BETA, FILLED, QH, OPEN = 7, 15, 23, 32, 33, 34, 35, 41
SID_SIZE = OPEN + 1
# Entries of the identifier's table (N_TABLE_ROWS, ≥ 12): row 0 the low-pass b0, b1,
# b2, a1, a2, the high-pass coefficient, 1/stiffness_s [1/s] (0: off), the prior's
# weights on c and d and on c·β [N², N²·m⁴] and the designed period [s]; row 1 ks_i
# [N/m] (0..5) and cs_i [N·s/m] (6..11).
T_B, T_A, T_HP, T_RATE, T_W0, T_W3, T_DT = 0, 3, 5, 6, 7, 8, 9
N_TABLE_ROWS = 2
_IMPULSE_S = 30.0
"""Length of the filters' impulse response summed for the heave noise's part [s]."""


def stiffness_table(
    vehicle: Vehicle, stiffness_s: float, cycle_s: float, heave_var_m2: float, cols: int
) -> np.ndarray:
    """The identifier's rows (N_TABLE_ROWS, cols ≥ 12) for the file's vehicle, the time
    constant stiffness_s [s] (0: off), the sample period cycle_s [s] and the variance
    of the heave reading's noise [m²].

    The heave's noise, through the second difference and the filters, is the
    regression's error σ_r; the prior's weights are σ_r²/(n·σ²) for σ = PRIOR_SIGMA
    (c, d) and PRIOR_BETA (c·β), n = 4·LOWPASS_HZ·stiffness_s the independent samples
    in the sums' memory (2·stiffness_s long, at the band's Nyquist rate), so that the
    estimate leaves the file's springs only as far as the data are sure (on a smooth
    road the scale would wander without it)."""
    t = np.zeros((N_TABLE_ROWS, cols))
    b, a = butter(2, LOWPASS_HZ, fs=1.0 / cycle_s)
    t[0, T_B : T_B + 3] = b
    t[0, T_A : T_A + 2] = a[1:]
    tau_h = 1.0 / (2.0 * math.pi * HIGHPASS_HZ)
    alpha = tau_h / (tau_h + cycle_s)
    t[0, T_HP] = alpha
    t[0, T_DT] = cycle_s
    for j, ax in enumerate(vehicle.axles):
        for i in (2 * j, 2 * j + 1):
            t[1, i] = ax.ks
            t[1, N_WHEELS + i] = ax.cs
    if stiffness_s > 0:
        impulse = np.zeros(round(_IMPULSE_S / cycle_s))
        impulse[0] = 1.0
        h = lfilter([alpha, -alpha], [1.0, -alpha], lfilter(b, a, impulse))
        hz = h - 2.0 * np.concatenate([[0.0], h[:-1]]) + np.concatenate([[0.0, 0.0], h[:-2]])
        ms = sum(ax.sprung_kg for ax in vehicle.axles)
        sigma_r2 = heave_var_m2 * ms**2 * (hz @ hz) / cycle_s**4
        n = 4.0 * LOWPASS_HZ * stiffness_s
        t[0, T_RATE] = 1.0 / stiffness_s
        t[0, T_W0] = sigma_r2 / (n * PRIOR_SIGMA**2)
        t[0, T_W3] = sigma_r2 / (n * PRIOR_BETA**2)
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
    """The scale c on the file's spring rates [-] that the observer uses: the
    identified one shrunk towards 1 by :data:`DEADBAND` (1 until identified)."""
    d = sid[DC]
    return 1.0 + (d - DEADBAND if d > DEADBAND else (d + DEADBAND if d < -DEADBAND else 0.0))


@njit(cache=True)
def spring_cubic(sid: np.ndarray) -> float:
    """The identified cubic term on the file's rates, c·β [1/m²]: the springs' cubic
    coefficient is this times ks (0 until identified; c the identified scale, before
    the dead band, as the fit found it)."""
    return (1.0 + sid[DC]) * sid[BETA]


@njit(cache=True)
def restart_chain(sid: np.ndarray) -> None:
    """Start the chain over (the observer restarted: the previous readings are not the
    last ones), keeping what it identified and its sums."""
    sid[N_RUN] = 0.0
    sid[FILLED] = 0.0
    sid[OPEN] = 0.0


@njit(cache=True)
def stiffness_update(
    sid: np.ndarray,
    tab: np.ndarray,
    y: np.ndarray,
    ref: np.ndarray,
    am: float,
    dt: float,
    speed: float,
    ms: float,
) -> float:
    """One cycle of dt [s] with the measurement y (8,) [m, m, rad] (raw: NaN where
    missing), each axle group's mean level ref (3,) [m], the lateral specific force am
    [m/s²], the vehicle speed [m/s] and the sprung mass ms [kg] (weighed); state sid
    (SID_SIZE,) updated in place; returns the spring scale c [-] in use."""
    if tab[0, T_RATE] <= 0.0:
        return 1.0
    period = tab[0, T_DT]
    n = sid[N_RUN]
    chain = abs(dt - period) <= 0.25 * period
    use = math.isfinite(speed) and speed >= MIN_SPEED_M_S and abs(am) <= LATERAL_LIMIT
    missing = False
    q = sid[QH : QH + N_WHEELS]  # the levels in use: a missing one held
    for j in range(N_WHEELS):
        if math.isfinite(y[j]):
            q[j] = y[j]
        else:
            missing = True
        if abs(q[j] - ref[j // 2]) > LINEAR_RANGE_M:
            use = False
    z = y[N_WHEELS]
    if not math.isfinite(z):
        missing = True
        z = 2.0 * sid[Z1] - sid[Z2]
    if missing and (n < 2 or sid[FILLED] >= MAX_FILL):
        chain = False
    if not chain:
        restart_chain(sid)
        return spring_scale(sid)
    sid[FILLED] = sid[FILLED] + 1.0 if missing else 0.0
    pk, pc, p3 = 0.0, 0.0, 0.0
    for i in range(N_WHEELS):
        d = q[i] - ref[i // 2]
        pk += tab[1, i] * q[i]
        pc += tab[1, N_WHEELS + i] * q[i]
        p3 += tab[1, i] * d * d * d
    if n >= 2:
        rz = ms * (z - 2.0 * sid[Z1] + sid[Z2]) / (period * period)
        rk, r3 = -sid[K1], -sid[P1]
        rc = -(pc - sid[C2]) / (2.0 * period)
        if n == 2:  # the derivatives have no constant part, the spring sums have
            _settle(sid, 0, tab, 0.0)
            _settle(sid, 1, tab, rk)
            _settle(sid, 2, tab, 0.0)
            _settle(sid, 3, tab, r3)
        fz = _filter(sid, 0, tab, rz)
        f0 = _filter(sid, 1, tab, rk)
        f2 = _filter(sid, 2, tab, rc)
        f1 = _filter(sid, 3, tab, r3)
        sid[OPEN] = sid[OPEN] + 1.0 if use else 0.0
        if sid[OPEN] > SETTLE_CYCLES and n >= WARM_CYCLES:
            a = min(1.0, dt * tab[0, T_RATE])
            s = SUMS
            for k, x in enumerate(
                (f0 * f0, f0 * f1, f0 * f2, f1 * f1, f1 * f2, f2 * f2, f0 * fz, f1 * fz, f2 * fz)
            ):
                sid[s + k] += a * (x - sid[s + k])
            _solve(sid, tab)
    sid[Z2], sid[Z1] = sid[Z1], z
    sid[C2], sid[C1] = sid[C1], pc
    sid[K1], sid[P1] = pk, p3
    sid[N_RUN] = n + 1.0
    return spring_scale(sid)


@njit(cache=True)
def _solve(sid: np.ndarray, tab: np.ndarray) -> None:
    """The regularised normal equations of the sums (symmetric 3×3, positive definite
    by the prior's weights, Cramer's rule) for c, e = c·β and d with the prior
    (1, 0, 1); writes c − 1 (held within SCALE_LIMITS) and β = e/c. A β outside
    BETA_LIMITS is held at the limit and c solved again with e = c·β fixed there
    (the 2×2 of c and d)."""
    s, w0, w3 = SUMS, tab[0, T_W0], tab[0, T_W3]
    a00, a01, a02 = sid[s] + w0, sid[s + 1], sid[s + 2]
    a11, a12, a22 = sid[s + 3] + w3, sid[s + 4], sid[s + 5] + w0
    r0, r1, r2 = sid[s + 6] + w0, sid[s + 7], sid[s + 8] + w0
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    c = (r0 * c00 + r1 * c01 + r2 * c02) / det
    e = (r0 * c01 + r1 * (a00 * a22 - a02 * a02) + r2 * (a01 * a02 - a00 * a12)) / det
    beta = e / c if c > 0.0 else 0.0
    held = min(BETA_LIMITS[1], max(BETA_LIMITS[0], beta))
    if held != beta:  # c and d with the cubic term held: (a00 + β·a01)·c + a02·d = r0 …
        m00, m02 = a00 + held * a01, a02
        m20, m22 = a02 + held * a12, a22
        c = (r0 * m22 - m02 * r2) / (m00 * m22 - m02 * m20)
    sid[DC] = min(SCALE_LIMITS[1], max(SCALE_LIMITS[0], c)) - 1.0
    sid[BETA] = held
