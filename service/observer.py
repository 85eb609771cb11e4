"""The sliding mode observer of MODEL.md §5 (step-by-step, Barbot–Boukhobza–Djemaï).

State x1 = q, x2 = q̇; the measured output is y = q (the eight coordinates from
the level, heave and roll signals); the IMU's lateral specific force is a known
input (it is exactly the bracket of the roll moment Mx). With f(x1, x2) the
nominal accelerations:

    x̂1' = x̂2 + H1·sat((y − x̂1)/ε1)
    x̃2  = x̂2 + H1·s1,         τ1·ṡ1 + s1 = sat((y − x̂1)/ε1)   (sign_eq)
    x̂2' = f(y, x̃2) + H2·sat((x̃2 − x̂2)/ε2)

the velocity estimate is x̃2 (step 1's equivalent injection added to x̂2: x̂2
itself lags by the unknown acceleration over the step-2 gain), and the
equivalent injection of step 2, v = LPF_τ2(H2·sat(…)), is the acceleration that f
does not know. In MODEL.md's form f has no tyre/road terms (ΔFt = 0), so on the
wheel rows v is −ΔFt_i/mu_i, the tyre force deviations, which give the wheel loads
without any road knowledge:

    F̂n_i = max(0, Fc_i + s_i·ΔFgeo_j(a_y) + mu_i·ẑ̈_w,i − F̂s_i)
         = max(0, Fc_i + s_i·ΔFgeo_j + ΔF̂t_i + mu_i·(v_z + y_i·cos θ·v_θ − v_i))

and the road under the wheel û_i = ẑ_w,i + (F̂n_i − Fc_i − s_i·ΔFgeo_j)/kt_i.

**Road model (a refinement of MODEL.md §5, on by default).** With ``road_bw`` > 0,
f also carries the tyre springs ΔF̂t_i = kt_i·(û_r,i − z_w,i) (clipped at lift-off)
on six road states, with z_w from the measured y; the road states follow the
wheels' unexplained acceleration, û_r,i' = road_bw·(mu_i/kt_i)·v_zw,i, where
v_zw,i = v_z + y_i·cos θ·v_θ − v_i, so that v only carries what the road model
misses. Why: between two 10 ms samples the tyre force follows the wheel's own
motion at once (wheel hop, 9–10 Hz), which a held injection cannot; a spring on a
slowly tracked road predicts it, as the UKF's road random walk does. On the eval
scenarios it lowers the worst-wheel Fn error by 0.3–1.2 points (README); the
integrator is slow (2 rad/s) against the wheel rows' observer (300 rad/s), so the
cascade stays stable. ``road_bw = 0`` gives MODEL.md's form.

Chattering: the discrete sign injection chatters with amplitude ~H·Ts, so the
observer (a) runs sub-steps of at most 10 ms / ``substeps`` (``substeps`` per
nominal 10 ms sensor cycle, more for a longer dt: the explicit sub-step must stay
short against the wheel rows' 300 rad/s, or the state blows up) with the
measurement interpolated linearly across the cycle, (b) replaces sign by a
boundary layer sat(e/ε), inside which it is a high-gain linear observer of
natural frequency √(H1·H2/(ε1·ε2)) and damping ½·√(H1·ε2/(H2·ε1)), and (c)
takes the equivalent values through first-order filters (τ1, τ2). Outside the
layer the injections are the sign functions of the paper with amplitudes H1
(larger than any velocity error) and H2 (larger than any unknown acceleration),
which give finite-time convergence into the layer.

Failing loudly: a cycle longer than ``max_gap_s`` (the bus or the service
stalled) restarts the observer from the measurement (not valid again until
``converge_s`` later); a state that is not finite or beyond physical bounds
(:data:`Q_BOUNDS`) raises :class:`~service.errors.EstimationError`, which the
pipeline counts as a divergence and answers with a reset. A non-finite wheel load
stays NaN (never clipped to a number) and makes the estimate invalid.

The whole cycle runs in one compiled call (:func:`smo_cycle`); the plain
reference :func:`smo_cycle_reference` (numpy, one operation per line of the
equations) is kept, and the tests hold the two to 1e-12.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from service.errors import EstimationError
from service.estimator import MOTION_INPUTS, NOMINAL_CYCLE_S, Estimate, Measurement
from service.model import (
    FC,
    GEO,
    KT,
    MSHR,
    MU,
    N_DOF,
    G,
    ModelArrays,
    S,
    accelerations_reference,
    assemble_accelerations,
    centripetal_ay,
    jacobian,
    ltr_into,
    model_arrays,
    tyre_force,
    wheel_height,
    wheel_positions,
    wheel_rate,
)
from service.params import (
    N_WHEELS,
    NONNEG,
    Bounds,
    Rule,
    Vehicle,
    check_fields,
    table_to_dataclass,
)

Q_BOUNDS = np.array([1.0] * N_WHEELS + [1.0, math.pi / 2])
"""|q̂| or a held |q| beyond these (8,) [m, m, rad] is no vehicle: the observer
diverged (or was fed an impossible measurement)."""

# Rows of the gain table: wheel coordinates q1..q6, heave z, roll θ.
_KINDS = ("wheel", "heave", "roll")
_ROW_KIND = np.array([0] * N_WHEELS + [1, 2])
_GAIN_RULES: dict[str, Rule] = {
    "substeps": Bounds(1, 100),
    "converge_s": NONNEG,
    "road_bw": NONNEG,
}
"""Rules of the ``[observer]`` keys (:func:`service.params.check_fields`); the gain
triples and ``max_gap_s`` must be > 0."""


@dataclass(frozen=True)
class ObserverGains:
    """Gains and filter constants per kind of coordinate (wheel, heave, roll).

    h1 [m/s | rad/s], eps1 [m | rad], tau1 [s]; h2 [m/s² | rad/s²],
    eps2 [m/s | rad/s], tau2 [s]; substeps per nominal 10 ms sensor cycle [-] (a
    longer cycle gets proportionally more, so a sub-step is never longer than
    10 ms / substeps); converge_s: time after a reset before the estimate is
    reported valid [s]; road_bw: bandwidth of the road states [rad/s] (0: no road
    model, f without tyre terms as in MODEL.md); max_gap_s: a cycle longer than
    this [s] restarts the observer from the measurement (> 0).
    """

    h1: tuple[float, float, float] = (1.2, 0.16, 0.08)
    eps1: tuple[float, float, float] = (0.002, 0.002, 0.001)
    tau1: tuple[float, float, float] = (0.004, 0.002, 0.002)
    h2: tuple[float, float, float] = (180.0, 1.6, 0.8)
    eps2: tuple[float, float, float] = (1.2, 0.08, 0.04)
    tau2: tuple[float, float, float] = (0.004, 0.002, 0.002)
    substeps: int = 10
    converge_s: float = 0.5
    road_bw: float = 2.0
    max_gap_s: float = 0.25

    def __post_init__(self) -> None:
        check_fields(self, "observer.", _GAIN_RULES, item_names=_KINDS)

    @classmethod
    def from_table(cls, table: dict[str, Any], src: str = "[observer]") -> ObserverGains:
        """Gains from the vehicle TOML's ``[observer]`` table (missing keys: defaults)."""
        return table_to_dataclass(cls, table, "observer.", src)

    def substeps_for(self, dt: float) -> int:
        """Sub-steps for a cycle of dt [s]: ``substeps`` per nominal cycle, at least
        ``substeps`` (so a sub-step is at most 10 ms / substeps long)."""
        return max(self.substeps, math.ceil(dt / NOMINAL_CYCLE_S * self.substeps - 1e-9))

    def rows(self, name: str) -> np.ndarray:
        """The gain ``name`` expanded to the eight coordinates (8,)."""
        return np.asarray(getattr(self, name), float)[_ROW_KIND]


