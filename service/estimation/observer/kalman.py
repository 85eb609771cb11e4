"""The road-state Kalman filter's cycle (estimator ``kf``): prediction on the nominal
model, correction at the sample instants, the design chosen by the innovations."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.estimation.observer.identification import onboard_table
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
    KF_RHO,
    KF_S2,
    KF_START,
    KF_W,
    KF_WC,
    KF_X,
    N_GRID,
    N_ID,
    N_KF,
    N_KF_PV,
    N_START,
    OUT_Q,
    OUT_QD,
    OUT_QDD,
    OUT_U,
    S1,
    S_FN,
    S_LTR,
    UR,
    V2,
    X1,
    X2,
    YP,
)
from service.estimation.preview import (
    N_PREVIEW,
    PV_B,
    PV_LAG,
    preview_advance,
    preview_lookup,
    preview_smooth,
    preview_starts,
)
from service.vehicle.model import FC, ITH, IZ, N_DOF, G, Y, centripetal_ay, derivatives, ltr_into
from service.vehicle.params import N_WHEELS


@njit(cache=True)
def _add_body_accel(qdd: np.ndarray, d: np.ndarray, th: float, w: np.ndarray) -> None:
    """Unknown heave and roll accelerations d[IZ], d[ITH] [m/s², rad/s²] added to q̈ (8,) in
    place: z̈ += d_z, θ̈ += d_θ, and so q̈_i += d_z + y_i·cos θ·d_θ (the wheels do not
    feel them directly, z_w,i = z + y_i·sin θ − q_i)."""
    cth = np.cos(th)
    for i in range(N_WHEELS):
        qdd[i] += d[IZ] + w[i, Y] * cth * d[ITH]
    qdd[IZ] += d[IZ]
    qdd[ITH] += d[ITH]


@njit(cache=True)
def _na_accel(
    q: np.ndarray,
    qd: np.ndarray,
    u: np.ndarray,
    ud: np.ndarray,
    ay: float,
    d: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    qdd: np.ndarray,
    fn: np.ndarray,
) -> None:
    """The Kalman filter's accelerations: :func:`service.vehicle.model.derivatives` plus the
    body accelerations d (:func:`_add_body_accel`); writes qdd (8,) and fn (6,) [N]."""
    derivatives(q, qd, u, ud, ay, w, sc, qdd, fn)
    _add_body_accel(qdd, d, q[ITH], w)


@njit(cache=True)
def kf_cycle(
    x1: np.ndarray,
    x2: np.ndarray,
    ur: np.ndarray,
    sr: np.ndarray,
    d: np.ndarray,
    b: np.ndarray,
    y: np.ndarray,
    yp: np.ndarray,
    start: bool,
    am0: float,
    am1: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    f: np.ndarray,
    fn: np.ndarray,
    phi: np.ndarray,
) -> float:
    """One sensor cycle of the road-state Kalman filter, state updated in place.

    x1, x2 (8,): q̂, q̂̇; ur, sr (≥ 6,): road states û_r [m] and their slopes [m/s];
    d (8,): entries 6, 7 the unknown heave and roll accelerations [m/s², rad/s²]
    (held over the cycle; the others unused); b (4,): the preview offsets [m]; y (8,):
    the measurement at the end of the cycle (a non-finite entry: no correction from
    it); yp (4,): the previewed road under wheels 2..5 [m] (:mod:`service.estimation.preview`;
    any NaN: no preview this cycle); am0, am1: lateral specific force at the start
    and end [m/s²]; g (KF_BLOCK, 12): one design's block of :func:`kf_gain_table`.
    Prediction: the nominal model (:func:`_na_accel`: tyre springs on û_r,
    lift-off) in n_sub RK4 sub-steps with the road moving along its Gauss–Markov
    slope and a_y from the specific force interpolated across the cycle (θ of the
    sub-step's start); correction at the sample instant: the state moves by
    K·φ(y − q̂), φ(e) = e inside the boundary layer |e| ≤ ε, e + ρ·sign(e) outside
    (the sliding mode injection), with the preview by the preview design's K on
    [φ, yp − (û_r,rear − b)] (the offsets corrected too), without it by the 30-state
    K. Writes f (8,), the accelerations, and fn (6,), the wheel loads [N], of the
    corrected state, and phi (8,), the injected φ (0 where y is missing); returns the
    mean square of the steer level innovations y_i − q̂⁻_i that were measured and
    inside the layer [m²] (NaN: none; what is outside is the reaching phase, not the
    noise and the road).
    """
    ts = dt / n_sub
    wc = g[KF_WC, 0]
    decay = math.exp(-wc * ts)
    decay_mid = math.exp(-wc * ts / 2)
    ks = np.empty((4, N_DOF))
    vs = np.empty((4, N_DOF))
    qs = np.empty(N_DOF)
    u_mid, s_mid = np.empty(N_WHEELS), np.empty(N_WHEELS)
    u_end, s_end = np.empty(N_WHEELS), np.empty(N_WHEELS)
    for k in range(n_sub):
        th = x1[ITH]
        ay0 = centripetal_ay(am0 + k / n_sub * (am1 - am0), th, sc[G])
        ay_mid = centripetal_ay(am0 + (k + 0.5) / n_sub * (am1 - am0), th, sc[G])
        ay1 = centripetal_ay(am0 + (k + 1.0) / n_sub * (am1 - am0), th, sc[G])
        for i in range(N_WHEELS):
            u_mid[i] = ur[i] + sr[i] * (1.0 - decay_mid) / wc
            s_mid[i] = sr[i] * decay_mid
            u_end[i] = ur[i] + sr[i] * (1.0 - decay) / wc
            s_end[i] = sr[i] * decay
        # classical RK4: stages at the start, twice at the midpoint, at the end
        for j in range(N_DOF):
            vs[0, j] = x2[j]
        _na_accel(x1, x2, ur, sr, ay0, d, w, sc, ks[0], fn)
        for st in range(1, 4):
            c = 0.5 * ts if st < 3 else ts
            for j in range(N_DOF):
                qs[j] = x1[j] + c * vs[st - 1, j]
                vs[st, j] = x2[j] + c * ks[st - 1, j]
            if st < 3:
                _na_accel(qs, vs[st], u_mid, s_mid, ay_mid, d, w, sc, ks[st], fn)
            else:
                _na_accel(qs, vs[st], u_end, s_end, ay1, d, w, sc, ks[st], fn)
        for j in range(N_DOF):
            x1[j] += ts / 6.0 * (vs[0, j] + 2.0 * vs[1, j] + 2.0 * vs[2, j] + vs[3, j])
            x2[j] += ts / 6.0 * (ks[0, j] + 2.0 * ks[1, j] + 2.0 * ks[2, j] + ks[3, j])
        for i in range(N_WHEELS):
            ur[i] = u_end[i]
            sr[i] = s_end[i]
    sq, n_sq = 0.0, 0
    for j in range(N_DOF):
        phi[j] = 0.0
        if np.isfinite(y[j]):
            e = y[j] - x1[j]
            eps, rho = g[KF_EPS, j], g[KF_RHO, j]
            phi[j] = e if abs(e) <= eps else e + (rho if e > 0.0 else -rho)
            if j < 2 and abs(e) <= eps:  # the steer levels: the design's selector
                sq += e * e
                n_sq += 1
    use_pv = True
    for r in range(N_PREVIEW):
        if not np.isfinite(yp[r]):
            use_pv = False
    inn = np.empty(KF_COLS)
    for j in range(N_DOF):
        inn[j] = phi[j]
    n_rows, n_cols, row0 = N_KF, N_DOF, KF_KNP
    if use_pv:
        for r in range(N_PREVIEW):  # both corrections from the predicted state
            if start:
                b[r] = ur[2 + r] - yp[r]
            inn[N_DOF + r] = yp[r] - (ur[2 + r] - b[r])
        n_rows, n_cols, row0 = N_KF_PV, KF_COLS, 0
    for r in range(n_rows):
        dx = 0.0
        for j in range(n_cols):
            dx += g[row0 + r, j] * inn[j]
        if r < N_DOF:
            x1[r] += dx
        elif r < _KF_U:
            x2[r - N_DOF] += dx
        elif r < _KF_S:
            ur[r - _KF_U] += dx
        elif r < _KF_D:
            sr[r - _KF_S] += dx
        elif r < N_KF:
            d[IZ + r - _KF_D] += dx
        else:
            b[r - N_KF] += dx
    _na_accel(x1, x2, ur, sr, centripetal_ay(am1, x1[ITH], sc[G]), d, w, sc, f, fn)
    return sq / n_sq if n_sq > 0 else np.nan


@njit(cache=True)
def _interpolate_design(g: np.ndarray, ms: float, block: np.ndarray) -> float:
    """The design for a level innovation mean square ms [m²]: the two neighbouring
    designs of the gain table g whose predicted variances bracket it, interpolated
    linearly in log(variance) (the ends held beyond the range), written into block
    (KF_BLOCK, 12); returns its position on the grid [-] (0 … N_GRID − 1)."""
    k, a = 0, 0.0
    if ms >= g[KF_S2, N_GRID - 1]:
        k, a = N_GRID - 2, 1.0
    elif ms > g[KF_S2, 0]:
        while ms >= g[KF_S2, k + 1]:
            k += 1
        a = math.log(ms / g[KF_S2, k]) / math.log(g[KF_S2, k + 1] / g[KF_S2, k])
    lo, hi = k * KF_BLOCK, (k + 1) * KF_BLOCK
    for r in range(KF_BLOCK):
        for j in range(KF_COLS):
            block[r, j] = (1.0 - a) * g[lo + r, j] + a * g[hi + r, j]
    return k + a


@njit(cache=True)
def kf_step(
    st: np.ndarray,
    pv: np.ndarray,
    y: np.ndarray,
    am_prev: float,
    am: float,
    speed: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    out: np.ndarray,
) -> tuple[float, bool]:
    """:func:`smo_step` of the road-state Kalman filter, same arguments but pv, the preview
    state (:mod:`service.estimation.preview`), the vehicle speed [m/s], g (N_KF_ROWS, 12), the
    table of :func:`kf_gain_table`, and no road_bw; st's rows are x̂1 = q̂, x̂2 = q̂̇, the
    road slopes (row S1, first six entries), row V2: the mean square steer level
    innovation [m²] (entry 0; 0: not yet), the position of the design in use on the
    grid (entry 1), the time since the start [s] (entry 2), the cycles since the
    start (entry 3) and the unknown heave and roll accelerations (entries 6, 7), the
    measurement held, û_r, row WM the weighing's mean levels and the rows from SID the
    spring rate's identifier (the wheel table w goes to the cycle with its spring
    rates identified and its roll-centre coefficient weighed: :func:`onboard_table`).

    Runs :func:`kf_cycle` (0 sub-steps skips it: not started yet) with the design
    that the innovation mean square selects (:func:`_interpolate_design`: the gains
    follow the road's roughness and the speed), the missing entries of y left out
    of the correction (held in the state's measurement row) and, when the preview is
    on and covers the rear axles, the previewed road (:func:`preview_lookup`), whose
    smoother it then corrects (:func:`preview_smooth`; the ring is written from
    converge_s after the start on); then updates the mean
    square with this cycle's steer level innovations inside the layer (first-order
    filter of adapt_s), once converge_s has passed since the start (until then the
    middle design, its 30-state gain for the first N_START cycles the start-up
    transient of :func:`start_gains`): what the settling of a wrong start leaves in
    the innovations is not the road's, and a run started wrong then adapts as one
    started right. Writes out (39,): q̂̇, the accelerations,
    F̂n, û_r, LTR per group, the measured q in force. Returns the vehicle LTR [-] and
    whether y and am were complete.
    """
    f = np.zeros(N_DOF)
    complete = np.isfinite(am)
    for j in range(N_DOF):
        if np.isfinite(y[j]):
            st[YP, j] = y[j]
        else:
            complete = False
    am_use = am if np.isfinite(am) else am_prev
    fn = out[S_FN]
    if n_sub > 0:
        w = onboard_table(st, g[KF_W : KF_W + N_ID], w, y, am_use, dt, speed)
        if st[V2, 0] <= 0.0:  # first cycle: the middle design
            st[V2, 0] = g[KF_S2, N_GRID // 2]
        block = np.empty((KF_BLOCK, KF_COLS))
        st[V2, 1] = _interpolate_design(g, st[V2, 0], block)
        cycle = int(st[V2, 3])
        if cycle < N_START and st[V2, 2] < g[KF_ADAPT, 1]:  # the start-up transient
            row = KF_START + cycle * N_KF
            block[KF_KNP : KF_KNP + N_KF, :N_DOF] = g[row : row + N_KF, :N_DOF]
        st[V2, 3] = cycle + 1
        yp = np.full(N_PREVIEW, np.nan)
        phi = np.empty(N_DOF)
        preview = g[KF_ADAPT, 2] > 0.0
        start = False
        if preview:
            preview_advance(pv, st[UR], speed, dt)
            start = preview_starts(pv, preview_lookup(pv, g[KF_X], yp))
        ms = kf_cycle(
            st[X1],
            st[X2],
            st[UR],
            st[S1],
            st[V2],
            pv[PV_B : PV_B + N_PREVIEW],
            y,
            yp,
            start,
            am_prev,
            am_use,
            dt,
            n_sub,
            block,
            w,
            sc,
            f,
            fn,
            phi,
        )
        st[V2, 2] += dt
        if preview:
            converged = st[V2, 2] > g[KF_ADAPT, 1]
            lag = block[KF_KLAG : KF_KLAG + 2 * PV_LAG]
            preview_smooth(pv, lag, phi, converged, fn, w[:, FC])
        if np.isfinite(ms) and st[V2, 2] > g[KF_ADAPT, 1]:
            st[V2, 0] += min(1.0, dt / g[KF_ADAPT, 0]) * (ms - st[V2, 0])
    else:
        ay = centripetal_ay(am_use, st[X1, ITH], sc[G])
        _na_accel(st[X1], st[X2], st[UR], st[S1], ay, st[V2], w, sc, f, fn)
    for j in range(N_DOF):
        out[OUT_QD + j] = st[X2, j]
        out[OUT_QDD + j] = f[j]
        out[OUT_Q + j] = st[YP, j]
    for i in range(N_WHEELS):
        out[OUT_U + i] = st[UR, i]
    return ltr_into(fn, out[S_LTR]), complete
