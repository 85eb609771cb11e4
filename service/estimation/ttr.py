"""Time-to-rollover (TTR, after Chen & Peng, 2001; MODEL.md §4).

TTR is the predicted time [s] until max_j |LTR_j| reaches 1 (the first wheel of an
axle group lifts), over a horizon (default 3 s). ``None`` means no rollover is
predicted within the horizon; a wheel already lifted gives 0.

Two predictors, the first preferred:

* **Model-based** (:func:`predict_ttr`, numba): the *nominal* model of
  :mod:`service.vehicle.model` (refinements off, the model the observer knows) is propagated
  forward from the estimated state (q̂, q̂̇) with fixed-step RK4, the road under each
  wheel held at the current estimate û (road rates zero), and the lateral
  acceleration a_y either held or extrapolated with its current rate (below). The
  first step at which the kernel's tyre loads give max_j |LTR_j| ≥ 1 ends the run;
  the crossing time inside that step is interpolated linearly on the *unclipped*
  tyre-spring force of the wheels (the kernel clips Fn at 0, which would bias the
  crossing to the end of the step).

  Step: 10 ms for the first 0.5 s, 20 ms after that. The stiffest modes of the
  nominal model are the wheel hops near 9–11 Hz, damped at ζ ≈ 0.3–0.4
  (|λ|·h ≈ 0.7 at 10 ms, 1.4 at 20 ms, both inside RK4's stability region,
  |λ|·h < 2.8 on the imaginary axis). A hop transient (an a_y step, a jolt in the
  estimated velocities) decays within about 0.3 s, so it is resolved at 10 ms;
  after that only the 1.3–1.7 Hz body modes matter, which 20 ms follows to well
  under 1 ms of TTR (tests/test_ttr.py compares against the 0.5 ms plant). That
  is 175 RK4 steps (700 kernel evaluations) for a 3 s horizon instead of 300.

* **Trend fallback** (:func:`trend_ttr`): a constant-velocity Kalman filter per
  axle group on [LTR_j, dLTR_j/dt] (:mod:`service.estimation.trend`, filterpy's
  ``KalmanFilter`` equations compiled);
  TTR_j = (1 − |LTR_j|)/(d|LTR_j|/dt) when |LTR_j| is rising significantly (rate
  above ``trend_sigmas`` standard deviations of its estimate and above
  ``trend_min_rate``), TTR = min_j TTR_j, capped at the horizon. Used when the
  model-based prediction is unavailable: the estimate is flagged invalid, the
  state or a_y is not finite, or the propagation diverged.

  Noise model: R = σ_L² with σ_L = 0.02 (the LTR accuracy target; the SMO's LTR
  noise is below that); Q is the discretised continuous white
  acceleration model (filterpy ``Q_continuous_white_noise``) with spectral density
  q = 0.005 s⁻³, which puts the steady-state filter bandwidth at
  (q/(R·dt))^¼ ≈ 5.9 rad/s ≈ 0.95 Hz at 100 Hz. That is the compromise between
  following a j-turn (LTR 0 → 0.8 in about a second) and the noise of the rate: a
  flat noisy trace at |LTR| ≤ 0.5 stays far from a TTR inside the horizon while a
  j-turn's rise is followed; a larger q doubles the rate error of slow ramps, a
  smaller one lags a j-turn (docs/studies.md).
  The trend answers only for groups with |LTR_j| ≥ 0.3 (``trend_min_ltr``): on a
  rough road the LTR swings by ±0.1–0.2 at the body and wheel-hop frequencies and
  a constant-velocity filter reads every upswing as a trend (on ``straight-iso-c``
  it gave TTRs of 1.6 s at |LTR| 0.17 during sensor dropouts). The price: the
  ``j-turn`` passes |LTR| = 0.3 only 0.24 s before lift-off, so the fallback alone
  cannot give that manoeuvre a 0.3 s lead (the model-based prediction does).

a_y during the prediction. A pure hold of a_y never predicts the *ramp*: while a_y
rises slowly towards the rollover threshold, a held a_y below the threshold
predicts nothing until the threshold is crossed. So by default (``ay_rate_hold``)
a_y is extrapolated with its current rate, estimated by a second constant-velocity
Kalman filter on the measured a_y (R = (0.05 m/s²)², the IMU noise;
q = 1 m²/s⁵, about 2.2 Hz bandwidth, rate noise about 0.2 m/s³: fast enough to
see a j-turn's rise within a tenth of a second). The extrapolation is bounded
three ways, because a transient rate (the first half of a lane change) must not
predict a rollover the driver will never steer into:

* only while |a_y| is rising (a_y·ȧ_y > 0); a falling |a_y| is held, since the
  driver is already unwinding the steer;
* the rate is clipped to ``ay_rate_max`` (5 m/s³ ≈ 0.5 g/s) and applied for at
  most ``ay_extrapolate_s`` (1 s), then held. Ordinary lane changes and curve
  entries stay below about 2 m/s³ (0.12 g lane change over 4 s: 1.9 m/s³ at its
  steepest, where |a_y| is near zero); a j-turn to 0.55 g rises at about 8 m/s³.
  With the scenario set of ``sim.scenarios`` and the SMO, a clip of 2 m/s³ gave the
  j-turn 0.19 s of lead (a pure hold 0.11 s), 5 m/s³ with this filter 0.35 s,
  with no Warning on lane-change, pothole, crossfall, straight-iso-c or 15 min of
  normal-mix;
* the extrapolated |a_y| never exceeds max(|a_y now|, ``ay_limit``) (0.8 g, the
  tyre–road friction limit of a truck on dry asphalt).

The predictor can run the model at a decimated rate (``model_every`` cycles); in
between, the last model-based TTR is aged by the elapsed time.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numba import njit

from service.config import NONNEG, Bounds, Rule, check_fields, table_to_dataclass
from service.errors import ConfigError
from service.estimation.estimator import Estimate
from service.estimation.trend import TrendFilter, trend_reset, trend_update
from service.estimation.warning import WarningConfig, WarningLevel
from service.jit import all_finite, as_vector
from service.vehicle.derived import quasi_static
from service.vehicle.model import (
    FC,
    GEO,
    ITH,
    KT,
    N_DOF,
    S,
    derivatives,
    model_arrays,
    rk4_advance,
    tyre_force,
    wheel_height,
    wheel_rate,
)
from service.vehicle.params import N_GROUPS, N_WHEELS, Vehicle

log = logging.getLogger(__name__)

SOURCE_MODEL = "model"
SOURCE_TREND = "trend"
SOURCE_NONE = "none"
WARN_EVERY_S = 10.0
"""Rate limit of the divergence warning in the real-time loop [s]."""
SCREEN_LTR = 0.5
"""The model is always run once some |LTR_j| reaches this (the Caution level) [-]."""


# --------------------------------------------------------------------------- kernel


@njit(cache=True, inline="always")
def _ay_at(tau: float, ay0: float, rate: float, extrap_s: float, cap: float) -> float:
    """a_y at prediction time tau [s]: ay0 + rate·min(tau, extrap_s), |a_y| ≤ cap."""
    a = ay0 + rate * min(tau, extrap_s)
    if a > cap:
        return cap
    if a < -cap:
        return -cap
    return a


@njit(cache=True)
def _min_tyre_force(
    q: np.ndarray, qd: np.ndarray, u: np.ndarray, ay: float, w: np.ndarray
) -> float:
    """min_i of the unclipped tyre force Fc + s·ΔFgeo + kt·(u − z_w) − ct·ż_w [N].

    The same law as :func:`service.vehicle.model.derivatives` before its max(0, ·), with the
    road rate zero; negative once a wheel would have lifted. Used only to place the
    lift-off inside the step that the kernel's Fn detected.
    """
    th = q[N_DOF - 1]
    sth, cth = np.sin(th), np.cos(th)
    g = np.inf
    for i in range(N_WHEELS):
        zw, zwd = wheel_height(w, i, q, sth), wheel_rate(w, i, qd, cth)
        g = min(g, tyre_force(w, i, ay, zw, zwd, u[i], 0.0))
    return g


@njit(cache=True, inline="always")
def _lifted(fn: np.ndarray) -> bool:
    """max_j |LTR_j| ≥ 1 from the kernel's (clipped) loads: a wheel carries nothing."""
    for j in range(N_WHEELS // 2):
        left, right = fn[2 * j], fn[2 * j + 1]
        den = left + right
        if den <= 0.0:
            return True  # the whole group is airborne
        if abs(right - left) >= den:
            return True
    return False


@njit(cache=True)
def predict_ttr(
    q0: np.ndarray,
    qd0: np.ndarray,
    u: np.ndarray,
    ay0: float,
    ay_rate: float,
    extrap_s: float,
    ay_cap: float,
    horizon_s: float,
    h: float,
    fine_s: float,
    h_coarse: float,
    w: np.ndarray,
    sc: np.ndarray,
) -> float:
    """Model-based time-to-rollover [s] (see the module docstring).

    q0, qd0: (8,) state [m, m/s, rad, rad/s]; u: (6,) road elevation held under each
    wheel [m] (rates zero); ay0: a_y now [m/s²]; ay_rate: its extrapolation rate
    [m/s³] (0 for a pure hold), applied for extrap_s [s]; ay_cap: bound on the
    extrapolated |a_y| [m/s²]; horizon_s [s]; h: RK4 step [s] for the first fine_s
    [s], h_coarse [s] after that; w, sc: the packed nominal model
    (:func:`service.vehicle.model.model_arrays`).

    Returns the first time [s] at which max_j |LTR_j| reaches 1, ``inf`` if that
    does not happen within the horizon, ``nan`` if the propagation diverged.
    """
    cap = max(abs(ay0), ay_cap)
    q = q0.copy()
    qd = qd0.copy()
    ud = np.zeros(N_WHEELS)
    k1a = np.empty(N_DOF)
    work = np.empty((8, N_DOF))
    fn = np.empty(N_WHEELS)
    t = 0.0
    hk = h
    g_prev = np.inf
    n_fine = math.ceil(fine_s / h - 1e-9)
    k = 0
    while True:
        a0 = _ay_at(t, ay0, ay_rate, extrap_s, cap)
        derivatives(q, qd, u, ud, a0, w, sc, k1a, fn)
        if _lifted(fn):
            if k == 0:
                return 0.0
            g = _min_tyre_force(q, qd, u, a0, w)
            frac = g_prev / (g_prev - g) if g_prev > g else 1.0
            tc = t - hk + hk * min(max(frac, 0.0), 1.0)
            return tc if tc < horizon_s else np.inf
        if t >= horizon_s - 1e-12:
            return np.inf
        g_prev = _min_tyre_force(q, qd, u, a0, w)
        hk = h if k < n_fine else h_coarse
        a1 = _ay_at(t + 0.5 * hk, ay0, ay_rate, extrap_s, cap)
        a2 = _ay_at(t + hk, ay0, ay_rate, extrap_s, cap)
        rk4_advance(q, qd, k1a, u, ud, a1, u, ud, a2, hk, w, sc, work)
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            return np.nan
        t += hk
        k += 1


# --------------------------------------------------------------------------- config

_MAX_STEP = Bounds(0.0, 0.025, lo_open=True)
"""RK4 step range [s]: |λ|·h of the ~11 Hz wheel hop is 1.4 at 20 ms; accuracy falls
off beyond 25 ms."""
_TTR_RULES: dict[str, Rule] = {
    "step_s": _MAX_STEP,
    "coarse_step_s": _MAX_STEP,
    "model_every": Bounds(1, 1000),
    "ay_extrapolate_s": NONNEG,
    "trend_min_rate": NONNEG,
    "fine_s": NONNEG,
    "trend_min_ltr": NONNEG,
    "screen_overshoot": NONNEG,
}
"""Rules of the ``[warning.ttr]`` keys (:func:`service.vehicle.params.check_fields`); every
other number must be > 0."""


@dataclass(frozen=True)
class TtrConfig:
    """Settings of the TTR predictor (TOML table ``[warning.ttr]``, all optional).

    horizon_s: prediction horizon [s]; step_s: RK4 step of the model propagation
    [s] for its first fine_s [s], coarse_step_s [s] after that; model_every: run
    the model every n-th cycle [-] (aged in between); ay_rate_hold: extrapolate
    a_y with its rate (else a pure hold);
    ay_rate_max: clip of that rate [m/s³]; ay_extrapolate_s: how long the rate is
    applied before a_y is held [s]; ay_limit: bound of the extrapolated |a_y|
    [m/s²]; ay_noise: σ of the a_y measurement [m/s²]; ay_psd: spectral density of
    the a_y rate filter's white acceleration [m²/s⁵]; trend_noise: σ of the LTR
    measurement [-]; trend_psd: spectral density of the LTR trend filter [1/s³];
    trend_sigmas: a rise must exceed this many σ of the rate estimate [-];
    trend_min_rate: and this rate [1/s]; trend_min_ltr: the trend gives a TTR only
    for groups with |LTR_j| at least this [-]; screen_overshoot: the model is not run
    (TTR none) while every |LTR_j| is below the Caution level 0.5 and even this
    multiple of the quasi-static LTR at the largest a_y the prediction could
    extrapolate to stays below 1 [-] (a step response overshoots its steady value by
    less than 2×; 0 runs the model every time).
    """

    horizon_s: float = 3.0
    step_s: float = 0.01
    fine_s: float = 0.5
    coarse_step_s: float = 0.02
    model_every: int = 1
    ay_rate_hold: bool = True
    ay_rate_max: float = 5.0
    ay_extrapolate_s: float = 1.0
    ay_limit: float = 7.85
    ay_noise: float = 0.05
    ay_psd: float = 1.0
    trend_noise: float = 0.02
    trend_psd: float = 0.005
    trend_sigmas: float = 3.0
    trend_min_rate: float = 0.02
    trend_min_ltr: float = 0.3
    screen_overshoot: float = 2.0

    def __post_init__(self) -> None:
        check_fields(self, "warning.ttr.", _TTR_RULES)
        if self.step_s > self.horizon_s:
            raise ConfigError(
                "key 'warning.ttr.step_s' must not exceed 'warning.ttr.horizon_s', "
                f"got {self.step_s!r}"
            )

    @classmethod
    def from_table(cls, table: dict[str, Any], src: str | None = None) -> TtrConfig:
        """Build from a parsed ``[warning.ttr]`` table (src: the file, for the
        messages); unknown keys are errors."""
        return table_to_dataclass(cls, table, "warning.ttr.", src)

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle) -> TtrConfig:
        """The ``[warning.ttr]`` table of the vehicle file, defaults where absent."""
        return cls.from_table(vehicle.sections.get("warning", {}).get("ttr", {}), vehicle.source)


