"""The unscented Kalman filter baseline (MODEL.md §5 "Baseline").

A filterpy :class:`~filterpy.kalman.UnscentedKalmanFilter` with
:class:`~filterpy.kalman.MerweScaledSigmaPoints` on the nominal 8-DOF model of
:mod:`service.vehicle.model`, behind the :class:`service.estimation.estimator.Estimator` protocol.

State (22,)::

    x = [q1..q6, z, θ,  q̇1..q̇6, ż, θ̇,  u1..u6]
         [m, m, rad]    [m/s, m/s, rad/s] [m]

The unknown inputs are the **road elevations u_i under the six wheels**, as
random-walk states (rather than the tyre-force deviations ΔFt_i). Why:

* an ISO 8608 road has Gd(n) ∝ n⁻², so its slope has a flat spectrum: at a
  constant speed v the elevation under a wheel, u(t) = h(v·t), *is* a Wiener
  process, with the increment variance per second (one-sided PSD S, white-noise
  integral S·T/2)::

      q_u = (2π·n0)²·Gd(n0)·v / 2          [m²/s],  n0 = 0.1 cycle/m

  so the random walk is the right prior, and its intensity follows from the road
  class and the measured speed rather than from tuning. ΔFt_i = kt_i·(u_i − z_w,i)
  is not a random walk: it carries the 9–10 Hz wheel hop, which a random-walk
  ΔFt state would have to follow through its process noise alone;
* the kernel's force law then applies unchanged at every sigma point, tyre
  lift-off (Fn = max(0, …)) included, so F̂n comes from the kernel at the
  posterior state, exactly as the plant computes Fn.

(While the tyre is in contact the two choices are a change of variables; the
nominal model has no tyre damping, so ů does not enter and is taken as zero. The
plant's tyre damping ct·(u̇ − ż_w) is absorbed by û: the filter estimates the tyre
force that moves the wheel, and û is the road seen through it.)

Process model: RK4 of :func:`service.vehicle.model.derivatives` over the cycle in
``substeps`` sub-steps per nominal 10 ms cycle (more for a longer dt, so that a
sub-step is never longer than 10 ms / substeps: RK4 of the wheel hop is unstable
from ω·h ≈ 2.8, a 50 ms sub-step) (default 2, 5 ms: ω·h = 0.3 for the 9.5 Hz wheel hop; over
one cycle the error against 64 sub-steps is 3e-7 m and 3e-5 m/s, a thousandth of
the process noise σ_a·dt = 0.03 m/s; with 20 sub-steps it is the plant's own
0.5 ms integration to rounding), u held, a_y linear between the previous and the
current measurement. All 45 sigma points are propagated in one compiled call
(:func:`propagate_sigmas`, overriding filterpy's per-point Python loop); the
per-point ``fx`` stays as the reference the batch is tested against. The sigma
points and the cross variance are filterpy's formulas without their per-row
Python loops (tested equal to filterpy's). The unscented transform, the gain and
the covariance update are filterpy's own.

Measurement: the eight measured coordinates y = q (linear, h(x) = x[:8]). Missing
entries (NaN) give a reduced measurement (the available rows of h and R); none at
all gives ``update(None)`` (predict only), and :attr:`UkfEstimator.missing` counts
the entries; the estimate stays valid while the inputs are fresh (the protocol).

Noise (all in the ``[ukf]`` table of the vehicle file, defaults below):

* R = diag(σ²): the white-noise figures of the default :class:`sim.sensors.SensorSpec`
  (automotive-grade parts, a few LSB of the CAN resolution): level 0.2 mm, heave
  0.5 mm, roll 0.02 deg (tests/test_ukf.py keeps the two in step). The per-run
  biases (level 0.3 mm, roll 0.03 deg) are constant, not white, and are not in R:
  a level bias reads as a static suspension offset, which û absorbs
  (ks·0.3 mm ≈ 0.2 kN, 0.2 % of a trailer wheel load). A larger R (the sensors'
  first figures, 2.5 × these σ) trades accuracy on a class C road for accuracy on
  class B: the measurement-to-road-noise ratio sets the filter's bandwidth (the
  figures: docs/studies.md, "Figures moved out of the docstrings").
* Q: for each coordinate the discrete white-noise acceleration model of filterpy's
  ``Q_discrete_white_noise`` (σ_a²·[[dt⁴/4, dt³/2], [dt³/2, dt²]]), with σ_a the
  size of the model's force error per unit mass: the plant's bound/rebound damper
  asymmetry (±cs/3 at wheel speeds of 0.1–0.2 m/s), tyre damping and progressive
  springs, about 1–3 kN on a 350–1050 kg wheel, so σ_a = 3 m/s² on q1..q6; on
  the body the same forces act on 36 t, σ_a = 0.3 m/s² on z and 0.1 rad/s² on θ.
  The road block is q_u·dt on each u_i, with q_u above for a design road at the
  measured speed (never below ``min_speed_m_s``; ``fallback_speed_m_s`` while the
  speed is unknown). The design road is the class B/C boundary, Gd(n0) = 128e-6 m³:
  the filter is best when it matches the real road, and the boundary comes close
  to the matched design on both the class C ``straight-iso-c`` and the class B
  ``lane-change``, and is the best of the three on ``pothole`` and
  ``measured-road`` (the sweep: docs/studies.md).

``valid`` is False until the filter has converged — the posterior standard
deviation of every F̂n_i, the unscented transform of the force law
Fn_i = max(0, Fc_i + s_i·ΔFgeo_j + kt_i·(u_i − z − y_i·sin θ + q_i)) over the
posterior sigma points, below ``valid_fn_sigma``·Fc_i (default 0.25; from P0 it is
≈ 1, the filter's steady state at 80 km/h on the design road is 0.08–0.10, so the
flag marks the start-up, about 40 ms, and long sensor gaps) — and whenever the
measurement is not fresh. A lifted wheel (Fn = 0 at every
sigma point) counts as known, though its road state is then unobservable.

Accuracy limit. Fn follows the road under the tyre at once, but the sensors see a
road change only through the wheel's double integral: the road increment of the
last 10 ms cycle has moved the wheel by ≈ kt/mu·Δu·dt²/6 ≈ 0.1 mm when it is
measured, below the ≈ 0.6 mm noise of z_w. No causal estimator on these sensors
knows it, so the Fn error is of the size of kt_i·σ(Δu_i per cycle)/Fc_i, and
this filter comes close to that bound on both road classes (tests/test_ukf.py
holds the ratio; the figures: docs/studies.md). Perfect sensors would not remove
it; only a delay (smoothing) or wheel accelerometers would do better.

Cost (``rollover bench``'s ``ukf_step_us``): the batch propagation, filterpy's
update and three Cholesky factorisations a cycle; filterpy's own per-point loops
would cost more than all of these together, hence the batch.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numba import njit

from service.errors import EstimationError
from service.estimation.estimator import (
    MOTION_INPUTS,
    Estimate,
    Measurement,
    gap_rule,
    substeps_for,
)
from service.estimation.observer.gains import ObserverGains
from service.estimation.ukf_config import UKF_DEFAULTS, UkfConfig, ukf_config
from service.vehicle.model import (
    ARB,
    FC,
    ITH,
    KS,
    KT,
    N_DOF,
    PARTNER,
    derivatives,
    ltr_into,
    model_arrays,
    rk4_advance,
    tyre_force,
    wheel_height,
    wheel_positions,
)
from service.vehicle.params import (
    N_WHEELS,
    Vehicle,
)

log = logging.getLogger(__name__)

N_X = 2 * N_DOF + N_WHEELS
"""Dimension of the state [q, q̇, u] (22)."""
N_Z = N_DOF
"""Dimension of the full measurement, y = q (8)."""
IU = 2 * N_DOF
"""Index of u1 in the state."""
ISO_N0 = 0.1
"""Reference spatial frequency of ISO 8608 [cycle/m]."""


@njit(cache=True)
def _rk4(
    x: np.ndarray,
    out: np.ndarray,
    dt: float,
    n_sub: int,
    ay0: float,
    ay1: float,
    w: np.ndarray,
    sc: np.ndarray,
) -> None:
    """RK4 of the nominal model over dt [s] in n_sub sub-steps, from x (22,) into out.

    u = x[16:22] is held (random walk: zero mean increment), u̇ = 0 (no tyre damping
    in the nominal model); a_y [m/s²] runs linearly from ay0 to ay1.
    """
    q = x[:N_DOF].copy()
    qd = x[N_DOF : 2 * N_DOF].copy()
    u = x[IU:].copy()
    ud = np.zeros(N_WHEELS)
    k1 = np.empty(N_DOF)
    fn = np.empty(N_WHEELS)
    work = np.empty((8, N_DOF))
    h = dt / n_sub
    for k in range(n_sub):
        a0 = ay0 + (ay1 - ay0) * (k / n_sub)
        am = ay0 + (ay1 - ay0) * ((k + 0.5) / n_sub)
        a1 = ay0 + (ay1 - ay0) * ((k + 1.0) / n_sub)
        derivatives(q, qd, u, ud, a0, w, sc, k1, fn)
        rk4_advance(q, qd, k1, u, ud, am, u, ud, a1, h, w, sc, work)
    out[:N_DOF] = q
    out[N_DOF : 2 * N_DOF] = qd
    out[IU:] = u


@njit(cache=True)
def propagate_sigmas(
    sigmas: np.ndarray,
    out: np.ndarray,
    dt: float,
    n_sub: int,
    ay0: float,
    ay1: float,
    w: np.ndarray,
    sc: np.ndarray,
) -> None:
    """Propagate every sigma point (rows of sigmas (n, 22)) over dt [s] into out."""
    for i in range(sigmas.shape[0]):
        _rk4(sigmas[i], out[i], dt, n_sub, ay0, ay1, w, sc)


@njit(cache=True)
def _outputs(
    x: np.ndarray,
    ay: float,
    w: np.ndarray,
    sc: np.ndarray,
    qdd: np.ndarray,
    fn: np.ndarray,
    axles: np.ndarray,
) -> float:
    """q̈ (8,) and Fn (6,) of the kernel at the state x (22,), u̇ = 0, and the LTRs
    (axles (3,) written, vehicle returned)."""
    derivatives(x[:N_DOF], x[N_DOF:IU], x[IU:], np.zeros(N_WHEELS), ay, w, sc, qdd, fn)
    return ltr_into(fn, axles)


@njit(cache=True)
def _fn_sigma(
    sigmas: np.ndarray, wm: np.ndarray, wc: np.ndarray, ay: float, w: np.ndarray, out: np.ndarray
) -> None:
    """σ of each Fn_i [N] into out (6,): the unscented transform of the force law
    Fn_i = max(0, Fc_i + s_i·ΔFgeo_j + kt_i·(u_i − z − y_i·sin θ + q_i)) over the
    sigma points (rows of sigmas (n, 22)) with weights wm, wc. A wheel lifted at
    every sigma point has σ = 0 (its load is known: none), though its u is not."""
    n = sigmas.shape[0]
    vals = np.empty(n)
    for i in range(N_WHEELS):
        mean = 0.0
        for k in range(n):
            x = sigmas[k]
            f = tyre_force(w, i, ay, wheel_height(w, i, x, np.sin(x[ITH])), 0.0, x[IU + i], 0.0)
            vals[k] = f if f > 0.0 else 0.0
            mean += wm[k] * vals[k]
        var = 0.0
        for k in range(n):
            var += wc[k] * (vals[k] - mean) ** 2
        out[i] = np.sqrt(var) if var > 0.0 else 0.0


class _Points(MerweScaledSigmaPoints):
    """Van der Merwe's scaled sigma points, filterpy's formula without its per-row
    Python loop: [x, x + U_k, x − U_k], U = sqrt((λ + n)·P) (rows of the upper factor)."""

    def sigma_points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        n = self.n
        if np.size(x) != n:
            raise ValueError(f"expected size(x) {n}, but size is {np.size(x)}")
        lambda_ = self.alpha**2 * (n + self.kappa) - n
        u = self.sqrt((lambda_ + n) * np.atleast_2d(P))
        sigmas = np.empty((2 * n + 1, n))
        sigmas[0] = x
        np.add(x, u, out=sigmas[1 : n + 1])
        np.subtract(x, u, out=sigmas[n + 1 :])
        return sigmas


class _BatchUKF(UnscentedKalmanFilter):
    """filterpy's UKF with two loops vectorised (same mathematics).

    ``compute_process_sigmas`` propagates all sigma points in one compiled call when
    ``fx`` is not overridden; ``cross_variance`` is the weighted outer-product sum
    as one matrix product.
    """

    def __init__(self, *args: Any, batch_fx: Callable[..., None], **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._batch_fx = batch_fx

    def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        if fx is not None:  # an explicit per-point fx: filterpy's loop
            super().compute_process_sigmas(dt, fx, **fx_args)
            return
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self._batch_fx(sigmas, self.sigmas_f, dt, **fx_args)

    def cross_variance(
        self, x: np.ndarray, z: np.ndarray, sigmas_f: np.ndarray, sigmas_h: np.ndarray
    ) -> np.ndarray:
        dx = sigmas_f - x
        dz = sigmas_h - z
        return (self.Wc[:, None] * dx).T @ dz


def _upper_cholesky(a: np.ndarray) -> np.ndarray:
    """Upper Cholesky factor U, a = UᵀU (what filterpy's sigma points expect)."""
    return np.linalg.cholesky(a).T


def _h_full(x: np.ndarray) -> np.ndarray:
    """Measurement function: the eight coordinates q [m, m, rad]."""
    return x[:N_Z]


class UkfEstimator:
    """UKF baseline of the vertical tyre forces (see the module docstring).

    vehicle: the nominal parameter set; its ``[ukf]`` table (optional) overrides
    :data:`UKF_DEFAULTS`. Diagnostics on the object, as in filterpy: ``ukf`` (the
    filter: x, P, y, S, K), ``missing`` (measurement entries missing so far),
    ``cycles``, ``covariance_resets``.
    """

    name = "ukf"
    needs = MOTION_INPUTS
    """The input messages the estimate depends on (levels, body motion, VDC2)."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.config = ukf_config(vehicle)
        self.arrays = model_arrays(vehicle)
        c = self.config
        self.substeps = int(c["substeps"])
        self.points = _Points(
            N_X, alpha=c["alpha"], beta=c["beta"], kappa=c["kappa"], sqrt_method=_upper_cholesky
        )
        w, sc = self.arrays.wheel, self.arrays.scalar

        def fx(x: np.ndarray, dt: float, ay0: float, ay1: float) -> np.ndarray:
            out = np.empty(N_X)
            _rk4(x, out, dt, self.substeps_for(dt), ay0, ay1, w, sc)
            return out

        def batch_fx(sig: np.ndarray, out: np.ndarray, dt: float, ay0: float, ay1: float) -> None:
            propagate_sigmas(sig, out, dt, self.substeps_for(dt), ay0, ay1, w, sc)

        self.fx = fx
        self.ukf = _BatchUKF(N_X, N_Z, 0.01, _h_full, fx, self.points, batch_fx=batch_fx)
        self.R = np.diag(
            np.array([c["level_noise_m"]] * N_WHEELS + [c["heave_noise_m"], c["roll_noise_rad"]])
            ** 2
        )
        self.ukf.R = self.R.copy()
        self.P0 = np.diag(
            np.array(
                [c["p0_q_m"]] * 7
                + [c["p0_roll_rad"]]
                + [c["p0_qd_m_s"]] * 7
                + [c["p0_roll_rate_rad_s"]]
                + [c["p0_u_m"]] * N_WHEELS
            )
            ** 2
        )
        self._q_dt: float | None = None
        self._q_base = np.zeros((N_X, N_X))
        self.max_gap_s = ObserverGains.from_table(
            vehicle.sections.get("observer", {}), vehicle.source
        ).max_gap_s
        """A cycle longer than this restarts the filter [s] (``[observer] max_gap_s``)."""
        self.restarts = 0
        """Restarts after a gap longer than ``max_gap_s``."""
        self.reset()

    # ------------------------------------------------------------------ protocol
    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget the state; start from x0 = [q, q̇] (16,) or from static equilibrium.

        The road states start where the wheels are in static balance at a_y = 0,
        u_i = z_w,i − Fs_i/kt_i (zero at equilibrium).
        """
        self._restart()
        self.missing = 0
        self.cycles = 0
        self.covariance_resets = 0
        self._missing_logged_t = -math.inf
        self._missing_since_log = 0
        if x0 is not None:
            x0 = np.asarray(x0, float)
            if x0.shape != (2 * N_DOF,) or not np.all(np.isfinite(x0)):
                raise EstimationError(f"ukf: x0 must be 16 finite numbers, got {x0!r}")
            self.ukf.x[: 2 * N_DOF] = x0
            self.ukf.x[IU:] = self._balanced_road(x0[:N_DOF], x0[N_DOF:])

    def _restart(self) -> None:
        """Static equilibrium, P0 and no a_y history (a reset, or a gap: the counters stay)."""
        self.ukf.x = np.zeros(N_X)
        self.ukf.P = self.P0.copy()
        self._ay_prev: float | None = None
        self._ay_last = 0.0

    def substeps_for(self, dt: float) -> int:
        """RK4 sub-steps over dt [s]: ``substeps`` per nominal 10 ms cycle, at least
        ``substeps``."""
        return int(substeps_for(dt, self.substeps))

    def step(self, m: Measurement, dt: float) -> Estimate:
        """One cycle: predict over dt [s] with the measured a_y, update with q; after a
        gap (dt > ``max_gap_s``) restart and predict one nominal cycle instead
        (:func:`~service.estimation.estimator.gap_rule`)."""
        if not (dt > 0 and math.isfinite(dt)):
            raise EstimationError(f"ukf: dt must be > 0 s, got {dt!r}")
        gap, dt = gap_rule(dt, self.max_gap_s)  # a gap: one nominal cycle
        if gap:
            self._restart()
            self.restarts += 1
        g = self.vehicle.g
        ay = m.lateral_acceleration(g)
        if math.isfinite(ay):
            self._ay_last = ay
        else:
            ay = self._ay_last
        ay0 = ay if self._ay_prev is None else self._ay_prev
        self._ay_prev = ay
        self._set_q(dt, m.speed)

        z = np.asarray(m.q, float)
        ok = np.isfinite(z)
        n_missing = int(N_Z - ok.sum())
        try:
            self.ukf.predict(dt, ay0=ay0, ay1=ay)
            if n_missing == 0:
                self.ukf.update(z)
            elif n_missing == N_Z:
                self.ukf.update(None)
            else:
                idx = np.flatnonzero(ok)
                self.ukf.update(z[idx], R=self.R[np.ix_(idx, idx)], hx=lambda s: s[idx])
        except np.linalg.LinAlgError:
            self._reset_covariance(m.t)
        self.ukf.P = 0.5 * (self.ukf.P + self.ukf.P.T)
        if not np.all(np.isfinite(self.ukf.x)):
            raise EstimationError(f"ukf: non-finite state at t = {m.t:.3f} s")
        if n_missing:
            self._note_missing(m.t, n_missing)
        self.cycles += 1

        x = self.ukf.x
        qdd = np.empty(N_DOF)
        fn = np.empty(N_WHEELS)
        axles = np.empty(3)
        veh = _outputs(x, ay, self.arrays.wheel, self.arrays.scalar, qdd, fn, axles)
        valid = bool(m.fresh and self.converged(ay))
        return Estimate(
            m.t, x[:N_DOF].copy(), x[N_DOF:IU].copy(), qdd, fn, axles, veh, x[IU:].copy(), valid
        )

    # ------------------------------------------------------------------ helpers
    def fn_sigma(self, ay: float | None = None) -> np.ndarray:
        """Posterior standard deviation of each F̂n_i [N] (6,): the unscented transform
        of the force law at the posterior (x, P), at a_y [m/s²] (default: the last)."""
        out = np.empty(N_WHEELS)
        sig = self.points.sigma_points(self.ukf.x, self.ukf.P)
        _fn_sigma(
            sig,
            self.points.Wm,
            self.points.Wc,
            self._ay_last if ay is None else ay,
            self.arrays.wheel,
            out,
        )
        return out

    def converged(self, ay: float | None = None) -> bool:
        """Every F̂n_i is known to ``valid_fn_sigma``·Fc_i (one σ); False when P has no
        Cholesky factor."""
        fc = self.arrays.wheel[:, FC]
        try:
            sigma = self.fn_sigma(ay)
        except np.linalg.LinAlgError:
            return False
        return bool(np.all(sigma < self.config["valid_fn_sigma"] * fc))

    def _balanced_road(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        w = self.arrays.wheel
        part = w[:, PARTNER].astype(int)
        fs = w[:, KS] * q[:N_WHEELS] + w[:, ARB] * (q[:N_WHEELS] - q[part])
        del qd  # the guess ignores the damper: the wheel's acceleration is unknown
        return wheel_positions(q, self.arrays) - fs / w[:, KT]

    def _set_q(self, dt: float, speed: float) -> None:
        """Process noise for this cycle (the road block follows the speed)."""
        c = self.config
        if self._q_dt != dt:
            sig_a = np.array(
                [c["wheel_accel_noise_m_s2"]] * N_WHEELS
                + [c["heave_accel_noise_m_s2"], c["roll_accel_noise_rad_s2"]]
            )
            blk = Q_discrete_white_noise(2, dt=dt, var=1.0, block_size=N_DOF, order_by_dim=False)
            scale = np.concatenate([sig_a, sig_a])
            self._q_base = np.zeros((N_X, N_X))
            self._q_base[: 2 * N_DOF, : 2 * N_DOF] = blk * np.outer(scale, scale)
            self._q_dt = dt
        v = speed if math.isfinite(speed) else c["fallback_speed_m_s"]
        v = max(abs(v), c["min_speed_m_s"])
        q_u = (2 * math.pi * ISO_N0) ** 2 * c["road_gd0_m3"] * v / 2.0
        qm = self._q_base.copy()
        qm[IU:, IU:] = np.eye(N_WHEELS) * (q_u * dt)
        self.ukf.Q = qm

    def _reset_covariance(self, t: float) -> None:
        """P lost positive definiteness: keep x, restart P from P0 (logged)."""
        self.covariance_resets += 1
        log.warning(
            "ukf: covariance not positive definite at t = %.3f s; restarting P from P0 (reset %d)",
            t,
            self.covariance_resets,
        )
        self.ukf.P = self.P0.copy()

    def _note_missing(self, t: float, n: int) -> None:
        """Count missing entries; log at most every 10 s of measurement time."""
        self.missing += n
        self._missing_since_log += n
        if t - self._missing_logged_t >= 10.0:  # a dropped frame is normal: info, not warning
            log.info(
                "ukf: %d measurement entries missing (NaN) since the last report, "
                "t = %.3f s; predicting through",
                self._missing_since_log,
                t,
            )
            self._missing_logged_t = t
            self._missing_since_log = 0


__all__ = ["N_X", "UKF_DEFAULTS", "UkfConfig", "UkfEstimator", "propagate_sigmas", "ukf_config"]
