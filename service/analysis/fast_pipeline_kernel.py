"""The compiled loop of :mod:`service.analysis.fast_pipeline`: RolloverPipeline("smo").step
over a block of cycles in one numba call.

The numerics are the live kernels, called through their public signatures:
:func:`service.observer.smo_step` or :func:`service.observer.na_step` (the observer's
configured form, ``O_FORM``) and :func:`service.observer.sane`,
:func:`service.trend.cv_kalman_step` (the TTR's trend and a_y filters),
:func:`service.ttr.predict_ttr` (the model-based TTR), and
:func:`service.model.centripetal_ay`, :func:`service.model.wheel_height`. What is
Python in the live chain is ported here line by line, the Python versions staying
the reference (tests/test_fast_pipeline.py holds the two equal, bit for bit):

* the observer's wrapper (:meth:`SlidingModeObserver.step`): the dt check, the
  restart after a gap (the rule itself called, :func:`service.estimator.gap_rule`),
  the start from the first complete measurement, the sub-step count
  (:func:`service.estimator.substeps_for`), the held a_y, the ``missing`` count and
  the validity;
* the pipeline's (:meth:`RolloverPipeline.step`): a divergence resets the observer and
  gives :meth:`Estimate.invalid`; the ``MISSING_CYCLES`` rule;
* the TTR's (:meth:`TtrPredictor.update`): the filters' start, the a_y rate
  extrapolation, the ``_far_from_rollover`` gate, the decimated and aged model TTR,
  the trend fallback (:meth:`LtrTrend.ttr`);
* the warning state machine (:meth:`WarningStateMachine.update`).

Python's ``min``/``max`` of two floats are written out (:func:`_pmin`, :func:`_pmax`)
so that ties and NaN pick the same operand as in Python.

Every setting is an argument (numba freezes module globals into its cache, which
does not notice a change in another module): the configs are packed into float
arrays by :mod:`service.analysis.fast_pipeline` at the indices below.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.estimator import gap_rule, substeps_for
from service.model import ITH, N_DOF, centripetal_ay, wheel_height
from service.observer import (
    UR,
    X1,
    YP,
    na_step,
    restart_keeping_vehicle,
    sane,
    smo_step,
)
from service.params import N_GROUPS, N_WHEELS
from service.trend import cv_kalman_step
from service.ttr import predict_ttr
from service.warning import N_LEVELS, confirmed_level, reset_confirmation

# integer state (ist)
I_STARTED, I_MISSING, I_RESTARTS, I_MISSING_RUN, I_DIVERGENCES = range(5)
I_TTR_CYCLE, I_TREND_STARTED, I_AY_STARTED, I_LEVEL = range(5, 9)
N_ISTATE = 9
# float state (fst)
F_AM, F_T_START, F_AY_RATE, F_MODEL_TTR, F_MODEL_T, F_T_ENTERED, F_UNSUPPORTED = range(7)
F_CONFIRM = 7  # N_LEVELS slots: WarningStateMachine.confirmation
N_FSTATE = F_CONFIRM + N_LEVELS
# observer settings (ocfg)
O_ROAD_BW, O_MAX_GAP, O_CONVERGE, O_SUBSTEPS, O_MISSING_CYCLES, O_G = range(6)
O_FORM = 6  # 0: the model form (smo_step), 1: the noise-aware form (na_step)
N_OCFG = 7
# TTR settings (tcfg)
(
    T_HORIZON,
    T_STEP,
    T_FINE,
    T_COARSE,
    T_MODEL_EVERY,
    T_AY_RATE_HOLD,
    T_AY_RATE_MAX,
    T_AY_EXTRAP,
    T_AY_LIMIT,
    T_TREND_SIGMAS,
    T_TREND_MIN_RATE,
    T_TREND_MIN_LTR,
    T_SCREEN_OVERSHOOT,
    T_SCREEN_LTR,
    T_LTR_PER_AY,
    T_TREND_PSD,
    T_TREND_R,
    T_AY_PSD,
    T_AY_R,
) = range(19)
N_TCFG = 19
# warning settings (wcfg): entry thresholds of levels 0..3 at 0..3 (|LTR|) and 4..7 (TTR),
# then the hystereses, the hold and release times and the code of "no critical axle"
W_LTR, W_TTR, W_LTR_HYST, W_TTR_HYST, W_MIN_HOLD, W_RELEASE, W_AXLE_NONE = 0, 4, 8, 9, 10, 11, 12
W_CONFIRM = 13
N_WCFG = 14
# per-cycle flags (flags)
FLAG_DIVERGED, FLAG_BAD_DT, FLAG_TTR_DIVERGED = 1, 2, 4
# the packed estimate of a cycle (smo_step's out): qd, qdd, fn, u, ltr_axles, q
OUT_QD, OUT_QDD, OUT_FN, OUT_U, OUT_LTR, OUT_Q = 0, 8, 16, 22, 28, 31


@njit(cache=True, inline="always")
def _pmin(a: float, b: float) -> float:
    """Python's min(a, b) of two floats (a unless b < a)."""
    return b if b < a else a


