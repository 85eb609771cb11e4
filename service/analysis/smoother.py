"""Offline smoothed estimate of the six vertical tyre forces (``rollover analyze``).

A recorded drive need not be estimated causally. :func:`smooth` runs a
forward–backward pass (Kalman filter, then Rauch–Tung–Striebel) over a linear
form of the same 8-DOF model (:mod:`service.vehicle.model`) with the road under each
wheel as states, as the UKF's model (:mod:`service.estimation.ukf`), and returns the wheel
loads, the LTRs and the road at every cycle of the log.

**Model** (24 states, continuous time, discretised exactly per 10 ms cycle)::

    x = [q1..q6, z, θ,  q̇1..q̇6, ż, θ̇,  u1..u6,  d_z, d_θ]
         [m, m, rad]    [m/s, m/s, rad/s]  [m]   [N, N·m]

* the equations of MODEL.md §3 linearised about static equilibrium (sin θ ≈ θ,
  cos θ ≈ 1: at the 2.7° of a 0.3 g manoeuvre that is 2·10⁻⁵ m at the wheels),
  ΔFt_i = kt_i·(u_i − z_w,i), suspension springs, dampers and anti-roll bars of
  the parameter file; the roll moment Ms·h_r·a_m from the IMU's specific force
  a_m = a_y·cos θ + g·sin θ (a known input, MODEL.md §2);
* u_i a random walk whose intensity is the ISO 8608 design road at the measured
  speed, q_u = (2π·n0)²·Gd(n0)·v/2 [m²/s] (the UKF's prior, see there);
* white force noise on the wheel and body rows (the model's force errors);
* d_z, d_θ: slowly varying force and moment on the body (random walks). The level
  sensors read relative to the parameter file's ride height, so a payload change
  shows up as level offsets −ΔMs_j·g/(2·ks_j); the wheels' road states absorb
  them (F̂n_i = Fc_i − ks_i·δ_i, the actual load), and d_z, d_θ take the matching
  body load, which the model would otherwise read as a heave or roll acceleration.
  Level and roll biases go the same way.

**Damper asymmetry** (``[smoother] plant_dampers``, on by default). Truck dampers
are stiffer in rebound than in bound; the parameter file records the ratio in
``[plant] rebound_ratio`` (mean rate kept equal to cs). A linear model cannot
carry it; the force it misses, δ_i = (c(q̇_i) − cs_i)·q̇_i = cs_i·(r−1)/(r+1)·|q̇_i|,
goes straight into the estimated tyre force (the wheel's Newton equation), and on a
rough road it is a large part of the error. So the pass is run twice: the second
pass takes δ_i from the first pass's smoothed q̇ as a known input force (a third
pass changes next to nothing). With ``plant_dampers = false`` one pass over the
nominal model.

**Wheelbase preview** (``[smoother] preview``, on by default). The drive and
trailer wheels run in the steer wheels' tracks: the road under wheel i at distance
s is the steer road of its side at s − x_m,i (``x_m`` of the vehicle file, 3.8 and
11 m). After the passes above, a last pass over 28 states (the 24 and an offset b
per rear wheel) takes, as four more measurements, p_i = û_steer(s − x_m,i) =
u_i − b_i + v: û_steer the previous pass's smoothed steer road, s = ∫ speed dt on
the 10 ms grid, v white of σ_p² = the smoothed steer road's steady-state variance
(the RTS covariance at the bin's speed) + ``preview_track_m``² (1 mm, the
observer's figure: track offsets, twin tyres); b a
random walk of ``preview_offset_walk`` (0.2 mm/√s) that takes up the level
sensors' zero offsets, started at the median of the first 3 s of the previous
pass's u_i − p_i. No preview where the speed is NaN or negative (the distance
restarts after it), below ``preview_min_speed_m_s``, where s − x_m was not driven
since (inside the rows given: the smoother's windows get none across their edges),
or where the steer wheel carries under 10 % of its static load. A segment without
any preview keeps the passes above unchanged, so a drive without speed smooths
exactly as with ``preview = false``. It lowers the rear wheels' error more on the
class B scenarios than on ``straight-iso-c``, where the preview's σ_p is above the
rear road states' own error; the steer wheels, which no preview reaches, are
unchanged (the figures: docs/analysis.md).

**Gains.** Steady-state: for each of ``speed_bins`` speeds (geometric from
``min_speed_m_s`` to ``max_speed_m_s``) the discrete algebraic Riccati equation
gives the predicted covariance P, the Kalman gain K and the RTS gain
G = P_f·Φᵀ·P⁻¹; a cycle uses the bin nearest its measured speed. That makes a
cycle a few 24×24 matrix-vector products (compiled) and keeps no covariance per
cycle: memory is the filtered state, 24 numbers a cycle. Noise figures are those
of CAN.md's sensors (level 0.2 mm, heave 0.5 mm, roll 0.02°), the road the
UKF's design road; all in ``[smoother]``.

**Missing data.** An entry that is NaN, or a message whose values repeat exactly
(the parser holds a dropped frame's last values: with 0.2 mm of noise at a
0.05 mm resolution an exact repeat of every signal of a message is a dropped
frame), or a cycle that is not ``fresh``, is not used: its innovation is zero
(the steady-state gain's other columns stay). A cycle of dt = m × 10 ms is m − 1
cycles without a measurement and then this one; a gap longer than
``max_gap_s`` ends the segment, and the next one starts afresh.

**Start.** Each segment starts from its first measurement, at rest, with the
road in static balance; the backward pass carries the later data back to it, so
the loads are within 1 % of Fc after a few cycles.

**Accuracy**: the measured figures are in docs/analysis.md. What limits it: the
road content that the wheels see between samples and the 0.2 mm level noise; a
linear estimator fitted on the truth of other seeds with 30 samples of lag on each
side does no better on ``lane-change`` (without preview).

service/ never imports sim/.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numba import njit

from service.config import POSITIVE, config_number
from service.errors import ConfigError, EstimationError
from service.estimation.estimator import NOMINAL_CYCLE_S, Measurement
from service.estimation.inputs import INPUT_MESSAGES, fresh_speed
from service.estimation.observer.design import filter_riccati
from service.estimation.observer.identification import wheel_offsets
from service.estimation.preview import N_PREVIEW, PV_MIN_LOAD, PV_MIN_SPEED_M_S
from service.vehicle.model import (
    ARB,
    CS_BOUND,
    FC,
    GEO,
    ITH,
    IX,
    IZ,
    KS,
    KT,
    MS,
    MSHR,
    MU,
    N_DOF,
    PARTNER,
    ModelArrays,
    S,
    Y,
    ltr,
    model_arrays,
)
from service.vehicle.params import N_WHEELS, Vehicle

log = logging.getLogger(__name__)

N_X = 2 * N_DOF + N_WHEELS + 2
"""Dimension of the smoother's state [q, q̇, u, d_z, d_θ] (24)."""
IU = 2 * N_DOF
"""Index of u1 in the state."""
ID = IU + N_WHEELS
"""Index of d_z (d_θ follows)."""
N_IN = 1 + N_WHEELS
"""Known inputs: the IMU's specific force a_m [m/s²], the damper forces δ_i [N]."""
N_XP = N_X + N_PREVIEW
"""States of the preview pass: the 24, then an offset b per previewed wheel."""
N_YP = N_DOF + N_PREVIEW
"""Measurements of the preview pass: q (8), then the previews (4)."""
ISO_N0 = 0.1
"""Reference spatial frequency of ISO 8608 [cycle/m]."""
MESSAGE_GROUPS = ((0, 4), (4, 6), (6, 8))
"""Slices of q carried by one CAN message each (tractor levels, trailer levels,
body motion): a dropped frame repeats all of them."""