# --------------------------------------------------------------------------- predictor

TT_CYCLE, TT_MODEL_TTR, TT_MODEL_T = range(3)
"""Fields of the predictor's state (N_TT,) float64: cycles since the reset, the last
model-based TTR [s] and its time [s] (NaN: none to age)."""
N_TT = 3
(
    TC_HORIZON,
    TC_STEP,
    TC_FINE,
    TC_COARSE,
    TC_MODEL_EVERY,
    TC_AY_RATE_HOLD,
    TC_AY_RATE_MAX,
    TC_AY_EXTRAP,
    TC_AY_LIMIT,
    TC_TREND_SIGMAS,
    TC_TREND_MIN_RATE,
    TC_TREND_MIN_LTR,
    TC_SCREEN_OVERSHOOT,
    TC_LTR_PER_AY,
    TC_TREND_PSD,
    TC_TREND_R,
    TC_AY_PSD,
    TC_AY_R,
) = range(18)
"""Fields of the packed settings (N_TC,) float64 (:meth:`TtrPredictor.settings`): the
:class:`TtrConfig` numbers, the quasi-static LTR per m/s² of a_y [s²/m] and the two
filters' spectral densities and measurement variances."""
N_TC = 18
RAN_NONE, RAN_TREND, RAN_MODEL, RAN_MODEL_RUN = range(4)
"""What answered a cycle (:func:`ttr_update`'s second return): nothing, the trend, the
model (screened far from rollover, or aged), the model run this cycle."""
SOURCES = (SOURCE_NONE, SOURCE_TREND, SOURCE_MODEL, SOURCE_MODEL)
"""``TtrPredictor.source`` of each RAN_* code."""