@njit(cache=True, inline="always")
def _pmax(a: float, b: float) -> float:
    """Python's max(a, b) of two floats (a unless b > a)."""
    return b if b > a else a


@njit(cache=True, inline="always")
def _all_finite(x: np.ndarray) -> bool:
    """Every entry of x finite (np.isfinite(x).all() without the temporary array)."""
    for v in x:  # noqa: SIM110 (all() of a generator does not compile)
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def _reset_observer(
    st: np.ndarray, pv: np.ndarray, ist: np.ndarray, fst: np.ndarray, keep_slow: bool
) -> None:
    """SlidingModeObserver.reset() (no x0); keep_slow: the restart after a gap, which
    keeps the state's rows from WM (the weighing, the spring rate's identification)."""
    if keep_slow:
        restart_keeping_vehicle(st)
    else:
        st[:] = 0.0
    pv[:] = 0.0
    ist[I_STARTED] = 0
    ist[I_MISSING] = 0
    fst[F_AM] = 0.0
    fst[F_T_START] = np.nan  # None


@njit(cache=True)
def _observer_step(
    t: float,
    y: np.ndarray,
    am: float,
    speed: float,
    fresh: bool,
    dt: float,
    st: np.ndarray,
    pv: np.ndarray,
    ist: np.ndarray,
    fst: np.ndarray,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    bounds: np.ndarray,
    ocfg: np.ndarray,
    out: np.ndarray,
) -> tuple[int, float, bool]:
    """SlidingModeObserver.step: writes the packed estimate into out (39,); returns
    (0 or the flag of the EstimationError it would raise, the vehicle LTR, valid)."""
    if not (dt > 0 and math.isfinite(dt)):
        return FLAG_BAD_DT, np.nan, False
    gap, dt = gap_rule(dt, ocfg[O_MAX_GAP])  # a gap: one nominal cycle
    if gap and ist[I_STARTED]:
        _reset_observer(st, pv, ist, fst, True)
        ist[I_RESTARTS] += 1
    finite_am = math.isfinite(am)
    if not ist[I_STARTED] and finite_am and _all_finite(y):
        sth = np.sin(y[ITH])
        for j in range(N_DOF):
            st[X1, j] = y[j]
            st[YP, j] = y[j]
        for i in range(N_WHEELS):  # the road under a static tyre
            st[UR, i] = wheel_height(w, i, y, sth)
        fst[F_AM] = am
        ist[I_STARTED] = 1
    if ist[I_STARTED] and math.isnan(fst[F_T_START]):
        fst[F_T_START] = t
    n_sub = 0
    if ist[I_STARTED]:  # ObserverGains.substeps_for
        n_sub = substeps_for(dt, int(ocfg[O_SUBSTEPS]))
    if ocfg[O_FORM] == 1.0:
        veh, complete = na_step(st, pv, y, fst[F_AM], am, speed, dt, n_sub, g, w, sc, out)
    else:
        veh, complete = smo_step(st, y, fst[F_AM], am, dt, n_sub, g, ocfg[O_ROAD_BW], w, sc, out)
    if not sane(st, bounds):
        return FLAG_DIVERGED, veh, False
    if ist[I_STARTED] and finite_am:
        fst[F_AM] = am
    if not complete:
        n_missing = 0 if finite_am else 1
        for j in range(N_DOF):
            if not np.isfinite(y[j]):
                n_missing += 1
        ist[I_MISSING] += n_missing
    t_start = fst[F_T_START]
    valid = (
        fresh
        and not math.isnan(t_start)
        and t - t_start >= ocfg[O_CONVERGE]
        and _all_finite(out[OUT_FN : OUT_FN + N_WHEELS])
    )
    return 0, veh, valid


