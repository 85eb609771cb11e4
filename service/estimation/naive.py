"""The naive estimate: static load minus suspension force, no dynamics (a baseline).

The wheel's own Newton equation (MODEL.md §3, row q_i) reads
mu_i·z̈_w,i = Fs_i + ΔFt_i, so Fn_i = Fc_i + s_i·ΔFgeo_j + mu_i·z̈_w,i − Fs_i
(MODEL.md §5). The naive estimate drops the unsprung inertial force mu_i·z̈_w,i::

    F̂n_i = max(0, Fc_i + s_i·ΔFgeo_j(a_y) − F̂s_i),   F̂s_i = ks_i·q_i + cs_i·q̇_i + Farb_i

with the measured q, the measured a_y (:meth:`Measurement.lateral_acceleration`)
and q̇ from a first-order filtered finite difference of the measured q,
τ·dq̇/dt + q̇ = dq/dt discretised exactly for a piecewise-linear q:
q̇_k = a·q̇_{k−1} + (1 − a)·(q_k − q_{k−1})/dt, a = exp(−dt/τ).

One compiled call per cycle (its cost: ``rollover bench``'s ``naive_step_us``). It is exact at
rest and in a quasi-static manoeuvre (to the plant's spring and
damper refinements, which it does not know), and its error on a rough road is the
unsprung inertial force mu_i·z̈_w,i plus the damper error of the q̇ estimate: a
bound on what a model-based estimator must beat. It has no road estimate (u is
NaN) and no accelerations (q̈ is NaN).

A missing entry (NaN) holds that coordinate's last value and its q̇ (the protocol's
predict-through); the estimate is ``valid = False`` while the measurement is not
fresh and for the first ``warmup`` cycles (the filter settling, 3·τ).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.errors import EstimationError
from service.estimation.estimator import MOTION_INPUTS, Estimate, Measurement, gap_rule
from service.estimation.observer.gains import ObserverGains
from service.vehicle.model import (
    ARB,
    CS_BOUND,
    FC,
    GEO,
    KS,
    N_DOF,
    PARTNER,
    S,
    ltr_into,
    model_arrays,
)
from service.vehicle.params import N_WHEELS, Vehicle

DEFAULT_TAU_S = 0.005
"""Time constant of the q̇ filter [s]. With 0.2 mm level noise at 100 Hz the raw
difference has σ = 0.03 m/s (1.3 kN through a trailer damper), but on a rough road
the filter's lag costs more than its smoothing gains (the error grows with τ on
``straight-iso-c`` and hardly moves in ``steady-turn``; the sweep is in
docs/studies.md). 5 ms keeps a filter (a = e^(−2)) at a small cost."""


@njit(cache=True)
def _naive_cycle(
    z: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    seen: np.ndarray,
    a: float,
    dt: float,
    ay: float,
    fc: np.ndarray,
    geo: np.ndarray,
    ks: np.ndarray,
    cs: np.ndarray,
    arb: np.ndarray,
    partner: np.ndarray,
    fn: np.ndarray,
    axles: np.ndarray,
) -> tuple[float, int]:
    """One cycle in place: q (8,) and q̇ (8,) updated from z (8,), NaN = missing (held);
    seen (8,) marks the coordinates with a previous value to difference from. F̂n into
    fn (6,) [N], LTR into axles (3,); returns (vehicle LTR, missing count)."""
    missing = 0
    for j in range(q.shape[0]):
        if np.isfinite(z[j]):
            if seen[j]:
                qd[j] = a * qd[j] + (1.0 - a) * (z[j] - q[j]) / dt
            q[j] = z[j]
            seen[j] = True
        else:
            missing += 1
    for i in range(fn.shape[0]):
        fs = ks[i] * q[i] + cs[i] * qd[i] + arb[i] * (q[i] - q[partner[i]])
        f = fc[i] + geo[i] * ay - fs
        fn[i] = f if f > 0.0 else 0.0
    return ltr_into(fn, axles), missing


class NaiveEstimator:
    """Static load minus suspension force (see the module docstring).

    vehicle: the nominal parameter set; tau_s: time constant of the q̇ filter [s]
    (0 for the plain finite difference).
    """

    name = "naive"
    needs = MOTION_INPUTS
    """The input messages the estimate depends on (levels, body motion, VDC2)."""

    def __init__(self, vehicle: Vehicle, tau_s: float = DEFAULT_TAU_S) -> None:
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise EstimationError(f"naive: tau_s must be a finite number >= 0 s, got {tau_s!r}")
        self.vehicle = vehicle
        self.tau_s = tau_s
        arr = model_arrays(vehicle)
        w = arr.wheel
        self._fc = w[:, FC].copy()
        self._geo = (w[:, S] * w[:, GEO]).copy()
        self._ks = w[:, KS].copy()
        self._cs = w[:, CS_BOUND].copy()  # the nominal model has one damping rate
        self._arb = w[:, ARB].copy()
        self._partner = w[:, PARTNER].astype(np.int64)
        self.max_gap_s = ObserverGains.from_table(
            vehicle.sections.get("observer", {}), vehicle.source
        ).max_gap_s
        """A cycle longer than this restarts the estimate [s] (``[observer] max_gap_s``)."""
        self.restarts = 0
        """Restarts after a gap longer than ``max_gap_s``."""
        self.reset()

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget the state; start from x0 = [q, q̇] (16,) or from the first measurement."""
        self._restart()
        self.missing = 0
        if x0 is not None:
            x0 = np.asarray(x0, float)
            if x0.shape != (2 * N_DOF,) or not np.all(np.isfinite(x0)):
                raise EstimationError(f"naive: x0 must be 16 finite numbers, got {x0!r}")
            self._q = x0[:N_DOF].copy()
            self._qd = x0[N_DOF:].copy()
            self._seen[:] = True  # the state is known: difference from it at once

    def _restart(self) -> None:
        """No state, no a_y and the warm-up from the start (a reset, or a gap)."""
        self._q = np.zeros(N_DOF)
        self._qd = np.zeros(N_DOF)
        self._seen = np.zeros(N_DOF, dtype=np.bool_)
        self._ay_last = 0.0
        self._cycles = 0

    def warmup(self, dt: float) -> int:
        """Cycles before the first valid estimate: the difference needs one, the
        filter three time constants [-]."""
        return 1 + math.ceil(3.0 * self.tau_s / dt)

    def step(self, m: Measurement, dt: float) -> Estimate:
        """One cycle: difference and filter q, then F̂n from the suspension forces."""
        if not dt > 0:
            raise EstimationError(f"naive: dt must be > 0 s, got {dt!r}")
        gap, dt = gap_rule(dt, self.max_gap_s)  # no difference across a gap
        if gap:
            self._restart()
            self.restarts += 1
        z = np.asarray(m.q, dtype=np.float64)
        if z.shape != (N_DOF,):
            raise EstimationError(
                f"naive: measurement q must have {N_DOF} entries, got shape {z.shape}"
            )
        ay = m.lateral_acceleration(self.vehicle.g)
        if math.isfinite(ay):
            self._ay_last = ay
        else:
            ay = self._ay_last
        a = math.exp(-dt / self.tau_s) if self.tau_s > 0 else 0.0
        fn = np.empty(N_WHEELS)
        axles = np.empty(3)
        veh, missing = _naive_cycle(
            z,
            self._q,
            self._qd,
            self._seen,
            a,
            dt,
            ay,
            self._fc,
            self._geo,
            self._ks,
            self._cs,
            self._arb,
            self._partner,
            fn,
            axles,
        )
        self._cycles += 1
        self.missing += missing
        valid = bool(m.fresh and self._cycles > self.warmup(dt))
        return Estimate(
            m.t,
            self._q.copy(),
            self._qd.copy(),
            np.full(N_DOF, np.nan),
            fn,
            axles,
            veh,
            np.full(N_WHEELS, np.nan),
            valid,
        )


__all__ = ["DEFAULT_TAU_S", "NaiveEstimator"]
