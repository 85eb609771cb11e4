"""The cycle shared by the two estimators on the observer's state (one definition):
start, restart after a gap, divergence, validity, the packed state; around it the
sliding mode observer (:class:`SlidingModeObserver`, ``smo``, MODEL.md §5,
:func:`smo_step`) and the road-state Kalman filter (:class:`RoadStateKalmanFilter`,
``kf``, :func:`kf_step`), both holders of :class:`ObserverCycle`'s state."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.errors import EstimationError
from service.estimation.estimator import (
    MOTION_INPUTS,
    Estimate,
    Measurement,
    gap_rule,
    substeps_for,
)
from service.estimation.inputs import fresh_speed
from service.estimation.observer.design import kf_gain_table
from service.estimation.observer.gains import ObserverGains
from service.estimation.observer.identification import (
    identification_table,
    identifier,
    restart_keeping_vehicle,
    wheel_offsets,
)
from service.estimation.observer.kalman import kf_step
from service.estimation.observer.layout import (
    ID_KS,
    ID_W,
    KF_COLS,
    N_OUT,
    N_SMO_ROWS,
    N_ST,
    Q_BOUNDS,
    S_FN,
    S_LTR,
    S_Q,
    S_QD,
    S_QDD,
    S_U,
    SMO_ID,
    UR,
    V2,
    X1,
    X2,
    YP,
)
from service.estimation.observer.model_form import smo_step
from service.estimation.preview import preview_state
from service.estimation.stiffness import spring_cubic, spring_scale
from service.jit import all_finite
from service.vehicle.model import ITH, N_DOF, model_arrays, wheel_height, wheel_positions
from service.vehicle.params import N_WHEELS, Vehicle


@njit(cache=True)
def sane(st: np.ndarray, bounds: np.ndarray) -> bool:
    """Every entry of the packed state st (N_ST, 8) finite and |x̂1|, |y| within bounds (8,)."""
    for r in range(st.shape[0]):
        for j in range(N_DOF):
            x = st[r, j]
            if not np.isfinite(x) or (r in (X1, YP) and abs(x) > bounds[j]):
                return False
    return True


OB_STARTED, OB_MISSING, OB_RESTARTS, OB_AM, OB_T_START = range(5)
"""Fields of the observer's scalar state (N_OB,) float64: started (1: from a complete
measurement), measurement entries missing since the reset, restarts after a gap since
construction, the last finite lateral specific force [m/s²], the time of the first
started cycle [s] (NaN: none)."""
N_OB = 5
OC_KIND, OC_ROAD_BW, OC_MAX_GAP, OC_CONVERGE, OC_SUBSTEPS = range(5)
"""Fields of the packed settings (N_OC,) float64 (:func:`observer_settings`): the
estimator (KIND_SMO: :func:`smo_step`; KIND_KF: :func:`kf_step`), ``road_bw`` [rad/s],
``max_gap_s`` [s], ``converge_s`` [s], sub-steps per cycle."""
KIND_SMO, KIND_KF = 0.0, 1.0
"""Values of the settings' OC_KIND: the sliding mode observer, the road-state Kalman
filter."""
N_OC = 5
FAILED_DT, FAILED_DIVERGED = 1, 2
""":func:`observer_cycle`'s failures: a dt that is not a positive number, a diverged
state (the service raises :class:`~service.errors.EstimationError` for either)."""


def failure_message(failed: int, t: float, dt: float, x1: np.ndarray, name: str = "smo") -> str:
    """The message of a failure of :func:`observer_cycle` (FAILED_*) at t [s] in a cycle
    of dt [s], with q̂ (8,) at the divergence, of the estimator ``name``."""
    if failed == FAILED_DT:
        return f"{name}: dt must be a positive number of seconds, got {dt!r}"
    return f"{name}: state diverged at t = {t:.3f} s (q̂ = {np.array2string(x1, precision=3)})"


def observer_settings(gains: ObserverGains, kalman: bool = False) -> np.ndarray:
    """The settings of ``gains`` packed for :func:`observer_cycle` (fields OC_*), for
    the road-state Kalman filter (``kalman``) or the sliding mode observer."""
    out = np.empty(N_OC)
    out[OC_KIND] = KIND_KF if kalman else KIND_SMO
    out[OC_ROAD_BW] = gains.road_bw
    out[OC_MAX_GAP] = gains.max_gap_s
    out[OC_CONVERGE] = gains.converge_s
    out[OC_SUBSTEPS] = gains.cycle_substeps(kalman)
    return out


@njit(cache=True)
def observer_reset(st: np.ndarray, pv: np.ndarray, ob: np.ndarray, keep_vehicle: bool) -> None:
    """Start over from the next complete measurement. keep_vehicle: the restart after a
    gap, which keeps the onboard weighing and the spring rate's identification
    (:func:`restart_keeping_vehicle`); else the whole state is zeroed. The restart
    count is kept either way."""
    if keep_vehicle:
        restart_keeping_vehicle(st)
    else:
        st[:] = 0.0
    pv[:] = 0.0
    ob[OB_STARTED] = 0.0
    ob[OB_MISSING] = 0.0
    ob[OB_AM] = 0.0
    ob[OB_T_START] = np.nan


@njit(cache=True)
def observer_cycle(
    t: float,
    y: np.ndarray,
    am: float,
    speed: float,
    fresh: bool,
    dt: float,
    st: np.ndarray,
    pv: np.ndarray,
    ob: np.ndarray,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    oc: np.ndarray,
    out: np.ndarray,
) -> tuple[int, float, bool]:
    """One sensor cycle of dt [s] of :class:`ObserverCycle` (its ``step``): the
    restart after a gap (:func:`~service.estimation.estimator.gap_rule`), the start from the first
    complete measurement (the road under a static tyre), the sub-stepped estimator of
    ``oc`` (:func:`smo_step` or :func:`kf_step`), the divergence check (:func:`sane`
    on :data:`Q_BOUNDS`), the missing count and the validity.

    t [s]; y (8,) the measurement [m, m, rad] (NaN: missing, held); am: the IMU's
    lateral specific force [m/s²] (NaN: missing); speed: the vehicle speed [m/s] (NaN:
    none or stale; the Kalman filter's preview); fresh: the inputs the estimate
    needs are valid; st, pv, ob: the packed state, preview state and scalar state
    (OB_*); g, w, sc: the gain table and the model; oc: :func:`observer_settings`;
    out (N_OUT,): the packed estimate, written.

    Returns (0 or FAILED_*, the vehicle LTR [-], valid).
    """
    if not (dt > 0 and math.isfinite(dt)):
        return FAILED_DT, np.nan, False
    gap, dt = gap_rule(dt, oc[OC_MAX_GAP])  # a gap: one nominal cycle
    if gap and ob[OB_STARTED]:
        observer_reset(st, pv, ob, True)
        ob[OB_RESTARTS] += 1
    finite_am = math.isfinite(am)
    if not ob[OB_STARTED] and finite_am and all_finite(y):
        sth = np.sin(y[ITH])
        for j in range(N_DOF):
            st[X1, j] = y[j]
            st[YP, j] = y[j]
        for i in range(N_WHEELS):  # the road under a static tyre
            st[UR, i] = wheel_height(w, i, y, sth)
        ob[OB_AM] = am
        ob[OB_STARTED] = 1.0
    if ob[OB_STARTED] and math.isnan(ob[OB_T_START]):
        ob[OB_T_START] = t
    n_sub = substeps_for(dt, int(oc[OC_SUBSTEPS])) if ob[OB_STARTED] else 0
    if oc[OC_KIND] == KIND_KF:
        veh, complete = kf_step(st, pv, y, ob[OB_AM], am, speed, dt, n_sub, g, w, sc, out)
    else:
        veh, complete = smo_step(
            st, y, ob[OB_AM], am, speed, dt, n_sub, g, oc[OC_ROAD_BW], w, sc, out
        )
    if not sane(st, Q_BOUNDS):
        return FAILED_DIVERGED, veh, False
    if ob[OB_STARTED] and finite_am:
        ob[OB_AM] = am
    if not complete:
        n_missing = 0 if finite_am else 1
        for j in range(N_DOF):
            if not np.isfinite(y[j]):
                n_missing += 1
        ob[OB_MISSING] += n_missing
    t_start = ob[OB_T_START]
    valid = (
        fresh
        and not math.isnan(t_start)
        and t - t_start >= oc[OC_CONVERGE]
        and all_finite(out[S_FN])
    )
    return 0, veh, valid


class ObserverCycle:
    """The holder of :func:`observer_cycle`'s state, gain table and settings, the
    protocol :class:`service.estimation.estimator.Estimator` around it: what the two
    estimators on it share. Subclasses: :class:`SlidingModeObserver`,
    :class:`RoadStateKalmanFilter` (``kalman``: which cycle runs; ``_gain_table``: how
    its gain table is built)."""

    name = "observer"
    kalman = False
    needs = MOTION_INPUTS
    """The input messages the estimate depends on (levels, body motion, VDC2)."""

    def __init__(self, vehicle: Vehicle, gains: ObserverGains | None = None) -> None:
        self.vehicle = vehicle
        if gains is None:
            gains = ObserverGains.from_table(vehicle.sections.get("observer", {}), vehicle.source)
        self.gains = gains
        self.m = model_arrays(vehicle)
        self.gain_table = self._gain_table()
        """:func:`smo_step`'s g (6, 8) or :func:`kf_step`'s (N_KF_ROWS, 12)."""
        self.settings = observer_settings(gains, self.kalman)
        """The packed settings (:func:`observer_settings`)."""
        self._st = np.zeros((N_ST, N_DOF))
        self._pv = preview_state()
        self.scalars = np.zeros(N_OB)
        """The scalar state (fields OB_*), updated in place by :func:`observer_cycle`."""
        self.reset()

    def _gain_table(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """:func:`observer_cycle`'s state, gain and model arguments, in its order
        (st … sc)."""
        return (self._st, self._pv, self.scalars, self.gain_table, self.m.wheel, self.m.scalar)

    @property
    def restarts(self) -> int:
        """Restarts from the measurement after a gap longer than ``max_gap_s``."""
        return int(self.scalars[OB_RESTARTS])

    @property
    def missing(self) -> int:
        """Measurement entries missing (NaN, held) since the reset, as the baselines count."""
        return int(self.scalars[OB_MISSING])

    @property
    def x1(self) -> np.ndarray:
        """q̂ (8,) [m, m, rad]."""
        return self._st[X1]

    @property
    def v2(self) -> np.ndarray:
        """Sliding mode observer: the equivalent output injection of step 2 (8,) [m/s²,
        rad/s²]. Kalman filter: the steer level innovation mean square [m²], the design
        in use, the time since the start [s], the cycles since the start and, in entries
        6 and 7, the unknown heave and roll accelerations (:func:`kf_step`)."""
        return self._st[V2]

    @property
    def spring_scale(self) -> float:
        """The scale in use on the file's spring rates [-]
        (:mod:`service.estimation.stiffness`; 1 until identified, and in the sliding
        mode observer, which does not identify them)."""
        return float(spring_scale(identifier(self._st)))

    @property
    def spring_cubic(self) -> float:
        """The identified cubic term c·β on the file's spring rates [1/m²] (the springs'
        cubic coefficient is this times ks; 0 until identified, and in the sliding mode
        observer)."""
        return float(spring_cubic(identifier(self._st)))

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Start over; x0 = [q̂, q̂̇] (16,) or None: initialised from the first measurement."""
        observer_reset(self._st, self._pv, self.scalars, False)
        if x0 is not None:
            x0 = np.asarray(x0, float)
            if x0.shape != (2 * N_DOF,) or not np.isfinite(x0).all():
                raise EstimationError(f"{self.name}: x0 must be 16 finite numbers, got {x0!r}")
            self._st[X1] = self._st[YP] = x0[:N_DOF]
            self._st[UR, :N_WHEELS] = wheel_positions(x0[:N_DOF], self.m)
            self._st[X2] = x0[N_DOF:]
            self.scalars[OB_STARTED] = 1.0

    def step(self, m: Measurement, dt: float) -> Estimate:
        """One sensor cycle of dt [s] (:func:`observer_cycle`): the sub-stepped
        estimator, then F̂n, LTR and û.

        Raises :class:`~service.errors.EstimationError` for a dt that is not a
        positive number and when the state diverged (non-finite or beyond
        :data:`Q_BOUNDS`); restarts from the measurement after a gap (dt >
        ``max_gap_s``), keeping the onboard weighing and the spring rate's
        identification (the vehicle's mass and springs have not changed in a gap; a
        reset, or a divergence, starts them over too), and integrates one nominal
        cycle after it, never the gap (:func:`~service.estimation.estimator.gap_rule`).
        """
        out = np.empty(N_OUT)
        failed, veh, valid = observer_cycle(
            m.t,
            np.ascontiguousarray(m.q, dtype=float),
            m.ay_meas,
            fresh_speed(m.speed, m.inputs_fresh),
            m.fresh,
            dt,
            *self.arrays,
            self.settings,
            out,
        )
        if failed:
            raise EstimationError(failure_message(failed, m.t, dt, self.x1, self.name))
        # positional, in Estimate's field order (t, q, qd, qdd, fn, ltr_axles, ltr_vehicle, u,
        # valid)
        return Estimate(
            m.t, out[S_Q], out[S_QD], out[S_QDD], out[S_FN], out[S_LTR], veh, out[S_U], valid
        )


