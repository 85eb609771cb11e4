"""The per-cycle chain of the service: estimator → time-to-rollover → warning level.

One object, one call per closed sensor cycle (:class:`service.chain.cycle.Cycle`: its
measurement and dt); the onboard service, ``eval`` and ``analyze`` all run this same
chain, with any registered estimator. Its rules are compiled functions of the modules
that own them (:func:`service.estimation.observer.cycle.observer_cycle`,
:func:`service.estimation.ttr.ttr_update`,
:func:`service.estimation.warning.warning_update`) joined here by :func:`decide` and, for the
sliding mode observer over a block of cycles, :func:`run_block`: filterpy's
``batch_filter`` looping over its own ``predict``/``update``. :meth:`RolloverPipeline.step`
calls them one cycle at a time, :meth:`RolloverPipeline.run` over a block (``analyze``):
the same functions on the same state, so a block equals its cycles.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from service.errors import EstimationError
from service.estimation.estimator import Estimate, Estimator, Measurement, make_estimator
from service.estimation.observer.cycle import (
    FAILED_DIVERGED,
    FAILED_DT,
    ObserverCycle,
    failure_message,
    observer_cycle,
    observer_reset,
)
from service.estimation.observer.layout import N_OUT, S_FN, S_LTR, S_Q, S_QD, S_QDD, S_U, X1
from service.estimation.ttr import TtrPredictor, ttr_reset, ttr_update
from service.estimation.warning import (
    WS_LEVEL,
    WarningEvent,
    WarningState,
    WarningStateMachine,
    warning_reset,
    warning_update,
)
from service.jit import all_finite, as_vector
from service.vehicle.model import ITH, N_DOF, centripetal_ay
from service.vehicle.params import N_GROUPS, N_WHEELS, Vehicle

log = logging.getLogger(__name__)

MISSING_CYCLES = 3
"""Cycles in a row with a measured signal missing after which the estimate is invalid
(one or two are dropped frames, predicted through; more is a sensor reporting "not
available" or "error", held by the estimators at its last value)."""
ERROR_LOG_EVERY_S = 10.0
"""Rate limit of the estimator-failure log in the real-time loop [s]."""
PS_MISSING_RUN, PS_DIVERGENCES = range(2)
"""Fields of the pipeline's own state (N_PS,) float64: cycles in a row with a measured
signal missing (NaN in q or the IMU's a_y), cycles whose estimator step failed."""
N_PS = 2
FLAG_TTR_DIVERGED = 4
""":func:`run_block`'s per-cycle flag of the model TTR's divergence, beside the
observer's failures (FAILED_DT, FAILED_DIVERGED: bits 1 and 2)."""
KIND_STEP, KIND_SILENT, KIND_RESTART = 0, 1, 2
"""What a row of :meth:`RolloverPipeline.run` is: a cycle (:meth:`~RolloverPipeline.step`),
a silent cycle (:meth:`~RolloverPipeline.silent`: no cycle for the service's silence
time), a cycle after the frames' clock stepped back (:meth:`~RolloverPipeline.reset`,
then the step)."""


@dataclass
class CycleResult:
    """What one cycle produced: the estimate, the TTR [s] (None: none in the
    horizon), the warning state, and whether the estimator diverged in this cycle
    (it raised :class:`~service.errors.EstimationError` and was reset; the estimate
    is invalid; the service raises the DM1 "observer divergence" code)."""

    estimate: Estimate
    ttr: float | None
    warning: WarningState
    diverged: bool = False


@dataclass
class PipelineArrays:
    """Per-cycle results of n cycles, as :meth:`RolloverPipeline.step`'s CycleResults
    give them.

    q, qd, qdd (n, 8) [m, m/s, m/s² / rad, rad/s, rad/s²] (Estimate fields; q is the
    measurement the observer held, or the raw one on a divergence); fn (n, 6) [N];
    ltr_axles (n, 3), ltr_vehicle (n,) [-]; u (n, 6) [m]; valid (n,) (after the
    MISSING_CYCLES rule, as ``CycleResult.estimate.valid``); ttr (n,) [s], NaN where
    ``CycleResult.ttr`` is None; level, axle (n,) int8 (``WarningState``); diverged
    (n,) ``CycleResult.diverged``. The estimate columns are views of one (n, 39) array.
    """

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    fn: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: np.ndarray
    u: np.ndarray
    valid: np.ndarray
    ttr: np.ndarray
    level: np.ndarray
    axle: np.ndarray
    diverged: np.ndarray


@njit(cache=True)
def failed_estimate(ps: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
    """The rule for a cycle whose estimator failed (diverged, or a dt that is not a
    number): counted, and the estimate of a cycle with none written into out (N_OUT,):
    every figure NaN, q the measurement y (8,). The caller resets the estimator."""
    ps[PS_DIVERGENCES] += 1
    out[:] = np.nan
    out[S_Q] = y


@njit(cache=True)
def decide(
    t: float,
    y: np.ndarray,
    am: float,
    dt: float,
    q: np.ndarray,
    qd: np.ndarray,
    u: np.ndarray,
    fn: np.ndarray,
    ltr: np.ndarray,
    valid: bool,
    ps: np.ndarray,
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
    ws: np.ndarray,
    wc: np.ndarray,
    g: float,
) -> tuple[bool, float, int, int, bool]:
    """What follows the estimator in one cycle: the MISSING_CYCLES rule, the TTR
    (:func:`~service.estimation.ttr.ttr_update`) and the warning
    (:func:`~service.estimation.warning.warning_update`).

    t [s]; y (8,), am: the measurement [m, m, rad] and the IMU's lateral specific force
    [m/s²] (NaN: missing); dt [s]; q, qd (8,), u, fn (6,), ltr (3,), valid: the
    estimate; ps: the pipeline's state (PS_*); tt … tc: the TTR predictor's state,
    model and settings (``TtrPredictor.arrays``, ``.settings``); ws, wc: the warning
    state machine's state and settings; g [m/s²].

    Returns (the estimate's validity after the missing rule, the TTR [s] (inf: none in
    the horizon), the critical axle, what answered the TTR (RAN_*), whether the model
    TTR diverged).
    """
    # a needed signal "not available" (SNA in a fresh frame) is held by the
    # estimators; held for long, the estimate no longer measures the vehicle
    if all_finite(y) and math.isfinite(am):
        ps[PS_MISSING_RUN] = 0.0
    else:
        ps[PS_MISSING_RUN] += 1
        if ps[PS_MISSING_RUN] >= MISSING_CYCLES:
            valid = False
    # the centripetal a_y (Measurement.lateral_acceleration); NaN when the IMU sample is
    # missing: the TTR's a_y filter predicts through it
    th = y[ITH]
    ay = am if not math.isfinite(th) else centripetal_ay(am, th, g)
    ttr, ran, ttr_diverged = ttr_update(
        t, q, qd, u, fn, ltr, valid, ay, dt, tt,
        trend_x, trend_p, trend_on, ay_x, ay_p, ay_on, w, sc, tc,
    )  # fmt: skip
    axle = warning_update(t, ltr, ttr, valid, ws, wc)
    return valid, ttr, axle, ran, ttr_diverged


@njit(cache=True)
def decision_reset(
    ps: np.ndarray,
    tt: np.ndarray,
    trend_x: np.ndarray,
    trend_p: np.ndarray,
    trend_on: np.ndarray,
    ay_x: np.ndarray,
    ay_p: np.ndarray,
    ay_on: np.ndarray,
    p0: np.ndarray,
    ws: np.ndarray,
) -> None:
    """Start what follows the estimator over: the missing run, the TTR predictor
    (:func:`~service.estimation.ttr.ttr_reset`; p0 its filters' initial covariances) and the warning
    state machine."""
    ps[PS_MISSING_RUN] = 0.0
    ttr_reset(tt, trend_x, trend_p, trend_on, ay_x, ay_p, ay_on, p0)
    warning_reset(ws)


@njit(cache=True)
def silent_decision(t: float, ws: np.ndarray, wc: np.ndarray, out: np.ndarray) -> int:
    """A silent cycle at t [s] (no cycle for the service's silence time): no estimate
    (out (N_OUT,) all NaN), the warning suppressed as for an invalid estimate (level
    None, sensor fault); the estimator and the TTR are not stepped. Returns the axle
    (none)."""
    out[:] = np.nan
    return warning_update(t, out[S_LTR], np.inf, False, ws, wc)


@njit(cache=True)
def run_block(
    t: np.ndarray,
    q: np.ndarray,
    ay_meas: np.ndarray,
    speed: np.ndarray,
    fresh: np.ndarray,
    dt: np.ndarray,
    kind: np.ndarray,
    st: np.ndarray,
    pv: np.ndarray,
    ob: np.ndarray,
    gt: np.ndarray,
    w_obs: np.ndarray,
    sc_obs: np.ndarray,
    oc: np.ndarray,
    ps: np.ndarray,
    tt: np.ndarray,
    trend_x: np.ndarray,
    trend_p: np.ndarray,
    trend_on: np.ndarray,
    ay_x: np.ndarray,
    ay_p: np.ndarray,
    ay_on: np.ndarray,
    w_ttr: np.ndarray,
    sc_ttr: np.ndarray,
    tc: np.ndarray,
    p0: np.ndarray,
    ws: np.ndarray,
    wc: np.ndarray,
    g: float,
    est: np.ndarray,
    veh: np.ndarray,
    valid: np.ndarray,
    ttr: np.ndarray,
    level: np.ndarray,
    axle: np.ndarray,
    flags: np.ndarray,
    div_x1: np.ndarray,
) -> None:
    """:meth:`RolloverPipeline.step` with the sliding mode observer for each of n cycles:
    :func:`~service.estimation.observer.cycle.observer_cycle`, on a failure :func:`failed_estimate`
    and
    the observer's reset, then :func:`decide`; state carried in place.

    Inputs (n,): t [s], ay_meas [m/s²], speed [m/s] (NaN: none or stale), fresh, dt [s],
    kind (KIND_*: a silent row is :func:`silent_decision`, a restart resets the observer
    and :func:`decision_reset` first); q (n, 8) [m, m, rad]. State and settings: the
    observer's (st … oc: ``ObserverCycle.arrays``, ``.settings``), the pipeline's
    ps, then :func:`decide`'s and p0 (``TtrPredictor.p0``). Out (n rows): est (n, N_OUT)
    the packed estimate, veh the vehicle LTR, valid, ttr [s] (NaN: none), level, axle,
    flags (FAILED_* | FLAG_TTR_DIVERGED), div_x1 (n, 8) q̂ at a divergence (other rows untouched).
    """
    for k in range(t.shape[0]):
        yk, row = q[k], est[k]
        if kind[k] == KIND_SILENT:
            axle[k] = silent_decision(t[k], ws, wc, row)
            level[k], veh[k], valid[k], ttr[k], flags[k] = ws[WS_LEVEL], np.nan, False, np.nan, 0
            continue
        if kind[k] == KIND_RESTART:
            observer_reset(st, pv, ob, False)
            decision_reset(ps, tt, trend_x, trend_p, trend_on, ay_x, ay_p, ay_on, p0, ws)
        failed, vk, ok = observer_cycle(
            t[k], yk, ay_meas[k], speed[k], fresh[k], dt[k], st, pv, ob, gt, w_obs, sc_obs, oc, row
        )
        if failed:
            if failed == FAILED_DIVERGED:
                div_x1[k] = st[X1]
            failed_estimate(ps, yk, row)
            observer_reset(st, pv, ob, False)
            vk, ok = np.nan, False
        ok, tk, ak, _, ttr_diverged = decide(
            t[k], yk, ay_meas[k], dt[k],
            row[S_Q], row[S_QD], row[S_U], row[S_FN], row[S_LTR], ok,
            ps, tt, trend_x, trend_p, trend_on, ay_x, ay_p, ay_on, w_ttr, sc_ttr, tc, ws, wc, g,
        )  # fmt: skip
        level[k] = ws[WS_LEVEL]
        axle[k] = ak
        veh[k] = vk
        valid[k] = ok
        ttr[k] = tk if math.isfinite(tk) else np.nan
        flags[k] = failed | (FLAG_TTR_DIVERGED if ttr_diverged else 0)


def _column(name: str, x: object, n: int, dtype: type, width: int = 0) -> np.ndarray:
    """x as a C-contiguous (n,) or (n, width) array; EstimationError naming it otherwise."""
    a = np.ascontiguousarray(x, dtype=dtype)
    shape = (n, width) if width else (n,)
    if a.shape != shape:
        raise EstimationError(f"pipeline block: {name} must have shape {shape}, got {a.shape}")
    return a


class RolloverPipeline:
    """Estimator, TTR predictor and warning state machine of one vehicle.

    vehicle: the nominal parameter set; estimator: a registered name (``smo``,
    ``ukf``, ``naive``) or an instance; on_event: called on each level change;
    ttr_horizon_s: the TTR predictor's horizon [s] (default: ``[warning.ttr]``'s;
    ``analyze``, which reports no TTR, predicts only as far as the levels need:
    :func:`service.estimation.ttr.warning_horizon_s`).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        estimator: str | Estimator = "smo",
        *,
        on_event: Callable[[WarningEvent], None] | None = None,
        ttr_horizon_s: float | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.estimator = (
            make_estimator(estimator, vehicle) if isinstance(estimator, str) else estimator
        )
        self.ttr = TtrPredictor(vehicle, ttr_horizon_s)
        self.warning = WarningStateMachine.from_vehicle(vehicle, on_event=on_event)
        self.cycles = 0
        self.state = np.zeros(N_PS)
        """The pipeline's own state (fields PS_*)."""
        self._error_logged_t = -math.inf
        self.busy_s = {"estimator": 0.0, "decision": 0.0}
        """Wall time spent in each stage since construction [s] (cost per cycle): the
        estimator's step and what follows it (:func:`decide`: TTR and warning) in
        :meth:`step`; ``block``, once :meth:`run` has run, the whole chain there."""

    @property
    def missing_run(self) -> int:
        """Cycles in a row with a measured signal missing (NaN in q or the IMU's a_y)."""
        return int(self.state[PS_MISSING_RUN])

    @property
    def divergences(self) -> int:
        """Cycles whose estimator step raised EstimationError (diverged, and was reset)."""
        return int(self.state[PS_DIVERGENCES])

    @property
    def errors(self) -> int:
        """The former name of :attr:`divergences` (service/onboard/runtime.py still reads it)."""
        return self.divergences

    def reset(self) -> None:
        """Start over (estimator state, filters, warning level): after the frames' clock
        stepped back, the estimators' timers count on frame time."""
        self.estimator.reset()
        ttr = self.ttr
        decision_reset(self.state, *ttr.arrays[:7], ttr.p0, self.warning.state)
        ttr.forget_source()

    def _failed(self, t: float, why: str) -> None:
        """Log an estimator failure at t [s], rate-limited."""
        if t >= self._error_logged_t + ERROR_LOG_EVERY_S:
            self._error_logged_t = t
            log.error(
                "%s: %s; estimator reset (repeats silenced for %.0f s)",
                self.estimator.name,
                why,
                ERROR_LOG_EVERY_S,
            )

    def silent(self, t: float) -> CycleResult:
        """A silent cycle at t [s] (:func:`silent_decision`): no estimate, no warning (the
        sensor-fault state), nothing stepped; its warning event, if the level drops."""
        out = np.empty(N_OUT)
        axle = silent_decision(t, self.warning.state, self.warning.settings, out)
        est = Estimate.invalid(Measurement(t, out[S_Q], math.nan))
        nan3 = out[S_LTR]
        return CycleResult(est, None, self.warning.state_of(t, nan3, None, axle, math.nan))

    def step(self, m: Measurement, dt: float, *, restart: bool = False) -> CycleResult:
        """One sensor cycle of length dt [s] (:attr:`service.chain.cycle.Cycle.dt`); restart:
        start over first (:meth:`reset`; :attr:`service.chain.cycle.Cycle.restart`: the frames'
        clock stepped back)."""
        if restart:
            self.reset()
        t0 = time.perf_counter()
        diverged = False
        try:
            est = self.estimator.step(m, dt)
        except EstimationError as exc:  # e.g. a diverged filter: start over, report invalid
            self._failed(m.t, str(exc))
            diverged = True
            self.estimator.reset()
            out = np.empty(N_OUT)
            y = np.ascontiguousarray(m.q, dtype=float)
            failed_estimate(self.state, y, out)
            est = Estimate(
                m.t, out[S_Q], out[S_QD], out[S_QDD], out[S_FN], out[S_LTR], math.nan, out[S_U],
                False,
            )  # fmt: skip
        t1 = time.perf_counter()
        ltr = as_vector(est.ltr_axles, N_GROUPS)
        est.valid, ttr, axle, ran, ttr_diverged = decide(
            m.t, as_vector(m.q, N_DOF), m.ay_meas, dt,
            as_vector(est.q, N_DOF), as_vector(est.qd, N_DOF), as_vector(est.u, N_WHEELS),
            as_vector(est.fn, N_WHEELS), ltr, est.valid,
            self.state, *self.ttr.arrays, self.ttr.settings,
            self.warning.state, self.warning.settings, self.vehicle.g,
        )  # fmt: skip
        t2 = time.perf_counter()
        self.ttr.noted(m.t, ran, ttr_diverged, t2 - t1)
        ttr_out = ttr if math.isfinite(ttr) else None
        state = self.warning.state_of(m.t, ltr, ttr_out, axle, est.ltr_vehicle)
        busy = self.busy_s
        busy["estimator"] += t1 - t0
        busy["decision"] += time.perf_counter() - t1
        self.cycles += 1
        return CycleResult(est, ttr_out, state, diverged)

    def run(
        self,
        t: np.ndarray,
        q: np.ndarray,
        ay_meas: np.ndarray,
        speed: np.ndarray,
        fresh: np.ndarray,
        dt: np.ndarray,
        kind: np.ndarray | None = None,
    ) -> PipelineArrays:
        """:meth:`step` over a block of n cycles in one compiled call (:func:`run_block`),
        on this pipeline's own state: a drive may be cut into blocks anywhere, and
        blocks and single steps may follow one another. Only with the estimators on
        the observer's cycle (the sliding mode observer, the road-state Kalman filter).

        t (n,) [s]; q (n, 8) [m, m, rad] (NaN: missing); ay_meas (n,) the IMU's lateral
        specific force [m/s²]; speed (n,) [m/s] (the road-state Kalman filter's wheelbase
        preview reads it; NaN: none, or stale: ``service.estimation.inputs.fresh_speed``); fresh
        (n,) bool; dt (n,) [s]; kind (n,) KIND_* (default: every row a cycle). Raises
        :class:`EstimationError` for arrays of the wrong shape or another estimator; a
        failure of the observer is counted, reset and logged (rate-limited) as
        :meth:`step` does.
        """
        obs = self.estimator
        if not isinstance(obs, ObserverCycle):
            raise EstimationError(
                f"pipeline block: only the smo and the kf run in blocks, not {obs.name}"
            )
        t0 = time.perf_counter()
        t = np.ascontiguousarray(t, dtype=float)
        if t.ndim != 1:
            raise EstimationError(f"pipeline block: t must be one-dimensional, got {t.shape}")
        n = t.shape[0]
        q = _column("q", q, n, float, N_DOF)
        ay_meas = _column("ay_meas", ay_meas, n, float)
        speed = _column("speed", speed, n, float)
        fresh = _column("fresh", fresh, n, bool)
        dt = _column("dt", dt, n, float)
        kind = np.zeros(n, np.int8) if kind is None else _column("kind", kind, n, np.int8)
        est = np.empty((n, N_OUT))
        veh, ttr = np.empty(n), np.empty(n)
        valid = np.empty(n, bool)
        level, axle, flags = np.empty(n, np.int8), np.empty(n, np.int8), np.empty(n, np.int8)
        div_x1 = np.empty((n, N_DOF))
        run_block(
            t, q, ay_meas, speed, fresh, dt, kind,
            *obs.arrays, obs.settings, self.state,
            *self.ttr.arrays, self.ttr.settings, self.ttr.p0,
            self.warning.state, self.warning.settings,
            self.vehicle.g, est, veh, valid, ttr, level, axle, flags, div_x1,
        )  # fmt: skip
        for i in np.flatnonzero(flags).tolist():  # the logs step writes, rate-limited
            ti, f = float(t[i]), int(flags[i])
            failed = f & (FAILED_DT | FAILED_DIVERGED)
            if failed:
                self._failed(ti, failure_message(failed, ti, float(dt[i]), div_x1[i], obs.name))
            if f & FLAG_TTR_DIVERGED:
                self.ttr.diverged_at(ti)
        self.cycles += int(np.count_nonzero(kind != KIND_SILENT))
        self.warning.reported = self.warning.level  # the rows carry the block's levels
        self.busy_s["block"] = self.busy_s.get("block", 0.0) + time.perf_counter() - t0
        return PipelineArrays(
            q=est[:, S_Q],
            qd=est[:, S_QD],
            qdd=est[:, S_QDD],
            fn=est[:, S_FN],
            ltr_axles=est[:, S_LTR],
            ltr_vehicle=veh,
            u=est[:, S_U],
            valid=valid,
            ttr=ttr,
            level=level,
            axle=axle,
            diverged=(flags & (FAILED_DT | FAILED_DIVERGED)) != 0,
        )

    def cost_us(self) -> dict[str, float]:
        """Mean wall time per cycle of each stage so far [µs]."""
        n = max(self.cycles, 1)
        return {k: v / n * 1e6 for k, v in self.busy_s.items()}
