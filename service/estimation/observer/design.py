"""The road-state Kalman filter's design: the linearised model, the steady-state Kalman gains
per road and speed, the wheelbase preview's gains, the start-up gains, the gain table."""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from service.errors import ConfigError
from service.estimation.estimator import NOMINAL_CYCLE_S
from service.estimation.observer.gains import ROW_KIND, ObserverGains
from service.estimation.observer.layout import (
    _KF_D,
    _KF_S,
    _KF_U,
    KF_ADAPT,
    KF_BLOCK,
    KF_COLS,
    KF_EPS,
    KF_KLAG,
    KF_KNP,
    KF_KS,
    KF_RHO,
    KF_S2,
    KF_START,
    KF_W,
    KF_WC,
    KF_X,
    N_GRID,
    N_KF,
    N_KF_PV,
    N_KF_ROWS,
    N_START,
)
from service.estimation.preview import N_PREVIEW, PV_LAG
from service.estimation.stiffness import N_TABLE_ROWS
from service.vehicle.model import ITH, IZ, N_DOF, ModelArrays, Y, accelerations_reference
from service.vehicle.params import N_WHEELS

_N0 = 0.1
"""ISO 8608's reference spatial frequency n0 [cycle/m]."""
_STEER = slice(0, 2)
"""The steer wheels, whose innovations select the design (the preview leaves them
alone)."""


def _linear_model(m: ModelArrays, wc: float) -> np.ndarray:
    """The continuous-time system matrix (30, 30) of [q, q̇, u_r, u̇_r, d] at rest (a_y =
    0): the nominal accelerations linearised by central differences of
    :func:`service.vehicle.model.accelerations_reference`, the body accelerations d entering
    as in :func:`_add_body_accel`, u_r' = u̇_r, u̇_r' = −ω_c·u̇_r, d' = 0."""
    a = np.zeros((N_KF, N_KF))
    a[:N_DOF, N_DOF:_KF_U] = np.eye(N_DOF)
    a[_KF_U:_KF_S, _KF_S:_KF_D] = np.eye(N_WHEELS)
    a[_KF_S:_KF_D, _KF_S:_KF_D] = -wc * np.eye(N_WHEELS)
    zero_ud = np.zeros(N_WHEELS)
    h = 1e-6
    for c in range(_KF_S):
        d = np.zeros(_KF_S)
        d[c] = h
        fp, _ = accelerations_reference(d[:8], d[8:16], d[16:], zero_ud, 0.0, m)
        fm, _ = accelerations_reference(-d[:8], -d[8:16], -d[16:], zero_ud, 0.0, m)
        a[N_DOF:_KF_U, c] = (fp - fm) / (2 * h)
    a[N_DOF : N_DOF + N_WHEELS, _KF_D] = 1.0
    a[N_DOF : N_DOF + N_WHEELS, _KF_D + 1] = m.wheel[:, Y]
    a[N_DOF + IZ, _KF_D] = 1.0
    a[N_DOF + ITH, _KF_D + 1] = 1.0
    return a


def road_inputs(gains: ObserverGains) -> np.ndarray:
    """The road inputs Gd(n0)·V (N_GRID,) [m³/s] of the designs, log-spaced from the
    smoothest road at the lowest speed to the roughest at the highest."""
    lo = gains.road_gd0_min_m3 * gains.speed_min_m_s
    hi = gains.road_gd0_max_m3 * gains.speed_max_m_s
    return np.geomspace(lo, max(lo, hi), N_GRID)


def corner_frequency(gains: ObserverGains) -> float:
    """ω_c = 2π·road_cutoff_n·V at the geometric-mean speed of the range [rad/s]."""
    return 2 * math.pi * gains.road_cutoff_n * math.sqrt(gains.speed_min_m_s * gains.speed_max_m_s)


