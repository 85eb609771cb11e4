"""Onboard identification: the weighing from the mean levels and the spring rate's
identifier in the observer's state."""

from __future__ import annotations

import numpy as np
from numba import njit

from service.estimation.observer.gains import ObserverGains
from service.estimation.observer.layout import ID_KS, ID_W, KF_COLS, N_ID, SID, WM, YP
from service.estimation.stiffness import (
    N_TABLE_ROWS,
    SID_SIZE,
    restart_chain,
    spring_cubic,
    spring_scale,
    stiffness_table,
    stiffness_update,
)
from service.vehicle.model import GEO, K3, KS, N_DOF, Q0
from service.vehicle.params import N_WHEELS, Vehicle

MASS_RATIO_MIN = 0.2
"""The lowest sprung mass the weighing takes, over the file's [-]: the empty semitrailer
of the load range a semitrailer runs (about a third of a full-load file's; it was 0.5, which held
an empty truck at half the file's mass and so misled the spring identification:
Fn 48 % on straight-iso-c, the kf and the weighed SMO alike)."""


def wheel_offsets(vehicle: Vehicle) -> np.ndarray:
    """Each wheel's distance behind the steer axle x_m (6,) [m] (the road delay)."""
    return np.array([ax.x_m for ax in vehicle.axles for _ in (0, 1)], float)


def identification_table(vehicle: Vehicle, gains: ObserverGains, cycle_s: float) -> np.ndarray:
    """The identification table (N_ID, 12): the weighing's rows (:func:`weighing_table`)
    and the spring identification's (:func:`stiffness_table` for a sample period of
    cycle_s [s])."""
    t = np.zeros((N_ID, KF_COLS))
    t[ID_W : ID_W + 2] = weighing_table(vehicle, gains)
    t[ID_KS:] = stiffness_table(
        vehicle, gains.stiffness_s, cycle_s, gains.heave_noise_m**2, KF_COLS
    )
    return t


def weighing_table(vehicle: Vehicle, gains: ObserverGains) -> np.ndarray:
    """The onboard weighing's rows (2, 12) of the identification table (:data:`ID_W`;
    in the Kalman filter's gain table from :data:`KF_W`, in the SMO's from
    :data:`SMO_ID`).

    The level sensors read the suspension relative to the parameter file's ride height,
    so an axle group's static mean level δ_j [m] is a sprung mass change ΔMs_j =
    −2·ks_j·δ_j/g (the air-suspension weighing of trucks). The load transferred through
    the roll centre, (Ms_j·h_rc + mu_j·r_w)/T_j·a_y, is the one part of the lateral
    load transfer no sensor sees (the springs' part shows in the levels): with the
    sprung mass off, it is off by as much (the mismatch table's sprung-mass rows). So
    its sprung part is scaled by (Ms_j + ΔMs_j)/Ms_j. Rows: per wheel Ms_j·h_rc/T_j
    [kg], −2·ks_j/g [kg/m]; then per wheel Ms_j [kg] and 1/weigh_s [1/s] (0: off)."""
    t = np.zeros((2, KF_COLS))
    for j, ax in enumerate(vehicle.axles):
        for i in (2 * j, 2 * j + 1):
            t[0, i] = ax.sprung_kg * vehicle.h_rc / ax.track_m
            t[0, N_WHEELS + i] = -2.0 * ax.ks / vehicle.g
            t[1, i] = ax.sprung_kg
    t[1, N_WHEELS] = 1.0 / gains.weigh_s if gains.weigh_s > 0 else 0.0
    return t