@njit(cache=True)
def extrapolation_rate(ay: float, ay_x: np.ndarray, ay_on: np.ndarray, tc: np.ndarray) -> float:
    """The a_y rate [m/s³] used for the prediction: the a_y filter's (ay_x (1, 2),
    started ay_on[0]), zero unless |a_y| is rising, clipped to ``ay_rate_max``."""
    if not tc[TC_AY_RATE_HOLD] or not ay_on[0]:
        return 0.0
    rate = ay_x[0, 1]
    if ay * rate <= 0.0:
        return 0.0
    return max(-tc[TC_AY_RATE_MAX], min(tc[TC_AY_RATE_MAX], rate))


@njit(cache=True)
def far_from_rollover(
    ltr: np.ndarray, ay: float, ay_x: np.ndarray, ay_on: np.ndarray, tc: np.ndarray
) -> bool:
    """True when no rollover is possible within the horizon (``screen_overshoot``).

    Conservative: the present load transfer (whatever its cause: turn, crossfall,
    payload offset, road) plus the whole quasi-static LTR of the largest reachable
    a_y — the part of the present LTR that a_y explains is counted twice — amplified
    by the overshoot factor, must stay below 1; and every |LTR_j| below SCREEN_LTR.
    """
    if tc[TC_SCREEN_OVERSHOOT] <= 0.0:
        return False
    top = -np.inf
    for j in range(N_GROUPS):
        mag = abs(ltr[j])
        if not mag < SCREEN_LTR:
            return False
        top = max(top, mag)
    rate = abs(extrapolation_rate(ay, ay_x, ay_on, tc))
    reach = min(tc[TC_AY_LIMIT], abs(ay) + rate * tc[TC_AY_EXTRAP])
    return tc[TC_SCREEN_OVERSHOOT] * (top + reach * tc[TC_LTR_PER_AY]) < 1.0