class SlidingModeObserver(ObserverCycle):
    """The onboard estimator ``smo``: the sliding mode observer of MODEL.md §5
    (:func:`smo_step`; the gains h1 … tau2 of ``[observer]``; with ``smo_weighing`` the
    onboard weighing and the spring identification in its model)."""

    name = "smo"

    def _gain_table(self) -> np.ndarray:
        gains = self.gains
        g = np.zeros((N_SMO_ROWS, KF_COLS))
        g[:SMO_ID, :N_DOF] = [gains.rows(k) for k in ("h1", "eps1", "tau1", "h2", "eps2", "tau2")]
        if gains.smo_weighing:
            g[SMO_ID:] = identification_table(self.vehicle, gains, gains.design_cycle_s)
        return g


class RoadStateKalmanFilter(ObserverCycle):
    """The baseline ``kf``, the road-state Kalman filter (once the observer's
    "noise-aware form"): a gain-scheduled steady-state Kalman filter on the
    nominal model with road, road-slope and unknown heave and roll acceleration
    states, the wheelbase preview, the onboard weighing and the spring identification
    (:func:`kf_step`, its gains from :func:`kf_gain_table`)."""

    name = "kf"
    kalman = True

    def _gain_table(self) -> np.ndarray:
        vehicle, gains = self.vehicle, self.gains
        ident = identification_table(vehicle, gains, gains.design_cycle_s)
        return kf_gain_table(
            self.m, gains, wheel_offsets(vehicle), ident[ID_W : ID_W + 2], ident[ID_KS:]
        )