@njit(cache=True, inline="always")
def _group_mass(st: np.ndarray, gi: np.ndarray, c: float, i: int) -> float:
    """The sprung mass of wheel i's axle group that the onboard weighing shows [kg]
    (:func:`weighing_table`; gi: the identification table): the file's plus
    c·(−2·ks/g) per metre of mean level."""
    return gi[ID_W + 1, i] + c * gi[ID_W, N_WHEELS + i] * st[WM, i // 2]


@njit(cache=True)
def weighed_mass(st: np.ndarray, gi: np.ndarray, c: float) -> float:
    """The sprung mass the onboard weighing shows [kg] (the file's when it is off),
    with the spring rates scaled by c [-], held within MASS_RATIO_MIN … 2 of the file's
    (as the roll-centre ratio); gi: the identification table (N_ID, 12)."""
    ms, ms_file = 0.0, 0.0
    for i in range(N_WHEELS):  # both wheels of a group carry its mass: halves
        ms += 0.5 * _group_mass(st, gi, c, i)
        ms_file += 0.5 * gi[ID_W + 1, i]
    return min(2.0 * ms_file, max(MASS_RATIO_MIN * ms_file, ms))


@njit(cache=True)
def mass_ratio(st: np.ndarray, gi: np.ndarray) -> float:
    """The weighed sprung mass over the file's [-] (:func:`weighed_mass` with the spring
    scale in use; 1 while the weighing is off)."""
    ms_file = 0.0
    for i in range(N_WHEELS):
        ms_file += 0.5 * gi[ID_W + 1, i]
    if gi[ID_W + 1, N_WHEELS] <= 0.0 or ms_file <= 0.0:
        return 1.0
    return weighed_mass(st, gi, spring_scale(identifier(st))) / ms_file


@njit(cache=True)
def identifier(st: np.ndarray) -> np.ndarray:
    """The spring rate identifier's state (SID_SIZE,): a view of st's rows from SID."""
    return st.reshape(st.size)[SID * N_DOF : SID * N_DOF + SID_SIZE]


@njit(cache=True)
def restart_keeping_vehicle(st: np.ndarray) -> None:
    """The packed state st after a gap: the motion's rows (before WM) zero, the
    onboard weighing and the spring rate's identification kept (what the vehicle is
    has not changed), the identifier's chain started over (its last readings are
    from before the gap)."""
    st[:WM] = 0.0
    restart_chain(identifier(st))


@njit(cache=True)
def onboard_table(
    st: np.ndarray,
    gi: np.ndarray,
    w: np.ndarray,
    y: np.ndarray,
    am: float,
    dt: float,
    speed: float,
) -> np.ndarray:
    """The wheel table w as the onboard weighing sees it, for a cycle of dt [s] with
    the raw measurement y (8,), the lateral specific force am [m/s²] and the speed
    [m/s], gi the identification table (:data:`N_ID` rows: the weighing's, then the
    spring identification's): the springs as identified
    (:func:`service.estimation.stiffness.stiffness_update`,
    state in st's rows from SID, the weighed sprung mass in its regression): rates
    c·ks (c less its dead band), cubic coefficient c·β·ks (as identified) about the
    axle group's mean level; and the weighing of
    :func:`weighing_table`: each axle group's mean level (of the held measurement, st
    row YP) through a first-order filter of weigh_s (started at the first cycle's;
    state in st row WM), the roll-centre coefficient scaled by the sprung mass that
    level shows (a mass change of c·(−2·ks/g) per metre), the ratio held within
    MASS_RATIO_MIN … 2. w itself when the weighing is off (the identification is then off too:
    it needs the mass)."""
    rate = gi[ID_W + 1, N_WHEELS]
    if rate <= 0.0:
        return w
    sid = identifier(st)
    ms = weighed_mass(st, gi, spring_scale(sid))
    c = stiffness_update(sid, gi[ID_KS : ID_KS + N_TABLE_ROWS], y, st[WM, :3], am, dt, speed, ms)
    cubic = spring_cubic(sid)
    out = w.copy()
    for i in range(N_WHEELS):
        out[i, KS] = c * w[i, KS]
        out[i, K3] = cubic * w[i, KS]
    a = 1.0 if st[WM, 3] == 0.0 else min(1.0, dt * rate)
    for j in range(3):
        level = 0.5 * (st[YP, 2 * j] + st[YP, 2 * j + 1])
        st[WM, j] += a * (level - st[WM, j])
    st[WM, 3] = 1.0
    for i in range(N_WHEELS):
        ratio = min(2.0, max(MASS_RATIO_MIN, _group_mass(st, gi, c, i) / gi[ID_W + 1, i]))
        out[i, GEO] = w[i, GEO] + (ratio - 1.0) * gi[ID_W, i]
        out[i, Q0] = st[WM, i // 2]
    return out