@njit(cache=True, inline="always")
def _sat(x: float) -> float:
    return -1.0 if x < -1.0 else (1.0 if x > 1.0 else x)


@njit(cache=True, inline="always")
def _tyre_springs(
    y: np.ndarray, sth: float, ur: np.ndarray, ay: float, on: bool, w: np.ndarray, dft: np.ndarray
) -> None:
    """The road model's tyre force deviations ΔFt_i = kt_i·(û_r,i − z_w,i) [N] (6,),
    clipped where the wheel would lift (Fn ≥ 0), from the measured y (sth = sin θ);
    zero when off."""
    for i in range(N_WHEELS):
        if not on:
            dft[i] = 0.0
            continue
        f = tyre_force(w, i, ay, wheel_height(w, i, y, sth), 0.0, ur[i], 0.0)
        dft[i] = (f if f > 0.0 else 0.0) - (w[i, FC] + w[i, S] * w[i, GEO] * ay)


@njit(cache=True)
def smo_cycle(
    x1: np.ndarray,
    x2: np.ndarray,
    s1: np.ndarray,
    v2: np.ndarray,
    ur: np.ndarray,
    y0: np.ndarray,
    y1: np.ndarray,
    am0: float,
    am1: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    road_bw: float,
    w: np.ndarray,
    sc: np.ndarray,
    f: np.ndarray,
    fs: np.ndarray,
) -> None:
    """One sensor cycle of length dt [s] in n_sub sub-steps, state updated in place.

    x1, x2 (8,): estimates of q, q̇; s1 (8,): filtered sat of step 1; v2 (8,):
    filtered injection of step 2 (the equivalent output injection) [m/s², rad/s²];
    ur (≥ 6,): the road states û_r [m]; y0, y1 (8,): measurements at the start and end
    of the cycle; am0, am1: lateral specific force there [m/s²]; g (6, 8): rows h1,
    eps1, tau1, h2, eps2, tau2; road_bw [rad/s] (0: no road model); f (8,): out, the
    known accelerations at the end; fs (6,): out, F̂s [N].
    """
    ts = dt / n_sub
    on = road_bw > 0.0
    y = np.empty(N_DOF)
    x2t = np.empty(N_DOF)
    sat1 = np.empty(N_DOF)
    dft = np.empty(N_WHEELS)
    for k in range(n_sub):
        a = (k + 1.0) / n_sub
        for j in range(N_DOF):
            y[j] = y0[j] + a * (y1[j] - y0[j])
            sat1[j] = _sat((y[j] - x1[j]) / g[1, j])
            s1[j] += ts / g[2, j] * (sat1[j] - s1[j])
            x2t[j] = x2[j] + g[0, j] * s1[j]
        am = am0 + a * (am1 - am0)
        sth, cth = np.sin(y[7]), np.cos(y[7])
        _tyre_springs(y, sth, ur, (am - sc[G] * sth) / cth, on, w, dft)
        assemble_accelerations(y, x2t, dft, sc[MSHR] * am, w, sc, f, fs)
        for j in range(N_DOF):
            inj = g[3, j] * _sat((x2t[j] - x2[j]) / g[4, j])
            v2[j] += ts / g[5, j] * (inj - v2[j])
            x1[j] += ts * (x2[j] + g[0, j] * sat1[j])
            x2[j] += ts * (f[j] + inj)
        if on:  # the road follows the wheel's unexplained acceleration, mu·v/kt
            for i in range(N_WHEELS):
                ur[i] += ts * road_bw * w[i, MU] / w[i, KT] * wheel_rate(w, i, v2, cth)