@njit(cache=True)
def _filter_update(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, dt: float, psd: float, r: float, started: int
) -> int:
    """TrendFilter.update: the first call with a finite entry initialises the values;
    returns ``started``."""
    if not started:
        any_ok = False
        for k in range(z.shape[0]):
            ok = np.isfinite(z[k])
            any_ok = any_ok or ok
            x[k, 0] = z[k] if ok else 0.0
        return 1 if any_ok else 0
    cv_kalman_step(x, p, z, dt, psd, r)
    return 1


@njit(cache=True)
def _extrapolation_rate(ay: float, ist: np.ndarray, fst: np.ndarray, tcfg: np.ndarray) -> float:
    """TtrPredictor.extrapolation_rate [m/s³]."""
    if not tcfg[T_AY_RATE_HOLD] or not ist[I_AY_STARTED]:
        return 0.0
    rate = fst[F_AY_RATE]
    if ay * rate <= 0.0:
        return 0.0
    return _pmax(-tcfg[T_AY_RATE_MAX], _pmin(tcfg[T_AY_RATE_MAX], rate))


@njit(cache=True)
def _far_from_rollover(
    ltr: np.ndarray, ay: float, ist: np.ndarray, fst: np.ndarray, tcfg: np.ndarray
) -> bool:
    """TtrPredictor._far_from_rollover."""
    if tcfg[T_SCREEN_OVERSHOOT] <= 0.0:
        return False
    top = -np.inf
    for j in range(N_GROUPS):
        mag = abs(ltr[j])
        if not mag < tcfg[T_SCREEN_LTR]:
            return False
        top = _pmax(top, mag)
    rate = abs(_extrapolation_rate(ay, ist, fst, tcfg))
    reach = _pmin(tcfg[T_AY_LIMIT], abs(ay) + rate * tcfg[T_AY_EXTRAP])
    return tcfg[T_SCREEN_OVERSHOOT] * (top + reach * tcfg[T_LTR_PER_AY]) < 1.0


@njit(cache=True)
def _trend_ttr(x: np.ndarray, p: np.ndarray, started: int, tcfg: np.ndarray) -> float:
    """LtrTrend.ttr [s] (inf: no significant rise reaches 1 in the horizon)."""
    if not started:
        return np.inf
    best = np.inf
    for j in range(N_GROUPS):
        lv = x[j, 0]
        mag = abs(lv)
        if mag >= 1.0:
            return 0.0
        if mag < tcfg[T_TREND_MIN_LTR]:
            continue
        rise = math.copysign(1.0, lv) * x[j, 1]
        if rise > _pmax(tcfg[T_TREND_SIGMAS] * math.sqrt(p[j, 1, 1]), tcfg[T_TREND_MIN_RATE]):
            best = _pmin(best, (1.0 - mag) / rise)
    return best if best < tcfg[T_HORIZON] else np.inf


@njit(cache=True)
def _ttr_update(
    t: float,
    est: np.ndarray,
    valid: bool,
    ay: float,
    dt: float,
    ist: np.ndarray,
    fst: np.ndarray,
    trend_x: np.ndarray,
    trend_p: np.ndarray,
    ay_x: np.ndarray,
    ay_p: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    tcfg: np.ndarray,
    work: np.ndarray,
) -> tuple[float, bool]:
    """TtrPredictor.update: the TTR [s] (≥ horizon: none) and whether the model run
    diverged (the Python logs a warning). est: the packed estimate (39,); work (3, 8):
    scratch for q, q̇, û.

    The estimate's û is always the road held (TtrPredictor._road's first case): the
    SMO's û is finite whenever its estimate is valid (finite F̂n, the held finite q).
    """
    ltr = est[OUT_LTR : OUT_LTR + N_GROUPS]
    ist[I_TREND_STARTED] = _filter_update(
        trend_x, trend_p, ltr, dt, tcfg[T_TREND_PSD], tcfg[T_TREND_R], ist[I_TREND_STARTED]
    )
    z = work[2, N_WHEELS:]  # one entry
    z[0] = ay
    ist[I_AY_STARTED] = _filter_update(
        ay_x, ay_p, z[:1], dt, tcfg[T_AY_PSD], tcfg[T_AY_R], ist[I_AY_STARTED]
    )
    if ist[I_AY_STARTED]:
        fst[F_AY_RATE] = ay_x[0, 1]
    ay_now = ay_x[0, 0] if ist[I_AY_STARTED] else ay
    q, qd, u = work[0], work[1], work[2, :N_WHEELS]
    q[:] = est[OUT_Q : OUT_Q + N_DOF]
    qd[:] = est[OUT_QD : OUT_QD + N_DOF]
    usable = valid and math.isfinite(ay_now) and _all_finite(q) and _all_finite(qd)
    result = np.nan
    diverged = False
    if usable and _far_from_rollover(ltr, ay_now, ist, fst, tcfg):
        result = np.inf
        fst[F_MODEL_TTR], fst[F_MODEL_T] = result, t
    elif usable:
        if ist[I_TTR_CYCLE] % int(tcfg[T_MODEL_EVERY]) == 0 or not math.isfinite(fst[F_MODEL_T]):
            u[:] = est[OUT_U : OUT_U + N_WHEELS]
            result = predict_ttr(
                q,
                qd,
                u,
                ay_now,
                _extrapolation_rate(ay_now, ist, fst, tcfg),
                tcfg[T_AY_EXTRAP],
                tcfg[T_AY_LIMIT],
                tcfg[T_HORIZON],
                tcfg[T_STEP],
                tcfg[T_FINE],
                tcfg[T_COARSE],
                w,
                sc,
            )
            if math.isfinite(result) or math.isinf(result):
                fst[F_MODEL_TTR], fst[F_MODEL_T] = result, t
            else:
                fst[F_MODEL_T] = np.nan
                diverged = True
        elif math.isfinite(fst[F_MODEL_T]):
            result = _pmax(0.0, fst[F_MODEL_TTR] - (t - fst[F_MODEL_T]))
    else:
        fst[F_MODEL_T] = np.nan
    ist[I_TTR_CYCLE] += 1
    if math.isnan(result):
        result = _trend_ttr(trend_x, trend_p, ist[I_TREND_STARTED], tcfg)
    return result, diverged


