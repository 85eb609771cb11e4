"""The model form of the sliding mode observer (MODEL.md §5): the sub-stepped cycle
and its outputs."""

from __future__ import annotations

import numpy as np
from numba import njit

from service.estimation.observer.identification import mass_ratio, onboard_table
from service.estimation.observer.layout import (
    N_ID,
    OUT_QD,
    OUT_QDD,
    S1,
    S_FN,
    S_LTR,
    S_Q,
    S_U,
    SMO_ID,
    UR,
    V2,
    WM,
    X1,
    X2,
    YP,
)
from service.vehicle.model import (
    FC,
    GEO,
    ITH,
    IX,
    IZ,
    KT,
    MS,
    MSHR,
    MU,
    N_DOF,
    G,
    S,
    assemble_accelerations,
    centripetal_ay,
    ltr_into,
    suspension_force,
    tyre_force,
    wheel_height,
    wheel_rate,
)
from service.vehicle.params import N_WHEELS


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
    zdd0: float = 0.0,
) -> None:
    """One sensor cycle of length dt [s] in n_sub sub-steps, state updated in place.

    x1, x2 (8,): estimates of q, q̇; s1 (8,): filtered sat of step 1; v2 (8,):
    filtered injection of step 2 (the equivalent output injection) [m/s², rad/s²];
    ur (≥ 6,): the road states û_r [m]; y0, y1 (8,): measurements at the start and end
    of the cycle; am0, am1: lateral specific force there [m/s²]; g (6, 8): rows h1,
    eps1, tau1, h2, eps2, tau2; road_bw [rad/s] (0: no road model); f (8,): out, the
    known accelerations at the end; fs (6,): out, F̂s [N]; zdd0: the body's heave
    acceleration at the weighed static levels [m/s²] (the springs' share of a payload
    the file does not have: :func:`smo_step`'s weighing), taken out of f's heave and
    wheel rows (the body's weight is not an unknown input once weighed; 0: none).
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
        sth, cth = np.sin(y[ITH]), np.cos(y[ITH])
        _tyre_springs(y, sth, ur, (am - sc[G] * sth) / cth, on, w, dft)
        assemble_accelerations(y, x2t, dft, sc[MSHR] * am, w, sc, f, fs)
        if zdd0 != 0.0:  # the weighed payload: z̈ and each q̈_i = z̈ + … less it
            for j in range(N_WHEELS):
                f[j] -= zdd0
            f[IZ] -= zdd0
        for j in range(N_DOF):
            inj = g[3, j] * _sat((x2t[j] - x2[j]) / g[4, j])
            v2[j] += ts / g[5, j] * (inj - v2[j])
            x1[j] += ts * (x2[j] + g[0, j] * sat1[j])
            x2[j] += ts * (f[j] + inj)
        if on:  # the road follows the wheel's unexplained acceleration, mu·v/kt
            for i in range(N_WHEELS):
                ur[i] += ts * road_bw * w[i, MU] / w[i, KT] * wheel_rate(w, i, v2, cth)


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
    th = q[ITH]
    sth, cth = np.sin(th), np.cos(th)
    for i in range(N_WHEELS):
        geo = w[i, S] * w[i, GEO] * ay
        f = w[i, FC] + geo + dft[i] + w[i, MU] * wheel_rate(w, i, v2, cth)
        fn[i] = 0.0 if f < 0.0 else f  # NaN stays NaN
        u[i] = wheel_height(w, i, q, sth) + (fn[i] - w[i, FC] - geo) / w[i, KT]
    return ltr_into(fn, axles)


@njit(cache=True)
def _weighed(
    st: np.ndarray, gi: np.ndarray, w: np.ndarray, sc: np.ndarray
) -> tuple[np.ndarray, float]:
    """The model's scalars sc with the sprung mass, the roll inertia and the roll
    moment's Ms·h scaled by the weighed mass ratio r (:func:`mass_ratio`), and the
    body's heave acceleration at the weighed static levels zdd0 = −Σ Fs_i(δ_j)/(r·Ms)
    [m/s²] (δ_j: the weighing's mean level of wheel i's axle group, both sides alike:
    the anti-roll bars carry nothing; w: the wheel table as identified)."""
    r = mass_ratio(st, gi)
    out = sc.copy()
    out[MS] = r * sc[MS]
    out[IX] = r * sc[IX]
    out[MSHR] = r * sc[MSHR]
    sum_fs = 0.0
    for i in range(N_WHEELS):
        level = st[WM, i // 2]
        sum_fs += suspension_force(w, i, level, 0.0, level)
    return out, -sum_fs / out[MS]


@njit(cache=True)
def smo_step(
    st: np.ndarray,
    y: np.ndarray,
    am_prev: float,
    am: float,
    speed: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    road_bw: float,
    w: np.ndarray,
    sc: np.ndarray,
    out: np.ndarray,
) -> tuple[float, bool]:
    """The whole cycle in one compiled call.

    st (N_ST, 8): rows x̂1, x̂2, s1, v2, the previous measurement and the road states
    û_r (first six entries); road_bw [rad/s]; y (8,): this
    cycle's measurement, a missing (non-finite) entry held at its last value;
    am_prev, am: lateral specific force [m/s²] at the start and end of the cycle (a
    missing am is held too); speed [m/s] (NaN: none; the spring identification's
    gate); g (6 or N_SMO_ROWS, ≥ 8): the gains and, from row SMO_ID, the
    identification table (the weighing on when its rate is: then the wheel table is
    the identified one, :func:`onboard_table`, the body's mass, inertia and static
    spring load the weighed ones, :func:`_weighed`). Runs :func:`smo_cycle` (n_sub
    sub-steps; 0 skips it: not started yet; stale inputs are held and run through,
    only ``valid`` reflects them) and writes out (39,): q̂̇ = x̃2, q̂̈ = f + v2, F̂n, û,
    LTR per group, the measured q in force. Returns the vehicle LTR [-] and whether y
    and am were complete.
    """
    f = np.zeros(N_DOF)
    complete = np.isfinite(am)
    y_use = y.copy()
    for j in range(N_DOF):  # a missing entry is held at its last value (predict through)
        if not np.isfinite(y[j]):
            y_use[j] = st[YP, j]
            complete = False
    am_use = am if np.isfinite(am) else am_prev
    scw, zdd0 = sc, 0.0
    if n_sub > 0 and g.shape[0] >= SMO_ID + N_ID and g[SMO_ID + 1, N_WHEELS] > 0.0:
        gi = g[SMO_ID : SMO_ID + N_ID]  # the weighing (and the spring identification)
        w = onboard_table(st, gi, w, y, am_use, dt, speed)
        scw, zdd0 = _weighed(st, gi, w, sc)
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
            scw,
            f,
            fs,
            zdd0,
        )
        st[YP] = y_use
    for j in range(N_DOF):
        out[OUT_QD + j] = st[X2, j] + g[0, j] * st[S1, j]
        out[OUT_QDD + j] = f[j] + st[V2, j]
    out[S_Q] = st[YP]
    th = st[YP, ITH]
    # the centripetal a_y from the specific force (Measurement.lateral_acceleration)
    ay = centripetal_ay(am_use, th, scw[G])
    dft = np.empty(N_WHEELS)  # the road model's tyre forces at the end of the cycle
    _tyre_springs(st[YP], np.sin(th), st[UR], ay, road_bw > 0.0, w, dft)
    veh = smo_outputs(st[YP], st[V2], dft, ay, w, out[S_FN], out[S_U], out[S_LTR])
    return veh, complete