def smo_cycle_reference(
    x1: np.ndarray,
    x2: np.ndarray,
    s1: np.ndarray,
    v2: np.ndarray,
    ur: np.ndarray,
    y0: np.ndarray,
    y1: np.ndarray,
    am0: float,
    am1: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    road_bw: float,
    m: ModelArrays,
) -> np.ndarray:
    """:func:`smo_cycle` written with numpy vectors and the M(θ) reference solve.

    f comes from :func:`service.model.accelerations_reference` with the road under
    the wheels at the road states û_r and the a_y whose specific force is the
    measured one; without the road model (road_bw = 0) the tyre terms are
    neutralised instead: a road that follows the wheel (u = z_w, u̇ = ż_w, so
    ΔFt = 0) and no geometric transfer. Returns f at the last sub-step; updates the
    state in place.
    """
    h1, eps1, tau1, h2, eps2, tau2 = g
    on = road_bw > 0.0
    arrays = m
    if not on:
        arrays = ModelArrays(m.wheel.copy(), m.scalar.copy())
        arrays.wheel[:, GEO] = 0.0
    w = m.wheel
    ts = dt / n_sub
    f = np.zeros(N_DOF)
    for k in range(n_sub):
        a = (k + 1.0) / n_sub
        y = y0 + a * (y1 - y0)
        sat1 = np.clip((y - x1) / eps1, -1, 1)
        s1 += ts / tau1 * (sat1 - s1)
        x2t = x2 + h1 * s1
        am = am0 + a * (am1 - am0)
        th = y[7]
        jac = jacobian(th, m)
        zw = wheel_positions(y, m)
        zwd = jac @ x2t
        ay = centripetal_ay(am, th, m.scalar[G])
        f, _ = accelerations_reference(y, x2t, ur[:N_WHEELS] if on else zw, zwd, ay, arrays)
        inj = h2 * np.clip((x2t - x2) / eps2, -1, 1)
        v2 += ts / tau2 * (inj - v2)
        x1 += ts * (x2 + h1 * sat1)
        x2 += ts * (f + inj)
        if on:
            ur[:N_WHEELS] += ts * road_bw * w[:, MU] / w[:, KT] * (jac @ v2)
    return f