@njit(cache=True)
def _level_of(mag: float, ttr: float, wcfg: np.ndarray, ltr_off: float, ttr_gain: float) -> int:
    """Highest level L (3..1) with |LTR| ≥ λ_L − ltr_off or TTR ≤ τ_L·ttr_gain, else 0:
    WarningStateMachine._demanded (0, 1) and _supported (hysteresis, 1 + h_τ)."""
    for lv in range(3, 0, -1):
        if mag >= wcfg[W_LTR + lv] - ltr_off or ttr <= wcfg[W_TTR + lv] * ttr_gain:
            return lv
    return 0


@njit(cache=True)
def _warning_update(
    t: float,
    ltr: np.ndarray,
    ttr: float,
    valid: bool,
    ist: np.ndarray,
    fst: np.ndarray,
    wcfg: np.ndarray,
    horizon: float,
) -> int:
    """WarningStateMachine.update: the new level (in ist); returns the critical axle.
    ttr: the predictor's TTR [s], none at or beyond the horizon."""
    finite_any = False
    for j in range(N_GROUPS):
        finite_any = finite_any or np.isfinite(ltr[j])
    if not valid or not finite_any:
        ist[I_LEVEL] = 0
        fst[F_T_ENTERED] = -np.inf
        fst[F_UNSUPPORTED] = np.inf
        reset_confirmation(fst[F_CONFIRM : F_CONFIRM + N_LEVELS])
        return int(wcfg[W_AXLE_NONE])
    axle = 0
    mag = -np.inf
    for j in range(N_GROUPS):  # an airborne group (NaN) in a valid estimate: |LTR| 1
        m = abs(ltr[j]) if np.isfinite(ltr[j]) else 1.0
        if m > mag:  # np.argmax: the first of equal maxima
            mag, axle = m, j
    tt = _pmax(0.0, ttr) if ttr < horizon and math.isfinite(ttr) else np.inf
    up = confirmed_level(
        t, _level_of(mag, tt, wcfg, 0.0, 1.0), fst[F_CONFIRM : F_CONFIRM + N_LEVELS],
        wcfg[W_CONFIRM],
    )  # fmt: skip
    down = _level_of(mag, tt, wcfg, wcfg[W_LTR_HYST], 1.0 + wcfg[W_TTR_HYST])
    level = ist[I_LEVEL]
    if up > level:
        ist[I_LEVEL] = up
        fst[F_T_ENTERED] = t
        fst[F_UNSUPPORTED] = np.inf
    elif down >= level:
        fst[F_UNSUPPORTED] = np.inf
    else:
        fst[F_UNSUPPORTED] = _pmin(fst[F_UNSUPPORTED], t)
        if t - fst[F_T_ENTERED] >= wcfg[W_MIN_HOLD] and t - fst[F_UNSUPPORTED] >= wcfg[W_RELEASE]:
            ist[I_LEVEL] = max(down, up)
            fst[F_T_ENTERED] = t
            fst[F_UNSUPPORTED] = np.inf
    return axle