SMOOTHER_DEFAULTS: dict[str, float | bool] = {
    "level_noise_m": 0.2e-3,
    "heave_noise_m": 0.5e-3,
    "roll_noise_rad": math.radians(0.02),
    "wheel_accel_asd": 0.1,
    "heave_accel_asd": 0.3,
    "roll_accel_asd": 0.1,
    "offset_force_asd": 1.0,
    "road_gd0_m3": 128e-6,
    "min_speed_m_s": 5.0,
    "max_speed_m_s": 40.0,
    "fallback_speed_m_s": 25.0,
    "speed_bins": 12,
    "max_gap_s": 0.5,
    "plant_dampers": True,
    "preview": True,
    "preview_track_m": 1.0e-3,
    "preview_offset_walk": 0.2e-3,
    "preview_min_speed_m_s": PV_MIN_SPEED_M_S,
}
"""The ``[smoother]`` keys and their defaults.

level/heave/roll_noise: white measurement noise σ [m, m, rad] (CAN.md's sensors);
wheel/heave/roll_accel_asd: amplitude spectral density of the white acceleration
noise on the wheel rows, z [m/s²/√Hz] and θ [rad/s²/√Hz]; offset_force_asd: of
the random walks d_z [N/√s] and d_θ [N·m/√s]; road_gd0_m3: design road Gd(n0)
[m³] (the UKF's, the ISO class B/C boundary); min/max_speed_m_s: range of the
gain table's speeds, fallback_speed_m_s while the speed is unknown [m/s];
speed_bins: speeds in the table [-]; max_gap_s: a longer cycle starts a new
segment [s]; plant_dampers: take the damper asymmetry of ``[plant]
rebound_ratio`` into the second pass (TOML boolean); preview: the wheelbase
preview pass (TOML boolean); preview_track_m: RMS difference between the road
under a rear wheel and the steer wheel's at the same distance [m] (the observer's
figure); preview_offset_walk: random walk of the preview offsets [m/√s];
preview_min_speed_m_s: no preview below this speed [m/s].
"""
_INT_KEYS = ("speed_bins",)
_BOOL_KEYS = ("plant_dampers", "preview")