@njit(cache=True)
def smo_outputs(
    q: np.ndarray,
    v2: np.ndarray,
    dft: np.ndarray,
    ay: float,
    w: np.ndarray,
    fn: np.ndarray,
    u: np.ndarray,
    axles: np.ndarray,
) -> float:
    """F̂n (6,) [N], û (6,) [m] and LTR per group (3,) from the measured q, the road
    model's tyre forces dft (6,) [N] and the equivalent injection v2; returns the
    vehicle LTR [-] (MODEL.md §5)."""
    th = q[7]
    sth, cth = np.sin(th), np.cos(th)
    for i in range(N_WHEELS):
        geo = w[i, S] * w[i, GEO] * ay
        f = w[i, FC] + geo + dft[i] + w[i, MU] * wheel_rate(w, i, v2, cth)
        fn[i] = 0.0 if f < 0.0 else f  # NaN stays NaN
        u[i] = wheel_height(w, i, q, sth) + (fn[i] - w[i, FC] - geo) / w[i, KT]
    return ltr_into(fn, axles)


# Rows of the packed observer state and slices of the packed outputs.
X1, X2, S1, V2, YP, UR = range(6)
_QD, _QDD, _FN, _U, _LTR, _Q = (
    slice(0, 8),
    slice(8, 16),
    slice(16, 22),
    slice(22, 28),
    slice(28, 31),
    slice(31, 39),
)
N_OUT = 39


@njit(cache=True)
def smo_step(
    st: np.ndarray,
    y: np.ndarray,
    am_prev: float,
    am: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    road_bw: float,
    w: np.ndarray,
    sc: np.ndarray,
    out: np.ndarray,
) -> tuple[float, bool]:
    """The whole cycle in one compiled call.

    st (6, 8): rows x̂1, x̂2, s1, v2, the previous measurement and the road states
    û_r (first six entries); road_bw [rad/s]; y (8,): this
    cycle's measurement, a missing (non-finite) entry held at its last value;
    am_prev, am: lateral specific force [m/s²] at the start and end of the cycle (a
    missing am is held too). Runs :func:`smo_cycle` (n_sub sub-steps; 0 skips it:
    not started yet; stale inputs are held and run through, only ``valid`` reflects
    them) and writes out (39,): q̂̇ = x̃2, q̂̈ = f + v2, F̂n, û, LTR per group, the
    measured q in force. Returns the vehicle LTR [-] and
    whether y and am were complete.
    """
    f = np.zeros(N_DOF)
    complete = np.isfinite(am)
    y_use = y.copy()
    for j in range(N_DOF):  # a missing entry is held at its last value (predict through)
        if not np.isfinite(y[j]):
            y_use[j] = st[YP, j]
            complete = False
    am_use = am if np.isfinite(am) else am_prev
    if n_sub > 0:
        fs = np.empty(N_WHEELS)
        smo_cycle(
            st[X1],
            st[X2],
            st[S1],
            st[V2],
            st[UR],
            st[YP],
            y_use,
            am_prev,
            am_use,
            dt,
            n_sub,
            g,
            road_bw,
            w,
            sc,
            f,
            fs,
        )
        st[YP] = y_use
    for j in range(N_DOF):
        out[j] = st[X2, j] + g[0, j] * st[S1, j]
        out[8 + j] = f[j] + st[V2, j]
    out[31:39] = st[YP]
    th = st[YP, 7]
    # the centripetal a_y from the specific force (Measurement.lateral_acceleration)
    ay = centripetal_ay(am_use, th, sc[G])
    dft = np.empty(N_WHEELS)  # the road model's tyre forces at the end of the cycle
    _tyre_springs(st[YP], np.sin(th), st[UR], ay, road_bw > 0.0, w, dft)
    veh = smo_outputs(st[YP], st[V2], dft, ay, w, out[16:22], out[22:28], out[28:31])
    return veh, complete


@njit(cache=True)
def sane(st: np.ndarray, bounds: np.ndarray) -> bool:
    """Every entry of the packed state st (6, 8) finite and |x̂1|, |y| within bounds (8,)."""
    for r in range(st.shape[0]):
        for j in range(N_DOF):
            x = st[r, j]
            if not np.isfinite(x) or (r in (X1, YP) and abs(x) > bounds[j]):
                return False
    return True