@njit(cache=True)
def trend_ttr(x: np.ndarray, p: np.ndarray, on: np.ndarray, tc: np.ndarray) -> float:
    """The trend fallback's TTR [s] (inf: no significant rise reaches 1 in the horizon)
    from the LTR trend filters x (3, 2), p (3, 2, 2), started on[0]: per axle group with
    |LTR_j| ≥ ``trend_min_ltr`` rising faster than ``trend_sigmas`` σ of its rate and
    ``trend_min_rate``, (1 − |LTR_j|)/rise; 0 once some |LTR_j| ≥ 1."""
    if not on[0]:
        return np.inf
    best = np.inf
    for j in range(N_GROUPS):
        lv = x[j, 0]
        mag = abs(lv)
        if mag >= 1.0:
            return 0.0
        if mag < tc[TC_TREND_MIN_LTR]:
            continue
        rise = math.copysign(1.0, lv) * x[j, 1]
        if rise > max(tc[TC_TREND_SIGMAS] * math.sqrt(p[j, 1, 1]), tc[TC_TREND_MIN_RATE]):
            best = min(best, (1.0 - mag) / rise)
    return best if best < tc[TC_HORIZON] else np.inf


@njit(cache=True)
def held_road(
    q: np.ndarray, u: np.ndarray, fn: np.ndarray, ay: float, w: np.ndarray, out: np.ndarray
) -> bool:
    """û (6,) [m] to hold during the prediction, into out: the estimate's u when finite,
    else rebuilt from F̂n (MODEL.md §5: û_i = z_w,i + (F̂n_i − Fc_i − s_i·ΔFgeo_i)/kt_i,
    so that the model starts from the estimated tyre loads); False when neither is."""
    if all_finite(u):
        out[:] = u
        return True
    if not all_finite(fn):
        return False
    sth = np.sin(q[ITH])
    for i in range(N_WHEELS):
        zw = wheel_height(w, i, q, sth)
        out[i] = zw + (fn[i] - w[i, FC] - w[i, S] * w[i, GEO] * ay) / w[i, KT]
    return True