def _design_model(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The discrete design model of :func:`kf_design` over dt [s]: Φ (30, 30),
    the process noise Qd (30, 30) (Van Loan), C (8, 30) and the measurement noise R
    (8, 8)."""
    wc = corner_frequency(gains)
    a = _linear_model(m, wc)
    qc = np.zeros((N_KF, N_KF))
    sa = np.asarray(gains.accel_noise, float)[ROW_KIND]
    qc[N_DOF:_KF_U, N_DOF:_KF_U] = np.diag(sa**2 * NOMINAL_CYCLE_S)
    slope_psd = (2 * math.pi * _N0) ** 2 * road_input  # one-sided [m²/s]
    qc[_KF_S:_KF_D, _KF_S:_KF_D] = wc**2 * slope_psd / 2 * np.eye(N_WHEELS)
    qc[_KF_D:, _KF_D:] = np.diag([gains.heave_walk**2, gains.roll_walk**2])
    vl = scipy.linalg.expm(np.block([[-a, qc], [np.zeros_like(a), a.T]]) * dt)
    phi = vl[N_KF:, N_KF:].T
    qd = phi @ vl[:N_KF, N_KF:]
    c = np.zeros((N_DOF, N_KF))
    c[:, :N_DOF] = np.eye(N_DOF)
    r = np.diag([gains.level_var_m2] * N_WHEELS + [gains.heave_noise_m**2, gains.roll_noise_rad**2])
    return phi, (qd + qd.T) / 2, c, r


def filter_riccati(
    phi: np.ndarray, c: np.ndarray, q: np.ndarray, r: np.ndarray, iterations: int = 64
) -> np.ndarray:
    """The a priori steady-state covariance P of the filter x⁺ = Φx + w, y = Cx + v
    (the discrete algebraic Riccati equation P = Φ(P − PCᵀ(CPCᵀ + R)⁻¹CP)Φᵀ + Q, what
    ``scipy.linalg.solve_discrete_are(Φᵀ, Cᵀ, Q, R)`` solves) by the structured
    doubling algorithm (quadratic convergence; it also solves the preview designs,
    whose ill-conditioned pencil scipy's QZ reordering refuses). Raises
    :class:`~service.errors.ConfigError` if it does not converge."""
    a, h = phi.T.copy(), q.copy()
    gm = c.T @ np.linalg.solve(r, c)
    eye = np.eye(len(phi))
    for _ in range(iterations):
        w = eye + gm @ h
        wa, wg = np.linalg.solve(w, a), np.linalg.solve(w, gm)
        gm = gm + a @ wg @ a.T
        h = h + a.T @ h @ wa
        a = a @ wa
        if np.abs(a).max() < 1e-13:
            break
    p = (h + h.T) / 2
    s = c @ p @ c.T + r
    residual = phi @ (p - p @ c.T @ np.linalg.solve(s, c @ p)) @ phi.T + q - p
    if not (np.isfinite(p).all() and np.abs(residual).max() <= 1e-8 * max(np.abs(p).max(), 1e-30)):
        raise ConfigError(
            "observer: no steady-state Kalman design (the Riccati iteration did not converge)"
        )
    return p


def kf_design(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float = NOMINAL_CYCLE_S
) -> tuple[np.ndarray, np.ndarray]:
    """The steady-state Kalman gain of the road-state Kalman filter for one road input, from
    the parameters and the sensor figures of ``gains`` (no tuning per scenario).

    The design model: the nominal model linearised at rest (:func:`_linear_model`)
    with a road state per wheel whose slope is Gauss–Markov, u̇_r' = −ω_c·u̇_r + w,
    w white with the intensity that gives ISO 8608's flat slope spectrum below the
    corner, G_u̇(f) = (2π·n0)²·Gd(n0)·V (one-sided), for road_input = Gd(n0)·V
    [m³/s] (ω_c: :func:`corner_frequency`); white unmodelled accelerations of
    σ = accel_noise per kind over one cycle on the q̇ rows; random-walk unknown
    accelerations of heave and roll (heave_walk, roll_walk: a payload, a roll moment the nominal
    model does not know); y = q with the sensors' white noise (plus the level
    quantisation, step²/12). Discretised exactly over dt [s] (Van Loan), the a
    priori covariance from the discrete algebraic Riccati equation (scipy's solver, or
    :func:`filter_riccati` where scipy's reordering refuses the pencil). Returns K
    (30, 8), the correction of the state by the innovation y − q̂⁻, and σ of each
    innovation (8,) [m, m, rad]. Raises :class:`~service.errors.ConfigError` if the
    design has no stabilising solution.
    """
    phi, qd, c, r = _design_model(m, gains, road_input, dt)
    try:
        p = scipy.linalg.solve_discrete_are(phi.T, c.T, qd, r)
    except (np.linalg.LinAlgError, ValueError):
        # scipy's QZ reordering refuses some ill-conditioned pencils (scipy 1.17 on the
        # mismatch table's vehicles): the structured doubling solves the same equation
        p = filter_riccati(phi, c, qd, r)
    s = c @ p @ c.T + r
    k = p @ c.T @ np.linalg.inv(s)
    return k, np.sqrt(np.diag(s))


def preview_design(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float = NOMINAL_CYCLE_S
) -> tuple[np.ndarray, np.ndarray, float]:
    """The wheelbase preview's part of the design for one road input
    (:mod:`service.estimation.preview`), on :func:`kf_design`'s model.

    The steer road's fixed-lag smoother: the state augmented by PV_LAG delayed copies
    of the two steer road states (lag_1(k+1) = û_r(k), lag_j(k+1) = lag_j−1(k)); its
    steady-state gain's lag rows K_lag (2·PV_LAG, 8) correct them by each cycle's level
    innovations, and its a posteriori variance at the full lag is the smoothed steer
    road's. The preview measurement of a rear road, p_i = u_r,i − b_i + v, has that
    variance plus preview_track_m² (white v), through an offset b_i per rear wheel,
    a random walk of preview_offset_walk [m/√s]. Returns K_lag, the gain with the
    preview K_pv (34, 12) (columns: the eight measured coordinates, then the four
    previews; rows: the 30 states and the offsets) and the preview's σ [m].
    """
    phi, qd, c, r = _design_model(m, gains, road_input, dt)
    n_lag = 2 * PV_LAG
    n1 = N_KF + n_lag
    f1 = np.zeros((n1, n1))
    f1[:N_KF, :N_KF] = phi
    f1[N_KF : N_KF + 2, _KF_U : _KF_U + 2] = np.eye(2)
    for j in range(1, PV_LAG):
        f1[N_KF + 2 * j : N_KF + 2 * j + 2, N_KF + 2 * j - 2 : N_KF + 2 * j] = np.eye(2)
    q1 = np.zeros((n1, n1))
    q1[:N_KF, :N_KF] = qd
    c1 = np.zeros((N_DOF, n1))
    c1[:, :N_KF] = c
    p1 = filter_riccati(f1, c1, q1, r)
    s1 = c1 @ p1 @ c1.T + r
    k1 = p1 @ c1.T @ np.linalg.inv(s1)
    post = np.diag(p1 - k1 @ s1 @ k1.T)
    sigma_p = math.sqrt(float(np.mean(post[n1 - 2 :])) + gains.preview_track_m**2)
    f2 = np.eye(N_KF_PV)
    f2[:N_KF, :N_KF] = phi
    q2 = np.zeros((N_KF_PV, N_KF_PV))
    q2[:N_KF, :N_KF] = qd
    q2[N_KF:, N_KF:] = gains.preview_offset_walk**2 * dt * np.eye(N_PREVIEW)
    c2 = np.zeros((KF_COLS, N_KF_PV))
    c2[:N_DOF, :N_KF] = c
    for j in range(N_PREVIEW):
        c2[N_DOF + j, _KF_U + 2 + j] = 1.0
        c2[N_DOF + j, N_KF + j] = -1.0
    r2 = scipy.linalg.block_diag(r, sigma_p**2 * np.eye(N_PREVIEW))
    p2 = filter_riccati(f2, c2, q2, r2)
    k2 = p2 @ c2.T @ np.linalg.inv(c2 @ p2 @ c2.T + r2)
    return k1[N_KF:], k2, sigma_p


def start_gains(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float = NOMINAL_CYCLE_S
) -> np.ndarray:
    """The gains K_k (N_START, 30, 8) of the first cycles after a start, for one road
    input: the time-varying Kalman filter of :func:`kf_design`'s model from
    an a priori covariance start_sigma_factor² × the steady state's (a state known
    only as well as a measurement and a guess of the rates), P_k+1 = Φ(P_k −
    K_k·C·P_k)Φᵀ + Q; they fall to the steady-state gain as P_k does, so a wrong start
    converges at the transient's rate instead of the steady filter's."""
    phi, qd, c, r = _design_model(m, gains, road_input, dt)
    p = gains.start_sigma_factor**2 * filter_riccati(phi, c, qd, r)
    out = np.empty((N_START, N_KF, N_DOF))
    for k in range(N_START):
        s = c @ p @ c.T + r
        out[k] = p @ c.T @ np.linalg.inv(s)
        p = phi @ (p - out[k] @ c @ p) @ phi.T + qd
        p = (p + p.T) / 2
    return out


def kf_gain_table(
    m: ModelArrays,
    gains: ObserverGains,
    x_m: np.ndarray,
    weighing: np.ndarray | None = None,
    stiffness: np.ndarray | None = None,
) -> np.ndarray:
    """The packed gain table (N_KF_ROWS, 12) of :func:`kf_step` for wheels x_m (6,) [m]
    behind the steer axle (:func:`wheel_offsets`): per design of
    :func:`road_inputs` a block of :data:`KF_BLOCK` rows, K with the preview (rows
    0..33), K without it (:data:`KF_KNP`), the steer smoother's lag rows
    (:data:`KF_KLAG`), the layer half-widths ε = layer_sigmas·σ_innovation, the outer
    amplitudes ρ = outer_gain·ε, ω_c [rad/s] (:data:`KF_EPS`, :data:`KF_RHO`,
    :data:`KF_WC` within the block); then the innovation variance of the steer levels
    per design (:data:`KF_S2`), adapt_s, converge_s and the preview switch
    (:data:`KF_ADAPT`), the wheels' x_m (:data:`KF_X`), the weighing rows
    (:func:`weighing_table`, zero: none), the spring rate's identification
    (:func:`service.estimation.stiffness.stiffness_table`, :data:`KF_KS`, zero: none) and the
    start-up gains of the middle design, the one of the first cycles
    (:data:`KF_START`)."""
    g = np.zeros((N_KF_ROWS, KF_COLS))
    for b, road in enumerate(road_inputs(gains)):
        k, sigma = kf_design(m, gains, float(road), gains.design_cycle_s)
        block = g[b * KF_BLOCK : (b + 1) * KF_BLOCK]
        block[KF_KNP : KF_KNP + N_KF, :N_DOF] = k
        if gains.preview:
            k_lag, k_pv, _ = preview_design(m, gains, float(road), gains.design_cycle_s)
            block[:N_KF_PV] = k_pv
            block[KF_KLAG : KF_KLAG + 2 * PV_LAG, :N_DOF] = k_lag
        block[KF_EPS, :N_DOF] = gains.layer_sigmas * sigma
        block[KF_RHO, :N_DOF] = gains.outer_gain * block[KF_EPS, :N_DOF]
        block[KF_WC, 0] = corner_frequency(gains)
        g[KF_S2, b] = np.mean(sigma[_STEER] ** 2)
    g[KF_ADAPT, 0] = gains.adapt_s
    g[KF_ADAPT, 1] = gains.converge_s
    g[KF_ADAPT, 2] = 1.0 if gains.preview else 0.0
    g[KF_X, :N_WHEELS] = x_m
    if weighing is not None:
        g[KF_W : KF_W + 2] = weighing
    if stiffness is not None:
        g[KF_KS : KF_KS + N_TABLE_ROWS] = stiffness
    middle = float(road_inputs(gains)[N_GRID // 2])  # the design of the first cycles
    start = start_gains(m, gains, middle, gains.design_cycle_s)
    g[KF_START:, :N_DOF] = start.reshape(N_START * N_KF, N_DOF)
    return g