@njit(cache=True)
def run_block(
    t: np.ndarray,
    q: np.ndarray,
    ay_meas: np.ndarray,
    speed: np.ndarray,
    fresh: np.ndarray,
    dt: np.ndarray,
    st: np.ndarray,
    pv: np.ndarray,
    ist: np.ndarray,
    fst: np.ndarray,
    trend_x: np.ndarray,
    trend_p: np.ndarray,
    ay_x: np.ndarray,
    ay_p: np.ndarray,
    g: np.ndarray,
    w_obs: np.ndarray,
    sc_obs: np.ndarray,
    bounds: np.ndarray,
    ocfg: np.ndarray,
    w_ttr: np.ndarray,
    sc_ttr: np.ndarray,
    tcfg: np.ndarray,
    wcfg: np.ndarray,
    est: np.ndarray,
    veh: np.ndarray,
    valid: np.ndarray,
    ttr: np.ndarray,
    level: np.ndarray,
    axle: np.ndarray,
    flags: np.ndarray,
    div_x1: np.ndarray,
) -> None:
    """RolloverPipeline("smo").step for each of n cycles, state carried in place.

    Inputs (n,): t [s], ay_meas [m/s²], speed [m/s], fresh, dt [s]; q (n, 8) [m, m,
    rad]. State: st (N_ST, 8) the observer's packed state, pv its preview state
    (:mod:`service.preview`), ist (N_ISTATE,), fst (N_FSTATE,), the TTR's
    trend filter trend_x (3, 2), trend_p (3, 2, 2) and a_y filter ay_x (1, 2),
    ay_p (1, 2, 2). Settings: g the observer's gain table (its form's), w_obs, sc_obs its
    model, bounds (8,) Q_BOUNDS, ocfg, tcfg, wcfg (indices above), w_ttr, sc_ttr the
    TTR's model. Out (n rows): est (n, 39) smo_step's packed estimate (q, or
    Estimate.invalid's on a divergence), veh the vehicle LTR, valid, ttr [s] (NaN:
    none), level, axle, flags (FLAG_*), div_x1 (n, 8) q̂ at a divergence (other rows
    untouched).
    """
    work = np.empty((3, N_DOF))
    missing_cycles = int(ocfg[O_MISSING_CYCLES])
    for k in range(t.shape[0]):
        tk, yk, amk, row = t[k], q[k], ay_meas[k], est[k]
        status, vk, ok = _observer_step(
            tk,
            yk,
            amk,
            speed[k],
            fresh[k],
            dt[k],
            st,
            pv,
            ist,
            fst,
            g,
            w_obs,
            sc_obs,
            bounds,
            ocfg,
            row,
        )
        flag = status
        if status:  # the pipeline: count, reset the estimator, report Estimate.invalid
            if status == FLAG_DIVERGED:
                div_x1[k] = st[X1]
            ist[I_DIVERGENCES] += 1
            _reset_observer(st, pv, ist, fst, False)
            row[:] = np.nan
            row[OUT_Q : OUT_Q + N_DOF] = yk
            vk, ok = np.nan, False
        if _all_finite(yk) and math.isfinite(amk):  # the MISSING_CYCLES rule
            ist[I_MISSING_RUN] = 0
        else:
            ist[I_MISSING_RUN] += 1
            if ist[I_MISSING_RUN] >= missing_cycles:
                ok = False
        # Measurement.lateral_acceleration
        th = yk[ITH]
        ay = amk if not math.isfinite(th) else centripetal_ay(amk, th, ocfg[O_G])
        tk_ttr, ttr_diverged = _ttr_update(
            tk,
            row,
            ok,
            ay,
            dt[k],
            ist,
            fst,
            trend_x,
            trend_p,
            ay_x,
            ay_p,
            w_ttr,
            sc_ttr,
            tcfg,
            work,
        )
        if ttr_diverged:
            flag |= FLAG_TTR_DIVERGED
        horizon = tcfg[T_HORIZON]
        axle[k] = _warning_update(
            tk, row[OUT_LTR : OUT_LTR + N_GROUPS], tk_ttr, ok, ist, fst, wcfg, horizon
        )
        level[k] = ist[I_LEVEL]
        veh[k] = vk
        valid[k] = ok
        ttr[k] = tk_ttr if tk_ttr < horizon else np.nan
        flags[k] = flag