@njit(cache=True)
def ttr_update(
    t: float,
    q: np.ndarray,
    qd: np.ndarray,
    u: np.ndarray,
    fn: np.ndarray,
    ltr: np.ndarray,
    valid: bool,
    ay: float,
    dt: float,
    tt: np.ndarray,
    trend_x: np.ndarray,
    trend_p: np.ndarray,
    trend_on: np.ndarray,
    ay_x: np.ndarray,
    ay_p: np.ndarray,
    ay_on: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    tc: np.ndarray,
) -> tuple[float, int, bool]:
    """One cycle of the predictor (the module docstring's rules), state updated in place.

    t [s]; q, qd (8,), u, fn (6,), ltr (3,), valid: this cycle's estimate; ay: the
    centripetal a_y [m/s²] (NaN: missing, the filter predicts through); dt [s]; tt:
    the state (fields TT_*); the LTR trend filters and the a_y filter (x, p, started:
    :class:`~service.estimation.trend.TrendFilter`'s arrays); w, sc: the nominal model; tc: the
    settings (fields TC_*). Every filter runs every cycle (they must not freeze).

    Returns (the TTR [s], inf when none within the horizon; what answered, RAN_*;
    whether the model run diverged, the caller logs it).
    """
    trend_update(trend_x, trend_p, trend_on, ltr, dt, tc[TC_TREND_PSD], tc[TC_TREND_R])
    z = np.empty(1)
    z[0] = ay
    trend_update(ay_x, ay_p, ay_on, z, dt, tc[TC_AY_PSD], tc[TC_AY_R])
    # the filtered a_y (the raw one carries the IMU noise into the hold; a missing
    # sample, NaN, is predicted through by the filter)
    ay_now = ay_x[0, 0] if ay_on[0] else ay
    road = np.empty(N_WHEELS)
    usable = (
        valid
        and math.isfinite(ay_now)
        and all_finite(q)
        and all_finite(qd)
        and held_road(q, u, fn, ay_now, w, road)
    )
    result = np.nan
    ran = RAN_MODEL
    diverged = False
    if usable and far_from_rollover(ltr, ay_now, ay_x, ay_on, tc):
        result = np.inf
        tt[TT_MODEL_TTR], tt[TT_MODEL_T] = result, t
    elif usable:
        if tt[TT_CYCLE] % tc[TC_MODEL_EVERY] == 0 or not math.isfinite(tt[TT_MODEL_T]):
            ran = RAN_MODEL_RUN
            result = predict_ttr(
                q,
                qd,
                road,
                ay_now,
                extrapolation_rate(ay_now, ay_x, ay_on, tc),
                tc[TC_AY_EXTRAP],
                tc[TC_AY_LIMIT],
                tc[TC_HORIZON],
                tc[TC_STEP],
                tc[TC_FINE],
                tc[TC_COARSE],
                w,
                sc,
            )
            if math.isfinite(result) or math.isinf(result):
                tt[TT_MODEL_TTR], tt[TT_MODEL_T] = result, t
            else:
                tt[TT_MODEL_T] = np.nan
                diverged = True
        elif math.isfinite(tt[TT_MODEL_T]):
            result = max(0.0, tt[TT_MODEL_TTR] - (t - tt[TT_MODEL_T]))
    else:
        tt[TT_MODEL_T] = np.nan
    tt[TT_CYCLE] += 1
    if math.isnan(result):
        result = trend_ttr(trend_x, trend_p, trend_on, tc)
        ran = RAN_TREND if trend_on[0] else RAN_NONE
    return (result if result < tc[TC_HORIZON] else np.inf), ran, diverged