def smoother_config(vehicle: Vehicle) -> dict[str, Any]:
    """The ``[smoother]`` table of the vehicle file checked and merged over the defaults.

    Raises ConfigError naming the file and the key (unknown key, not a number,
    not finite, out of range, not a boolean).
    """
    raw: Mapping[str, Any] = vehicle.sections.get("smoother", {})
    src = vehicle.source
    cfg: dict[str, Any] = dict(SMOOTHER_DEFAULTS)
    for key, value in raw.items():
        where = f"{src}: key 'smoother.{key}'"
        if key not in SMOOTHER_DEFAULTS:
            known = ", ".join(SMOOTHER_DEFAULTS)
            raise ConfigError(f"{src}: unknown key 'smoother.{key}' (known: {known})")
        if key in _BOOL_KEYS:
            if not isinstance(value, bool):
                raise ConfigError(f"{where} must be true or false, got {value!r}")
            cfg[key] = value
            continue
        x = config_number(where, value, POSITIVE)
        if key in _INT_KEYS and x != int(x):
            raise ConfigError(f"{where} must be an integer >= 1, got {value!r}")
        cfg[key] = x
    if not cfg["min_speed_m_s"] <= cfg["fallback_speed_m_s"] <= cfg["max_speed_m_s"]:
        raise ConfigError(
            f"{src}: keys 'smoother.min_speed_m_s' <= 'smoother.fallback_speed_m_s' "
            "<= 'smoother.max_speed_m_s' must hold"
        )
    if cfg["max_gap_s"] < NOMINAL_CYCLE_S:
        raise ConfigError(
            f"{src}: key 'smoother.max_gap_s' must be >= {NOMINAL_CYCLE_S} s, "
            f"got {cfg['max_gap_s']!r}"
        )
    return cfg


@dataclass
class SmoothedSeries:
    """The smoothed estimate of a recorded drive, one row per measurement.

    fn: (n, 6) wheel loads [N]; ltr_axles: (n, 3) LTR per axle group [-];
    ltr_vehicle: (n,) [-]; u: (n, 6) road under each wheel [m] (relative to the
    static level; the tyre force's road, tyre damping included). NaN where a
    segment has no measurement at all.
    """

    fn: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: np.ndarray
    u: np.ndarray


