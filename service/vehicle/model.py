"""The 8-DOF tractor-semitrailer model of MODEL.md §1–4.

Coordinates q = [q1..q6, z, θ] (suspension extensions [m], heave [m], roll [rad]),
wheels ordered steer L/R, drive L/R, trailer L/R; y to the left, θ > 0 lowers the
right side (ISO 8855).

Two implementations of the equations of motion, kept in agreement by the tests:

* :func:`accelerations_reference` builds M(θ) and the generalised forces exactly as
  MODEL.md §3 writes them and solves the 8×8 system with numpy (the reference);
* :func:`derivatives` (numba) uses the structure of M(θ) = diag(0,…,0, Ms, Ix) +
  Σ mu_i·J_iᵀJ_i: row q_i is the wheel's own Newton equation mu_i·z̈_w,i = Fs_i + ΔFt_i,
  summing the rows gives Ms·z̈ = −Σ Fs_i and Ix·θ̈ = Mx − Σ y_i·cos θ·Fs_i, and then
  q̈_i = z̈ + y_i·cos θ·θ̈ − y_i·sin θ·θ̇² − z̈_w,i. That is O(n), no solve.

The same kernel serves the plant and the onboard nominal model, so there is one
code path: its force law has columns for the plant-only refinements (progressive
springs, bump and rebound stops, bound/rebound damping, tyre damping), which
:func:`model_arrays` leaves at zero and only the simulator fills
(:func:`sim.plant.plant_arrays`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from service.vehicle.params import N_GROUPS, N_WHEELS, Vehicle

# Columns of the per-wheel parameter table.
(Y, S, MU, KS, CS_BOUND, CS_REBOUND, KT, CT, FC, GEO, K3, BUMP, REBOUND, KSTOP, ARB, PARTNER) = (
    range(16)
)
Q0 = 16
N_COLS = 17
# Entries of the scalar table.
MS, IX, MSHR, G = range(4)

N_DOF = 8
IZ, ITH = 6, 7  # indices of z and θ in q


@dataclass(frozen=True)
class ModelArrays:
    """Packed parameters for the compiled kernels.

    wheel: (6, 17) per-wheel table, columns named by the module constants
    (y_i [m], s_i [-], mu_i [kg], ks [N/m], bound / rebound damping [N·s/m],
    kt [N/m], ct [N·s/m], Fc [N], geometric transfer coefficient
    (Ms_j·h_rc + mu_j·r_w)/T_j [kg], cubic spring coefficient [N/m³], bump and
    rebound gaps [m], stop stiffness [N/m], Karb/T² [N/m], partner wheel index,
    the level the cubic term is about [m]: 0 for the plant, whose q is the deviation
    from its own static point; the observer's, whose levels read from the file's ride
    height, puts the weighing's mean level there);
    scalar: [Ms [kg], Ix [kg·m²], Ms·h_r [kg·m], g [m/s²]].
    """

    wheel: np.ndarray
    scalar: np.ndarray

    @property
    def fc(self) -> np.ndarray:
        """Static wheel loads Fc_i [N]."""
        return self.wheel[:, FC]


def model_arrays(v: Vehicle) -> ModelArrays:
    """Pack a vehicle into the kernel tables of the nominal model (what the service knows).

    The plant-only columns (progressive spring K3 and its level Q0, bump/rebound
    stops, tyre damping CT) stay zero and the damper is symmetric; the simulator fills
    them in (:func:`sim.plant.plant_arrays`), so the service's model never reads
    :class:`~service.vehicle.params.PlantExtras` (the road-state Kalman filter writes K3 and Q0 of
    its own copy from what it identifies: :mod:`service.estimation.stiffness`).
    """
    w = np.zeros((N_WHEELS, N_COLS))
    for j, ax in enumerate(v.axles):
        for side in (0, 1):  # 0 left, 1 right
            i = 2 * j + side
            w[i, Y] = ax.track_m / 2 if side == 0 else -ax.track_m / 2
            w[i, S] = -1.0 if side == 0 else 1.0
            w[i, MU] = ax.mu_kg / 2
            w[i, KS] = ax.ks
            w[i, KT] = ax.kt
            w[i, FC] = ax.load_kg * v.g / 2
            w[i, GEO] = (ax.sprung_kg * v.h_rc + ax.mu_kg * v.r_w) / ax.track_m
            w[i, ARB] = ax.karb / ax.track_m**2
            w[i, PARTNER] = 2 * j + (1 - side)
            w[i, CS_BOUND] = w[i, CS_REBOUND] = ax.cs
            w[i, BUMP] = w[i, REBOUND] = 1.0  # unused: stop stiffness is zero
    scalar = np.array([v.Ms, v.Ix, v.Ms * v.h_r, v.g])
    return ModelArrays(w, scalar)


@njit(cache=True, inline="always")
def suspension_force(w: np.ndarray, i: int, qi: float, qdi: float, q_partner: float) -> float:
    """Fs_i = fk(q) + fc(q̇) + Farb, upward on the wheel [N] (MODEL.md §2); fk(q) =
    ks·q + K3·(q − Q0)³ and the stops."""
    dq = qi - w[i, Q0]
    f = w[i, KS] * qi + w[i, K3] * dq * dq * dq
    if qi < -w[i, BUMP]:
        f += w[i, KSTOP] * (qi + w[i, BUMP])
    elif qi > w[i, REBOUND]:
        f += w[i, KSTOP] * (qi - w[i, REBOUND])
    f += (w[i, CS_REBOUND] if qdi > 0.0 else w[i, CS_BOUND]) * qdi
    # Farb_left = +Karb·(qL − qR)/T², Farb_right = −Farb_left: for either wheel
    # that is Karb/T²·(q_self − q_partner).
    f += w[i, ARB] * (qi - q_partner)
    return f


@njit(cache=True, inline="always")
def wheel_height(w: np.ndarray, i: int, q: np.ndarray, sth: float) -> float:
    """Wheel-centre displacement z_w,i = z + y_i·sin θ − q_i [m] (MODEL.md §1).

    q (≥ 8,): coordinates [m, m, rad] (only z, q_i are read); sth: sin θ. The one
    compiled statement of the wheel kinematics; :func:`wheel_positions` is its
    numpy form.
    """
    return q[IZ] + w[i, Y] * sth - q[i]


@njit(cache=True, inline="always")
def wheel_rate(w: np.ndarray, i: int, qd: np.ndarray, cth: float) -> float:
    """Row i of the Jacobian applied to a rate vector: ż_w,i = ż + y_i·cos θ·θ̇ − q̇_i.

    qd (8,): q̇ [m/s, m/s, rad/s] (or any generalised rate or acceleration vector,
    as the observer's injections: the result is then in m/s²); cth: cos θ.
    """
    return qd[IZ] + w[i, Y] * cth * qd[ITH] - qd[i]


@njit(cache=True, inline="always")
def tyre_force(
    w: np.ndarray, i: int, ay: float, zw: float, zwd: float, u: float, ud: float
) -> float:
    """Unclipped vertical tyre force Fc_i + s_i·ΔFgeo_j(a_y) + kt_i·(u_i − z_w,i)
    + ct_i·(u̇_i − ż_w,i) [N] (MODEL.md §2); the wheel load is max(0, this).

    ay [m/s²]; zw [m], zwd [m/s]: the wheel centre (:func:`wheel_height`,
    :func:`wheel_rate`); u [m], ud [m/s]: the road under the wheel. Negative once
    the wheel would have lifted (the TTR interpolates the crossing on it).
    """
    f = w[i, FC] + w[i, S] * w[i, GEO] * ay + w[i, KT] * (u - zw)
    return f + w[i, CT] * (ud - zwd)


@njit(cache=True, inline="always")
def assemble_accelerations(
    q: np.ndarray,
    qd: np.ndarray,
    dft: np.ndarray,
    mx: float,
    w: np.ndarray,
    sc: np.ndarray,
    qdd: np.ndarray,
    fs: np.ndarray,
) -> None:
    """q̈ from the tyre force deviations ΔFt (6,) [N] and the roll moment Mx [N·m].

    The structured solution of M(θ)·q̈ = Q: mu_i·z̈_w,i = Fs_i + ΔFt_i,
    Ms·z̈ = −Σ Fs_i, Ix·θ̈ = Mx − Σ y_i·cos θ·Fs_i,
    q̈_i = z̈ + y_i·cos θ·θ̈ − y_i·sin θ·θ̇² − z̈_w,i. Writes qdd (8,) and the
    suspension forces fs (6,) [N] in place; dft may be qdd[:6] (ΔFt_i is read
    before q̈_i is written). Inlined into its callers: with the one sin/cos and one
    scratch array fewer, :func:`derivatives` costs half (bit-identical results).
    """
    th, thd = q[ITH], qd[ITH]
    sth, cth = np.sin(th), np.cos(th)
    sum_fs = 0.0
    sum_fs_y = 0.0
    for i in range(N_WHEELS):
        f = suspension_force(w, i, q[i], qd[i], q[int(w[i, PARTNER])])
        fs[i] = f
        sum_fs += f
        sum_fs_y += w[i, Y] * cth * f
    zdd = -sum_fs / sc[MS]
    thdd = (mx - sum_fs_y) / sc[IX]
    for i in range(N_WHEELS):
        y = w[i, Y]
        qdd[i] = zdd + y * cth * thdd - y * sth * thd * thd - (fs[i] + dft[i]) / w[i, MU]
    qdd[IZ] = zdd
    qdd[ITH] = thdd


@njit(cache=True)
def derivatives(
    q: np.ndarray,
    qd: np.ndarray,
    u: np.ndarray,
    ud: np.ndarray,
    ay: float,
    w: np.ndarray,
    sc: np.ndarray,
    qdd: np.ndarray,
    fn: np.ndarray,
) -> None:
    """Accelerations q̈ [m/s², rad/s²] and tyre loads Fn [N] of the model.

    q, qd: state (8,); u, ud: road elevation [m] and its rate [m/s] under each wheel
    (6,); ay: lateral (centripetal) acceleration [m/s²], positive to the left.
    Writes qdd (8,) and fn (6,) in place.
    """
    th = q[ITH]
    sth, cth = np.sin(th), np.cos(th)
    dft = qdd[:N_WHEELS]  # ΔFt, each read by the solve before q̈_i overwrites it
    for i in range(N_WHEELS):
        zw = wheel_height(w, i, q, sth)
        f = tyre_force(w, i, ay, zw, wheel_rate(w, i, qd, cth), u[i], ud[i])
        if f < 0.0:
            f = 0.0
        fn[i] = f
        dft[i] = f - w[i, FC] - w[i, S] * w[i, GEO] * ay
    fs = np.empty(N_WHEELS)
    assemble_accelerations(q, qd, dft, sc[MSHR] * (ay * cth + sc[G] * sth), w, sc, qdd, fs)


@njit(cache=True)
def rk4_advance(
    q: np.ndarray,
    qd: np.ndarray,
    k1: np.ndarray,
    u_mid: np.ndarray,
    ud_mid: np.ndarray,
    ay_mid: float,
    u_end: np.ndarray,
    ud_end: np.ndarray,
    ay_end: float,
    h: float,
    w: np.ndarray,
    sc: np.ndarray,
    work: np.ndarray,
) -> None:
    """Stages 2–4 of one classical RK4 step of length h [s], (q, qd) advanced in place.

    k1 (8,): the accelerations at the start, which the caller evaluates itself (it
    needs them and the tyre loads there: plant outputs, lift-off checks); the road
    (u [m], u̇ [m/s], (6,)) and a_y [m/s²] at the midpoint and the end; work: an
    (8, 8) scratch array. Shared by the plant, the UKF and the TTR.
    """
    k2, k3, k4, v2, v3, v4, qs = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    fn = work[7, :N_WHEELS]
    for j in range(N_DOF):
        qs[j] = q[j] + 0.5 * h * qd[j]
        v2[j] = qd[j] + 0.5 * h * k1[j]
    derivatives(qs, v2, u_mid, ud_mid, ay_mid, w, sc, k2, fn)
    for j in range(N_DOF):
        qs[j] = q[j] + 0.5 * h * v2[j]
        v3[j] = qd[j] + 0.5 * h * k2[j]
    derivatives(qs, v3, u_mid, ud_mid, ay_mid, w, sc, k3, fn)
    for j in range(N_DOF):
        qs[j] = q[j] + h * v3[j]
        v4[j] = qd[j] + h * k3[j]
    derivatives(qs, v4, u_end, ud_end, ay_end, w, sc, k4, fn)
    for j in range(N_DOF):
        q[j] += h / 6.0 * (qd[j] + 2.0 * v2[j] + 2.0 * v3[j] + v4[j])
        qd[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


def accelerations(
    q: np.ndarray, qd: np.ndarray, u: np.ndarray, ud: np.ndarray, ay: float, m: ModelArrays
) -> tuple[np.ndarray, np.ndarray]:
    """Convenience wrapper of :func:`derivatives`: returns (q̈ (8,), Fn (6,))."""
    qdd = np.empty(N_DOF)
    fn = np.empty(N_WHEELS)
    derivatives(
        np.asarray(q, float),
        np.asarray(qd, float),
        np.asarray(u, float),
        np.asarray(ud, float),
        float(ay),
        m.wheel,
        m.scalar,
        qdd,
        fn,
    )
    return qdd, fn


def jacobian(theta: float, m: ModelArrays) -> np.ndarray:
    """J (6, 8): row i maps q̇ to the wheel-centre velocity ż_w,i (MODEL.md §1)."""
    j = np.zeros((N_WHEELS, N_DOF))
    for i in range(N_WHEELS):
        j[i, i] = -1.0
        j[i, IZ] = 1.0
        j[i, ITH] = m.wheel[i, Y] * np.cos(theta)
    return j


def mass_matrix(theta: float, m: ModelArrays) -> np.ndarray:
    """M(θ) = diag(0,…,0, Ms, Ix) + Σ mu_i·J_iᵀJ_i [kg, kg·m, kg·m²] (MODEL.md §3)."""
    jac = jacobian(theta, m)
    mm = jac.T @ (m.wheel[:, MU, None] * jac)
    mm[IZ, IZ] += m.scalar[MS]
    mm[ITH, ITH] += m.scalar[IX]
    return mm


def accelerations_reference(
    q: np.ndarray, qd: np.ndarray, u: np.ndarray, ud: np.ndarray, ay: float, m: ModelArrays
) -> tuple[np.ndarray, np.ndarray]:
    """MODEL.md §3 literally: solve M(θ)·q̈ = −ΣFs·e_q + ΣΔFt·J + Mx·e_θ + Coriolis.

    Plain numpy, no structure used; the reference the fast kernel is tested against.
    """
    w = m.wheel
    th, thd = q[ITH], qd[ITH]
    jac = jacobian(th, m)
    zw = wheel_positions(q, m)
    zwd = jac @ qd
    geo = w[:, S] * w[:, GEO] * ay
    fn = np.maximum(0.0, w[:, FC] + geo + w[:, KT] * (u - zw) + w[:, CT] * (ud - zwd))
    dft = fn - w[:, FC] - geo
    partner = w[:, PARTNER].astype(int)
    fs = np.array([suspension_force(w, i, q[i], qd[i], q[partner[i]]) for i in range(N_WHEELS)])
    rhs = jac.T @ dft
    rhs[:N_WHEELS] -= fs
    rhs[ITH] += m.scalar[MSHR] * (ay * np.cos(th) + m.scalar[G] * np.sin(th))
    rhs += jac.T @ (w[:, MU] * w[:, Y] * np.sin(th) * thd**2)
    return np.linalg.solve(mass_matrix(th, m), rhs), fn


@njit(cache=True, inline="always")
def centripetal_ay(am: float, th: float, g: float) -> float:
    """The centripetal acceleration a_y [m/s²] from the body IMU's lateral specific
    force am = a_y·cos θ + g·sin θ [m/s²] at roll θ [rad] (MODEL.md §2)."""
    return (am - g * np.sin(th)) / np.cos(th)


def specific_force(ay: np.ndarray, th: np.ndarray, g: float) -> np.ndarray:
    """What the body IMU's lateral accelerometer reads, a_y·cos θ + g·sin θ [m/s²],
    for a_y [m/s²] and roll θ [rad] (arrays or scalars; MODEL.md §2)."""
    return ay * np.cos(th) + g * np.sin(th)


def ltr(fn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Load transfer ratios from wheel loads (MODEL.md §4).

    fn: (..., 6) wheel loads [N]. Returns (LTR per axle group (..., 3), LTR of the
    vehicle (...,)), each (right − left)/(right + left) [-]; NaN where a group
    carries no load at all (airborne), never a made-up number.
    """
    fn = np.asarray(fn, float)
    left, right = fn[..., 0::2], fn[..., 1::2]
    num, den = right - left, right + left
    with np.errstate(invalid="ignore", divide="ignore"):
        axles = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
        tot = den.sum(axis=-1)
        veh = np.where(tot > 0, num.sum(axis=-1) / np.where(tot > 0, tot, 1.0), np.nan)
    return axles, veh


@njit(cache=True)
def ltr_into(fn: np.ndarray, out: np.ndarray) -> float:
    """Compiled twin of :func:`service.vehicle.model.ltr` for one cycle.

    fn (6,) wheel loads [N]; writes LTR per axle group into out (3,) and returns
    the vehicle LTR [-]; NaN where a group (or the vehicle) carries no load.
    """
    num_t = 0.0
    den_t = 0.0
    for j in range(3):
        left, right = fn[2 * j], fn[2 * j + 1]
        num, den = right - left, right + left
        out[j] = num / den if den > 0.0 else np.nan
        num_t += num
        den_t += den
    return num_t / den_t if den_t > 0.0 else np.nan


def wheel_positions(q: np.ndarray, m: ModelArrays) -> np.ndarray:
    """Wheel-centre displacements z_w,i = z + y_i·sin θ − q_i [m], q: (..., 8)."""
    q = np.asarray(q, float)
    return q[..., IZ, None] + m.wheel[:, Y] * np.sin(q[..., ITH, None]) - q[..., :N_WHEELS]


__all__ = [
    "N_DOF",
    "N_GROUPS",
    "ModelArrays",
    "accelerations",
    "accelerations_reference",
    "derivatives",
    "jacobian",
    "ltr",
    "ltr_into",
    "mass_matrix",
    "model_arrays",
    "wheel_positions",
]