@njit(cache=True)
def ttr_reset(
    tt: np.ndarray,
    trend_x: np.ndarray,
    trend_p: np.ndarray,
    trend_on: np.ndarray,
    ay_x: np.ndarray,
    ay_p: np.ndarray,
    ay_on: np.ndarray,
    p0: np.ndarray,
) -> None:
    """Forget the filters (p0 (2, 2, 2): the LTR trend's and the a_y filter's initial
    covariances) and the last model prediction; the cycle count at 0."""
    tt[TT_CYCLE] = 0.0
    tt[TT_MODEL_TTR] = np.inf
    tt[TT_MODEL_T] = np.nan
    trend_reset(trend_x, trend_p, trend_on, p0[0])
    trend_reset(ay_x, ay_p, ay_on, p0[1])


class TtrPredictor:
    """Time-to-rollover for the service and ``eval``, model-based with the trend
    fallback: the holder of :func:`ttr_update`'s state and settings.

    vehicle: the nominal parameter set (the observer's); horizon_s: overrides
    ``config.horizon_s`` [s]; config: the settings (default: the vehicle's
    ``[warning.ttr]`` table, or the defaults of :class:`TtrConfig`).

    Call :meth:`update` once per estimator cycle. After each call ``source`` says
    which predictor answered (``"model"``, ``"trend"``, ``"none"``), ``ay_rate`` is
    the filtered a_y rate [m/s³] and ``model_us`` the cost of the last update that ran
    the model [µs] (NaN: none has).
    """

    def __init__(
        self, vehicle: Vehicle, horizon_s: float | None = None, *, config: TtrConfig | None = None
    ) -> None:
        cfg = config if config is not None else TtrConfig.from_vehicle(vehicle)
        if horizon_s is not None:
            cfg = replace(cfg, horizon_s=horizon_s)
        self.config = cfg
        self.vehicle = vehicle
        arrays = model_arrays(vehicle)  # nominal: refinements off
        self.wheel_table = np.ascontiguousarray(arrays.wheel)
        self.scalar_table = np.ascontiguousarray(arrays.scalar)
        self.ltr_per_ay = float(np.max(np.abs(quasi_static(vehicle, 1.0)[1])))
        """Quasi-static |LTR| of the worst group per m/s² of a_y [s²/m] (MODEL.md §4)."""
        self.trend = TrendFilter(
            N_GROUPS, cfg.trend_noise, cfg.trend_psd, value_sigma0=cfg.trend_noise, rate_sigma0=1.0
        )
        """The fallback's CV Kalman filters on [LTR_j, dLTR_j/dt]."""
        self.ay_filter = TrendFilter(
            1, cfg.ay_noise, cfg.ay_psd, value_sigma0=cfg.ay_noise, rate_sigma0=1.0
        )
        self.settings = self._settings()
        """The packed settings (fields TC_*)."""
        self.p0 = np.stack([self.trend.p0, self.ay_filter.p0])
        """The filters' initial covariances (2, 2, 2) (:func:`ttr_reset`)."""
        self.state = np.empty(N_TT)
        """The state (fields TT_*), updated in place by :func:`ttr_update`."""
        ttr_reset(self.state, *self.arrays[1:7], self.p0)
        self.source = SOURCE_NONE
        self.model_ran = False
        """The last cycle propagated the model (whether or not it diverged)."""
        self.model_us = math.nan
        self._warned_t = -math.inf

    def _settings(self) -> np.ndarray:
        cfg = self.config
        out = np.empty(N_TC)
        out[TC_HORIZON] = cfg.horizon_s
        out[TC_STEP] = cfg.step_s
        out[TC_FINE] = cfg.fine_s
        out[TC_COARSE] = cfg.coarse_step_s
        out[TC_MODEL_EVERY] = cfg.model_every
        out[TC_AY_RATE_HOLD] = cfg.ay_rate_hold
        out[TC_AY_RATE_MAX] = cfg.ay_rate_max
        out[TC_AY_EXTRAP] = cfg.ay_extrapolate_s
        out[TC_AY_LIMIT] = cfg.ay_limit
        out[TC_TREND_SIGMAS] = cfg.trend_sigmas
        out[TC_TREND_MIN_RATE] = cfg.trend_min_rate
        out[TC_TREND_MIN_LTR] = cfg.trend_min_ltr
        out[TC_SCREEN_OVERSHOOT] = cfg.screen_overshoot
        out[TC_LTR_PER_AY] = self.ltr_per_ay
        out[TC_TREND_PSD] = self.trend.psd
        out[TC_TREND_R] = self.trend.r
        out[TC_AY_PSD] = self.ay_filter.psd
        out[TC_AY_R] = self.ay_filter.r
        return out

    @property
    def ay_rate(self) -> float:
        """The filtered a_y rate [m/s³] (0 before the filter started)."""
        return float(self.ay_filter.x[0, 1])

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """:func:`ttr_update`'s state and model arguments, in its order (tt … sc)."""
        return (
            self.state,
            self.trend.x,
            self.trend.p,
            self.trend.on,
            self.ay_filter.x,
            self.ay_filter.p,
            self.ay_filter.on,
            self.wheel_table,
            self.scalar_table,
        )

    def reset(self) -> None:
        """Forget the filters and the last model prediction."""
        ttr_reset(self.state, *self.arrays[1:7], self.p0)
        self.forget_source()

    def forget_source(self) -> None:
        """No cycle answered yet (after a reset)."""
        self.source = SOURCE_NONE
        self.model_ran = False

    def extrapolation_rate(self, ay: float) -> float:
        """The a_y rate [m/s³] used for the prediction: zero unless |a_y| is rising."""
        return float(extrapolation_rate(ay, self.ay_filter.x, self.ay_filter.on, self.settings))

    def trend_ttr(self) -> float:
        """The trend fallback's TTR now [s] (inf: none in the horizon)."""
        return float(trend_ttr(self.trend.x, self.trend.p, self.trend.on, self.settings))

    def predict_model(
        self, q: np.ndarray, qd: np.ndarray, u: np.ndarray, ay: float, ay_rate: float = 0.0
    ) -> float:
        """One model-based prediction [s] (``inf``: none in the horizon, ``nan``: diverged)."""
        cfg = self.config
        return float(
            predict_ttr(
                np.ascontiguousarray(q, dtype=float),
                np.ascontiguousarray(qd, dtype=float),
                np.ascontiguousarray(u, dtype=float),
                float(ay),
                float(ay_rate),
                cfg.ay_extrapolate_s,
                cfg.ay_limit,
                cfg.horizon_s,
                cfg.step_s,
                cfg.fine_s,
                cfg.coarse_step_s,
                self.wheel_table,
                self.scalar_table,
            )
        )

    def update(self, estimate: Estimate, ay: float, dt: float) -> float | None:
        """Consume one cycle and return the TTR [s], or None (none within the horizon).

        estimate: this cycle's estimate; ay: the centripetal lateral acceleration
        a_y [m/s²] (``Measurement.lateral_acceleration``, positive to the left);
        dt: cycle length [s].
        """
        t0 = time.perf_counter()
        e = estimate
        result, ran, diverged = ttr_update(
            e.t,
            as_vector(e.q, N_DOF),
            as_vector(e.qd, N_DOF),
            as_vector(e.u, N_WHEELS),
            as_vector(e.fn, N_WHEELS),
            as_vector(e.ltr_axles, N_GROUPS),
            e.valid,
            ay,
            dt,
            *self.arrays,
            self.settings,
        )
        self.noted(e.t, ran, diverged, time.perf_counter() - t0)
        return result if math.isfinite(result) else None

    def noted(self, t: float, ran: int, diverged: bool, busy_s: float) -> None:
        """Book-keeping of a cycle :func:`ttr_update` ran (its ``ran`` and ``diverged``
        returns; busy_s: the wall time of the call [s]): ``source``, ``model_us`` and the
        divergence warning (rate-limited)."""
        self.source = SOURCES[ran]
        self.model_ran = ran == RAN_MODEL_RUN or diverged
        if self.model_ran:
            self.model_us = busy_s * 1e6
        if diverged:
            self.diverged_at(t)

    def diverged_at(self, t: float) -> None:
        """Log the model run's divergence at t [s] (rate-limited)."""
        if not t < self._warned_t + WARN_EVERY_S:
            self._warned_t = t
            log.warning(
                "model-based TTR diverged at t = %.3f s; using the trend"
                " (repeats silenced for %.0f s)",
                t,
                WARN_EVERY_S,
            )


def warning_horizon_s(ttr: TtrConfig, warning: WarningConfig) -> float:
    """The TTR horizon the warning levels need [s]: the largest TTR that can raise or
    hold a level (the Warning entry threshold × (1 + TTR hysteresis)) plus one coarse
    step, when the model runs every cycle; else (an aged TTR may fall into that range
    from beyond it) the configured horizon."""
    if ttr.model_every != 1:
        return ttr.horizon_s
    largest = max(
        warning.ttr_threshold(lv) for lv in WarningLevel if math.isfinite(warning.ttr_threshold(lv))
    )
    return min(ttr.horizon_s, largest * (1.0 + warning.ttr_hysteresis) + ttr.coarse_step_s)


__all__ = [
    "TtrConfig",
    "TtrPredictor",
    "predict_ttr",
    "trend_ttr",
    "ttr_update",
    "warning_horizon_s",
]