# ---------------------------------------------------------------------- the model
def continuous_model(m: ModelArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ẋ = A·x + B·[a_m, δ1..δ6] of the linearised nominal model.

    Returns A (24, 24), B (24, 7) and the output map D (6, 24) of the tyre force
    deviations, ΔFt_i = D_i·x = kt_i·(u_i − z − y_i·θ + q_i) [N]. δ_i [N] is an
    extra suspension force on wheel i (upward on the wheel, downward on the body).
    """
    w, sc = m.wheel, m.scalar
    fs = np.zeros((N_WHEELS, N_X))  # Fs_i = fs_i · x
    dft = np.zeros((N_WHEELS, N_X))
    for i in range(N_WHEELS):
        p = int(w[i, PARTNER])
        fs[i, i] += w[i, KS] + w[i, ARB]
        fs[i, p] -= w[i, ARB]
        fs[i, N_DOF + i] += w[i, CS_BOUND]
        dft[i, IU + i] = w[i, KT]
        dft[i, i] = w[i, KT]
        dft[i, 6] = -w[i, KT]
        dft[i, ITH] = -w[i, KT] * w[i, Y]
    zdd = -fs.sum(axis=0)
    zdd[ID] += 1.0
    zdd /= sc[MS]
    thdd = -(w[:, Y, None] * fs).sum(axis=0)
    thdd[ID + 1] += 1.0
    thdd /= sc[IX]
    a = np.zeros((N_X, N_X))
    b = np.zeros((N_X, N_IN))
    a[:N_DOF, N_DOF : 2 * N_DOF] = np.eye(N_DOF)
    for i in range(N_WHEELS):
        a[N_DOF + i] = zdd + w[i, Y] * thdd - (fs[i] + dft[i]) / w[i, MU]
    a[N_DOF + 6] = zdd
    a[N_DOF + 7] = thdd
    # known inputs: roll moment Ms·h_r·a_m; damper force δ_j on wheel j
    b_th = sc[MSHR] / sc[IX]
    b[N_DOF + 7, 0] = b_th
    for i in range(N_WHEELS):
        b[N_DOF + i, 0] = w[i, Y] * b_th
    for j in range(N_WHEELS):
        dz, dth = -1.0 / sc[MS], -w[j, Y] / sc[IX]
        b[N_DOF + 6, 1 + j] = dz
        b[N_DOF + 7, 1 + j] = dth
        for i in range(N_WHEELS):
            b[N_DOF + i, 1 + j] = dz + w[i, Y] * dth
        b[N_DOF + j, 1 + j] -= 1.0 / w[j, MU]
    return a, b, dft


def process_noise(m: ModelArrays, cfg: Mapping[str, Any], speed: float) -> np.ndarray:
    """Continuous process-noise intensity Qc (24, 24) at ``speed`` [m/s]."""
    w = m.wheel
    gn = np.zeros((N_X, 16))
    qn = np.zeros(16)
    for i in range(N_WHEELS):
        gn[N_DOF + i, i] = -1.0  # wheel force error: z̈_w,i, which q̈_i sees negated
        gn[N_DOF + i, 6] = 1.0
        gn[N_DOF + i, ITH] = w[i, Y]
        gn[IU + i, 8 + i] = 1.0
        qn[i] = cfg["wheel_accel_asd"] ** 2
    gn[N_DOF + 6, 6] = 1.0
    gn[N_DOF + ITH, ITH] = 1.0
    qn[6] = cfg["heave_accel_asd"] ** 2
    qn[ITH] = cfg["roll_accel_asd"] ** 2
    qn[8:14] = (2 * math.pi * ISO_N0) ** 2 * cfg["road_gd0_m3"] * speed / 2.0
    gn[ID, 14] = gn[ID + 1, 15] = 1.0
    qn[14:16] = cfg["offset_force_asd"] ** 2
    return gn @ np.diag(qn) @ gn.T


def discretise_noise(a: np.ndarray, qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Φ and Q_d over dt [s] (Van Loan)."""
    n = a.shape[0]
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -a
    vl[:n, n:] = qc
    vl[n:, n:] = a.T
    e = sla.expm(vl * dt)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    return phi, 0.5 * (qd + qd.T)


def discretise_input(a: np.ndarray, b: np.ndarray, dt: float) -> np.ndarray:
    """B_d over dt [s] (zero-order hold)."""
    n = a.shape[0]
    ab = np.zeros((n + b.shape[1], n + b.shape[1]))
    ab[:n, :n] = a
    ab[:n, n:] = b
    return sla.expm(ab * dt)[:n, n:]


@dataclass(frozen=True)
class PreviewDesign:
    """The steady-state gains of the preview pass (:data:`N_XP` states, :data:`N_YP`
    measurements) per speed bin of the design.

    phi (28, 28), bd (28, 7): one cycle; c (12, 28): the eight measured coordinates,
    then the previews u_i − b_i of the wheels 2..5; k (nb, 28, 12), g (nb, 28, 28):
    Kalman and RTS gains; sigma (nb,): the preview noise σ_p [m] (the smoothed steer
    road's steady-state σ at the bin's speed, with ``preview_track_m``).
    """

    phi: np.ndarray
    bd: np.ndarray
    c: np.ndarray
    k: np.ndarray
    g: np.ndarray
    sigma: np.ndarray


@dataclass(frozen=True)
class SmootherDesign:
    """The steady-state gains of the smoother for one vehicle and configuration.

    phi (24, 24), bd (24, 7): one 10 ms cycle; speeds (nb,) [m/s]; k (nb, 24, 8)
    Kalman gains; g (nb, 24, 24) RTS gains; p (nb, 24, 24) predicted covariances;
    r (8, 8) measurement noise; qd (nb, 24, 24) discrete process noise; dft (6, 24)
    tyre-force map; arrays: the nominal model tables.
    """

    phi: np.ndarray
    bd: np.ndarray
    speeds: np.ndarray
    k: np.ndarray
    g: np.ndarray
    p: np.ndarray
    r: np.ndarray
    qd: np.ndarray
    dft: np.ndarray
    arrays: ModelArrays
    config: dict[str, Any]
    preview: PreviewDesign | None = None

    def bin_of(self, speed: np.ndarray) -> np.ndarray:
        """Index of the table speed nearest (in log) to each speed [m/s] (NaN: fallback)."""
        c = self.config
        v = np.where(np.isfinite(speed), np.abs(speed), c["fallback_speed_m_s"])
        v = np.clip(v, c["min_speed_m_s"], c["max_speed_m_s"])
        mids = np.sqrt(self.speeds[1:] * self.speeds[:-1])
        return np.searchsorted(mids, v).astype(np.int64)


_DESIGNS: dict[bytes, SmootherDesign] = {}
"""Designs solved in this process, by the digest of their inputs (:func:`design`)."""
DESIGN_CACHE_SIZE = 8
"""Designs kept per process (one per vehicle and configuration) [-]."""


def design(vehicle: Vehicle) -> SmootherDesign:
    """Solve the steady-state filter and smoother gains for ``vehicle`` (its ``[smoother]``).

    About 0.6 s (12 Riccati equations, 12 more for the preview): a design is kept for
    the process, keyed by the digest of everything it is solved from (model matrices,
    noise, speeds), so the drives of a fleet, and the blocks of one drive, share it.
    """
    cfg = smoother_config(vehicle)
    m = model_arrays(vehicle)
    a, b, dft = continuous_model(m)
    nb = int(cfg["speed_bins"])
    speeds = (
        np.geomspace(cfg["min_speed_m_s"], cfg["max_speed_m_s"], nb)
        if nb > 1
        else (np.array([cfg["fallback_speed_m_s"]]))
    )
    c = np.zeros((N_DOF, N_X))
    c[:, :N_DOF] = np.eye(N_DOF)
    r = np.diag(
        np.array([cfg["level_noise_m"]] * N_WHEELS + [cfg["heave_noise_m"], cfg["roll_noise_rad"]])
        ** 2
    )
    qcs = [process_noise(m, cfg, float(v)) for v in speeds]
    digest = hashlib.sha256()
    for x in (a, b, dft, r, speeds, *qcs, m.wheel, m.scalar):
        digest.update(np.ascontiguousarray(x, float).tobytes())
    digest.update(repr(sorted(cfg.items())).encode())
    key = digest.digest()
    cached = _DESIGNS.get(key)
    if cached is not None:
        return cached
    ks, gs, ps, pfs, qds = [], [], [], [], []
    phi = None
    bd = discretise_input(a, b, NOMINAL_CYCLE_S)  # the same at every speed
    for v, qc in zip(speeds, qcs, strict=True):
        phi, qd = discretise_noise(a, qc, NOMINAL_CYCLE_S)
        try:
            p = sla.solve_discrete_are(phi.T, c.T, qd, r)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise EstimationError(f"smoother: no steady-state gain at {v:.1f} m/s ({exc})") from exc
        k, pf, g = _steady_gains(phi, c, p, r)
        ks.append(k)
        gs.append(g)
        ps.append(p)
        pfs.append(pf)
        qds.append(qd)
    assert phi is not None
    pv = None
    if cfg["preview"]:
        pv = _preview_design(phi, bd, gs, ps, pfs, qds, r, speeds, cfg)
    result = SmootherDesign(
        phi, bd, speeds, np.array(ks), np.array(gs), np.array(ps), r, np.array(qds), dft, m, cfg, pv
    )
    if len(_DESIGNS) >= DESIGN_CACHE_SIZE:
        _DESIGNS.pop(next(iter(_DESIGNS)))
    _DESIGNS[key] = result
    return result


def _steady_gains(
    phi: np.ndarray, c: np.ndarray, p: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the steady predicted covariance P: the Kalman gain K, the filtered
    covariance P_f = (I − K·C)·P and the RTS gain G = P_f·Φᵀ·P⁻¹ (P symmetric)."""
    k = np.linalg.solve(c @ p @ c.T + r, c @ p).T
    pf = (np.eye(p.shape[0]) - k @ c) @ p
    return k, pf, np.linalg.solve(p, phi @ pf).T


def _preview_design(
    phi: np.ndarray,
    bd: np.ndarray,
    gs: list[np.ndarray],
    ps: list[np.ndarray],
    pfs: list[np.ndarray],
    qds: list[np.ndarray],
    r: np.ndarray,
    speeds: np.ndarray,
    cfg: Mapping[str, Any],
) -> PreviewDesign:
    """The preview pass's gains (:class:`PreviewDesign`) from the plain design's.

    σ_p² per bin: the steady-state smoothed variance of the steer road states (the
    RTS covariance, P_s = P_f + G·(P_s − P)·Gᵀ, a Lyapunov equation), mean of left
    and right, plus ``preview_track_m``². The offsets b (4) are random walks of
    ``preview_offset_walk``. Riccati by structured doubling (the observer's
    :func:`~service.estimation.observer.design.filter_riccati`: scipy's QZ refuses some such
    pencils).
    """
    c2 = np.zeros((N_YP, N_XP))
    c2[:N_DOF, :N_DOF] = np.eye(N_DOF)
    for j in range(N_PREVIEW):
        c2[N_DOF + j, IU + 2 + j] = 1.0
        c2[N_DOF + j, N_X + j] = -1.0
    phi2 = np.eye(N_XP)
    phi2[:N_X, :N_X] = phi
    bd2 = np.zeros((N_XP, bd.shape[1]))
    bd2[:N_X] = bd
    k2s, g2s, sig = [], [], []
    walk = cfg["preview_offset_walk"] ** 2 * NOMINAL_CYCLE_S
    for v, g, p, pf, qd in zip(speeds, gs, ps, pfs, qds, strict=True):
        psm = sla.solve_discrete_lyapunov(g, pf - g @ p @ g.T)
        var = 0.5 * (psm[IU, IU] + psm[IU + 1, IU + 1])
        sigma = math.sqrt(max(var, 0.0) + cfg["preview_track_m"] ** 2)
        q2 = np.zeros((N_XP, N_XP))
        q2[:N_X, :N_X] = qd
        q2[N_X:, N_X:] = walk * np.eye(N_PREVIEW)
        r2 = np.zeros((N_YP, N_YP))
        r2[:N_DOF, :N_DOF] = r
        r2[N_DOF:, N_DOF:] = sigma**2 * np.eye(N_PREVIEW)
        try:
            p2 = filter_riccati(phi2, c2, q2, r2)
        except ConfigError as exc:
            raise EstimationError(f"smoother: no preview gain at {v:.1f} m/s ({exc})") from exc
        k2, _, g2 = _steady_gains(phi2, c2, p2, r2)
        k2s.append(k2)
        g2s.append(g2)
        sig.append(sigma)
    return PreviewDesign(phi2, bd2, c2, np.array(k2s), np.array(g2s), np.array(sig))


@njit(cache=True, inline="always")
def _propagate(
    x: np.ndarray, phi: np.ndarray, bd: np.ndarray, u: np.ndarray, out: np.ndarray
) -> None:
    """out = Φ·x + B_d·u: one cycle of the discrete model (x (24,), u the cycle's known
    inputs)."""
    for r in range(x.shape[0]):
        acc = 0.0
        for c in range(x.shape[0]):
            acc += phi[r, c] * x[c]
        for c in range(u.shape[0]):
            acc += bd[r, c] * u[c]
        out[r] = acc


@njit(cache=True, inline="always")
def _correct(x: np.ndarray, kk: np.ndarray, innov: np.ndarray) -> None:
    """x += K·innov in place (the steady-state update)."""
    for r in range(x.shape[0]):
        acc = 0.0
        for j in range(innov.shape[0]):
            acc += kk[r, j] * innov[j]
        x[r] += acc


@njit(cache=True)
def forward_pass(
    y: np.ndarray,
    inputs: np.ndarray,
    bins: np.ndarray,
    phi: np.ndarray,
    bd: np.ndarray,
    k: np.ndarray,
    x0: np.ndarray,
    xf: np.ndarray,
) -> None:
    """Steady-state Kalman filter over one segment, filtered states into xf (m, 24).

    y (m, 8): measurements, NaN where not used (zero innovation); inputs (m, 7):
    the known inputs over the cycle that ends at row k (row 0 unused); bins (m,):
    gain index of each row; x0 (24,): the state before the first update.
    """
    x = x0.copy()
    xp = np.empty(x0.shape[0])
    innov = np.empty(y.shape[1])
    for t in range(y.shape[0]):
        if t > 0:
            _propagate(x, phi, bd, inputs[t], xp)
            x[:] = xp
        for j in range(y.shape[1]):
            e = y[t, j] - x[j]
            innov[j] = e if e == e else 0.0  # NaN: not used
        _correct(x, k[bins[t]], innov)
        xf[t] = x


@njit(cache=True)
def backward_pass(
    xf: np.ndarray,
    inputs: np.ndarray,
    bins: np.ndarray,
    phi: np.ndarray,
    bd: np.ndarray,
    g: np.ndarray,
) -> None:
    """Steady-state RTS sweep over one segment, in place: xf (m, 24) becomes smoothed.

    x_s[k] = x_f[k] + G·(x_s[k+1] − Φ·x_f[k] − B_d·inputs[k+1]); the gain of row k's bin.
    """
    d = np.empty(xf.shape[1])
    for t in range(xf.shape[0] - 2, -1, -1):
        _propagate(xf[t], phi, bd, inputs[t + 1], d)
        for r in range(xf.shape[1]):
            d[r] = xf[t + 1, r] - d[r]
        _correct(xf[t], g[bins[t]], d)


@njit(cache=True)
def forward_pass_c(
    y: np.ndarray,
    inputs: np.ndarray,
    bins: np.ndarray,
    phi: np.ndarray,
    bd: np.ndarray,
    k: np.ndarray,
    c: np.ndarray,
    x0: np.ndarray,
    xf: np.ndarray,
) -> None:
    """:func:`forward_pass` with a general measurement map c (ny, nx): innovation
    y − c·x, NaN entries not used (the preview pass)."""
    n_x = x0.shape[0]
    x = x0.copy()
    xp = np.empty(n_x)
    innov = np.empty(y.shape[1])
    for t in range(y.shape[0]):
        if t > 0:
            _propagate(x, phi, bd, inputs[t], xp)
            x[:] = xp
        for j in range(y.shape[1]):
            e = y[t, j]
            for cc in range(n_x):
                if c[j, cc] != 0.0:
                    e -= c[j, cc] * x[cc]
            innov[j] = e if e == e else 0.0  # NaN: not used
        _correct(x, k[bins[t]], innov)
        xf[t] = x


# ---------------------------------------------------------------------- the pass
def usable_q(q: np.ndarray, fresh: np.ndarray) -> np.ndarray:
    """q of every cycle (n, 8) with NaN where it must not be used: missing entries,
    a message whose values repeat exactly (a dropped frame held), a cycle not fresh
    (fresh (n,) bool)."""
    y = np.asarray(q, float).reshape(-1, N_DOF)
    use = np.isfinite(y)
    if len(y) > 1:
        for lo, hi in MESSAGE_GROUPS:
            rep = np.all(y[1:, lo:hi] == y[:-1, lo:hi], axis=1)
            use[1:, lo:hi] &= ~rep[:, None]
    use &= np.asarray(fresh, bool)[:, None]
    return np.where(use, y, np.nan)


def _segments(steps: np.ndarray, max_steps: int) -> list[tuple[int, int]]:
    """[start, end) row ranges split where a cycle spans more than max_steps cycles."""
    cuts = [0, *(np.flatnonzero(steps > max_steps)).tolist(), len(steps)]
    return [(a, b) for a, b in itertools.pairwise(cuts) if b > a]


def _initial_state(y: np.ndarray, m: ModelArrays) -> np.ndarray:
    """At rest at the first usable measurement of each entry, the road in static balance."""
    x = np.zeros(N_X)
    q = np.zeros(N_DOF)
    for j in range(N_DOF):
        col = y[:, j]
        ok = np.flatnonzero(np.isfinite(col))
        q[j] = col[ok[0]] if len(ok) else 0.0
    w = m.wheel
    part = w[:, PARTNER].astype(int)
    fs = w[:, KS] * q[:N_WHEELS] + w[:, ARB] * (q[:N_WHEELS] - q[part])
    zw = q[IZ] + w[:, Y] * q[ITH] - q[:N_WHEELS]
    x[:N_DOF] = q
    x[IU:ID] = zw - fs / w[:, KT]
    return x


def damper_forces(qd: np.ndarray, vehicle: Vehicle) -> np.ndarray:
    """δ_i = (c(q̇_i) − cs_i)·q̇_i [N] (n, 6): what the asymmetric damper of ``[plant]
    rebound_ratio`` (rebound rate r × bound rate, mean rate cs) adds to the
    symmetric one, for suspension velocities qd (n, 6) [m/s]."""
    rr = vehicle.plant.rebound_ratio
    cs = np.repeat([a.cs for a in vehicle.axles], 2)
    bound, rebound = 2 * cs / (1 + rr), 2 * cs * rr / (1 + rr)
    return (np.where(qd > 0.0, rebound, bound) - cs) * qd


def smooth(
    measurements: Sequence[Measurement], dts: Sequence[float], vehicle: Vehicle
) -> SmoothedSeries:
    """The smoothed wheel loads, LTRs and road of a recorded drive.

    measurements: one per cycle (service.estimation.estimator.Measurement: q (8,) with NaN
    where missing, ay_meas [m/s²], speed [m/s], fresh); dts: each cycle's dt [s]
    from the cycle loop (10 ms, a multiple after lost cycles); vehicle: the
    parameter set (its ``[smoother]`` table, see :data:`SMOOTHER_DEFAULTS`).
    Raises ConfigError for a bad ``[smoother]`` table and EstimationError for
    inputs of different lengths or a dt that is not > 0.
    """
    return Smoother(vehicle).smooth(measurements, dts)


class Smoother:
    """The gains of :func:`design` kept for several drives of one vehicle."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.design = design(vehicle)

    def smooth(self, measurements: Sequence[Measurement], dts: Sequence[float]) -> SmoothedSeries:
        """See :func:`smooth`."""
        return self.smooth_arrays(
            np.array([np.asarray(m.q, float) for m in measurements]).reshape(-1, N_DOF),
            np.array([m.ay_meas for m in measurements], float),
            fresh_speed(
                np.array([m.speed for m in measurements], float),
                np.array([m.inputs_fresh for m in measurements], bool).reshape(
                    -1, len(INPUT_MESSAGES)
                ),
            ),
            np.array([bool(m.fresh) for m in measurements], bool),
            dts,
        )

    def smooth_arrays(
        self,
        q: np.ndarray,
        ay_meas: np.ndarray,
        speed: np.ndarray,
        fresh: np.ndarray,
        dts: Sequence[float] | np.ndarray,
    ) -> SmoothedSeries:
        """:func:`smooth` of the measurements as columns: q (n, 8) [m, m, rad],
        ay_meas (n,) [m/s²], speed (n,) [m/s], fresh (n,) bool, dts (n,) [s]."""
        n = len(q)
        dt = np.asarray(dts, float)
        if dt.shape != (n,) or len(ay_meas) != n or len(speed) != n or len(fresh) != n:
            raise EstimationError(f"smoother: {n} measurements but {dt.size} dts")
        if n and not np.all(dt > 0):
            raise EstimationError("smoother: every dt must be > 0 s")
        des = self.design
        y = usable_q(q, fresh)
        am = np.asarray(ay_meas, float)
        speed = np.asarray(speed, float)
        steps = np.maximum(1, np.rint(dt / NOMINAL_CYCLE_S)).astype(np.int64)
        max_steps = max(1, math.floor(des.config["max_gap_s"] / NOMINAL_CYCLE_S + 1e-9))
        fn = np.full((n, N_WHEELS), np.nan)
        u = np.full((n, N_WHEELS), np.nan)
        theta = np.full(n, np.nan)
        segs = _segments(steps, max_steps)
        if len(segs) > 1:
            log.info("smoother: %d segments (gaps longer than %.2f s)", len(segs), max_steps / 100)
        for lo, hi in segs:
            rows = self._segment(y[lo:hi], am[lo:hi], speed[lo:hi], steps[lo:hi])
            if rows is None:
                continue
            xs, a_m = rows
            theta[lo:hi] = xs[:, ITH]
            fn[lo:hi] = np.maximum(self._loads(xs, a_m, slice(None)), 0.0)
            u[lo:hi] = xs[:, IU:ID]
        axles, veh = ltr(fn)
        return SmoothedSeries(fn, axles, veh, u)

    def _segment(
        self, y: np.ndarray, am: np.ndarray, speed: np.ndarray, steps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Smooth one segment on its 10 ms grid; the rows of its measurements (states
        (m, 24) and the a_m used, held through missing values), or None without any
        usable measurement."""
        if not np.isfinite(y).any():
            return None
        des = self.design
        pos = np.cumsum(steps) - steps[0]  # grid row of each measurement
        n_grid = int(pos[-1]) + 1
        yg = np.full((n_grid, N_DOF), np.nan)
        yg[pos] = y
        am_f = _hold(am, 0.0)
        amg = np.interp(np.arange(n_grid), pos, am_f)
        bins = des.bin_of(np.interp(np.arange(n_grid), pos, _hold(speed, np.nan)))
        inputs = np.zeros((n_grid, N_IN))
        inputs[1:, 0] = 0.5 * (amg[1:] + amg[:-1])
        x0 = _initial_state(yg, des.arrays)
        xf = np.empty((n_grid, N_X))
        dampers = des.config["plant_dampers"] and self.vehicle.plant.rebound_ratio != 1
        for p in range(2 if dampers else 1):
            if p:
                self._damper_inputs(xf, inputs)
            forward_pass(yg, inputs, bins, des.phi, des.bd, des.k, x0, xf)
            backward_pass(xf, inputs, bins, des.phi, des.bd, des.g)
        pv = des.preview
        yp = None
        if pv is not None:
            yp = self._previews(xf, np.interp(np.arange(n_grid), pos, speed), amg)
        if pv is not None and yp is not None and np.isfinite(yp).any():
            if dampers:
                self._damper_inputs(xf, inputs)
            x0p = np.zeros(N_XP)
            x0p[:N_X] = x0
            x0p[N_X:] = _initial_offsets(xf[:, IU + 2 : ID], yp)
            xp = np.empty((n_grid, N_XP))
            forward_pass_c(np.hstack((yg, yp)), inputs, bins, pv.phi, pv.bd, pv.k, pv.c, x0p, xp)
            backward_pass(xp, inputs, bins, pv.phi, pv.bd, pv.g)
            xf = xp[:, :N_X]
        return xf[pos], am_f

    def _loads(self, xs: np.ndarray, am: np.ndarray, wheels: slice) -> np.ndarray:
        """The wheel loads (m, wheels) [N] of the smoothed states xs (m, ≥ 24) with the
        specific force am (m,) [m/s²], before the lift-off clip: Fc + s·ΔFgeo + the
        tyre forces of the road states."""
        w = self.design.arrays.wheel[wheels]
        th = xs[:, ITH]
        ay = (am - self.vehicle.g * np.sin(th)) / np.cos(th)
        return w[:, FC] + w[:, S] * w[:, GEO] * ay[:, None] + xs @ self.design.dft[wheels].T

    def _damper_inputs(self, xs: np.ndarray, inputs: np.ndarray) -> None:
        """The damper forces of the smoothed q̇ of xs (m, ≥ 24) into inputs[:, 1:]."""
        dmp = damper_forces(xs[:, N_DOF : N_DOF + N_WHEELS], self.vehicle)
        inputs[1:, 1:] = 0.5 * (dmp[1:] + dmp[:-1])

    def _previews(self, xs: np.ndarray, speed: np.ndarray, am: np.ndarray) -> np.ndarray:
        """The previews (m, 4) [m] of the wheels 2..5 on the 10 ms grid: the smoothed
        steer road of xs (m, 24) on the same side at distance s − x_m, s = ∫ speed dt
        (speed (m,) [m/s], NaN where unknown; am (m,) the a_m held [m/s²]). NaN where
        there is none: the speed unknown or negative (the distance restarts after it),
        below ``preview_min_speed_m_s``, s − x_m not yet driven in this stretch of known
        speed, or the steer wheel below PV_MIN_LOAD of its static load there."""
        des = self.design
        n = len(xs)
        out = np.full((n, N_PREVIEW), np.nan)
        f_steer = self._loads(xs, am, slice(0, 2))
        fc = des.arrays.wheel[:2, FC]
        road = np.where(f_steer >= PV_MIN_LOAD * fc, xs[:, IU : IU + 2], np.nan)
        x_m = wheel_offsets(self.vehicle)
        known = np.isfinite(speed) & (speed >= 0.0)
        edges = np.flatnonzero(np.diff(np.concatenate(([0], known.astype(np.int8), [0]))))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            v = speed[a:b]
            dist = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * NOMINAL_CYCLE_S)))
            fast = v >= des.config["preview_min_speed_m_s"]
            for j in range(N_PREVIEW):
                i = 2 + j
                target = dist - x_m[i]
                use = fast & (target >= 0.0)
                if use.any():
                    out[a:b][use, j] = np.interp(target[use], dist, road[a:b, i % 2])
        return out


def _initial_offsets(rear: np.ndarray, yp: np.ndarray, rows: int = 300) -> np.ndarray:
    """Start of the offsets b (4,) [m]: the median over the first ``rows`` previews of
    each wheel of the first pass's rear road (m, 4) minus its preview (m, 4) (0 without
    any)."""
    b = np.zeros(N_PREVIEW)
    for j in range(N_PREVIEW):
        ok = np.flatnonzero(np.isfinite(yp[:, j]))[:rows]
        if len(ok):
            b[j] = float(np.median(rear[ok, j] - yp[ok, j]))
    return b


def _hold(x: np.ndarray, default: float) -> np.ndarray:
    """x with NaN replaced by the last finite value before it (the first finite one at
    the start; ``default`` if none)."""
    ok = np.isfinite(x)
    if not ok.any():
        return np.full_like(x, default)
    idx = np.where(ok, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    first = int(np.argmax(ok))
    out[:first] = x[first]
    return out


__all__ = [
    "N_PREVIEW",
    "N_X",
    "N_XP",
    "N_YP",
    "SMOOTHER_DEFAULTS",
    "PreviewDesign",
    "SmoothedSeries",
    "Smoother",
    "SmootherDesign",
    "backward_pass",
    "continuous_model",
    "damper_forces",
    "design",
    "discretise_input",
    "discretise_noise",
    "forward_pass",
    "forward_pass_c",
    "process_noise",
    "smooth",
    "smoother_config",
    "usable_q",
]