class SlidingModeObserver:
    """The onboard estimator (protocol :class:`service.estimator.Estimator`)."""

    name = "smo"
    needs = MOTION_INPUTS
    """The input messages the estimate depends on (levels, body motion, VDC2)."""

    def __init__(self, vehicle: Vehicle, gains: ObserverGains | None = None) -> None:
        self.vehicle = vehicle
        if gains is None:
            gains = ObserverGains.from_table(vehicle.sections.get("observer", {}), vehicle.source)
        self.gains = gains
        self.m = model_arrays(vehicle)
        self.gain_table = np.stack(  # (6, 8): the rows of smo_step's gains argument
            [gains.rows(k) for k in ("h1", "eps1", "tau1", "h2", "eps2", "tau2")]
        )
        self._wheel, self._scalar = self.m.wheel, self.m.scalar
        self._converge_s = gains.converge_s
        self._road_bw = gains.road_bw
        self.restarts = 0
        """Restarts from the measurement after a gap longer than ``max_gap_s``."""
        self.reset()

    @property
    def x1(self) -> np.ndarray:
        """q̂ (8,) [m, m, rad]."""
        return self._st[X1]

    @property
    def v2(self) -> np.ndarray:
        """The equivalent output injection of step 2 (8,) [m/s², rad/s²]."""
        return self._st[V2]

    def _wheel_heights(self, q: np.ndarray) -> np.ndarray:
        """z_w,i = z + y_i·sin θ − q_i (6,) [m] (MODEL.md §1)."""
        return wheel_positions(q, self.m)

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Start over; x0 = [q̂, q̂̇] (16,) or None: initialised from the first measurement."""
        self._st = np.zeros((6, N_DOF))
        self._started = x0 is not None
        self._am = 0.0
        self._t_start: float | None = None
        self.missing = 0
        """Measurement entries missing (NaN, held) since the reset, as the baselines count."""
        if x0 is not None:
            x0 = np.asarray(x0, float)
            if x0.shape != (2 * N_DOF,) or not np.isfinite(x0).all():
                raise EstimationError(f"smo: x0 must be 16 finite numbers, got {x0!r}")
            self._st[X1] = self._st[YP] = x0[:N_DOF]
            self._st[UR, :N_WHEELS] = self._wheel_heights(x0[:N_DOF])
            self._st[X2] = x0[N_DOF:]

    def step(self, m: Measurement, dt: float) -> Estimate:
        """One sensor cycle of dt [s]: sub-stepped SMO, then F̂n, LTR and û.

        Raises :class:`~service.errors.EstimationError` for a dt that is not a
        positive number and when the state diverged (non-finite or beyond
        :data:`Q_BOUNDS`); restarts from the measurement after a gap (dt >
        ``max_gap_s``).
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise EstimationError(f"smo: dt must be a positive number of seconds, got {dt!r}")
        if dt > self.gains.max_gap_s and self._started:
            self.reset()
            self.restarts += 1
        st, am = self._st, m.ay_meas
        finite_am = math.isfinite(am)
        if not self._started and finite_am and np.isfinite(m.q).all():
            st[X1] = st[YP] = m.q
            st[UR, :N_WHEELS] = self._wheel_heights(m.q)  # the road under a static tyre
            self._am = am
            self._started = True
        if self._started and self._t_start is None:
            self._t_start = m.t
        out = np.empty(N_OUT)
        veh, complete = smo_step(
            st,
            m.q,
            self._am,
            am,
            dt,
            self.gains.substeps_for(dt) if self._started else 0,
            self.gain_table,
            self._road_bw,
            self._wheel,
            self._scalar,
            out,
        )
        if not sane(st, Q_BOUNDS):
            raise EstimationError(
                f"smo: state diverged at t = {m.t:.3f} s"
                f" (q̂ = {np.array2string(st[X1], precision=3)})"
            )
        if self._started and finite_am:
            self._am = am
        if not complete:
            self.missing += int(np.count_nonzero(~np.isfinite(m.q))) + (not finite_am)
        fn = out[_FN]
        valid = bool(
            m.fresh
            and self._t_start is not None
            and m.t - self._t_start >= self._converge_s
            and np.isfinite(fn).all()
        )
        # positional, in Estimate's field order (t, q, qd, qdd, fn, ltr_axles, ltr_vehicle, u,
        # valid)
        return Estimate(m.t, out[_Q], out[_QD], out[_QDD], fn, out[_LTR], veh, out[_U], valid)
