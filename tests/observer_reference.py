"""Numpy references of the observer's compiled cycles, the test oracles of
``tests/test_observer.py``: one operation per line of the equations, the M(θ) solve of
:func:`service.vehicle.model.accelerations_reference`; nothing in ``service/`` runs them."""

from __future__ import annotations

import math

import numpy as np

from service.estimation.observer.design import _STEER
from service.estimation.observer.layout import (
    _KF_D,
    _KF_S,
    _KF_U,
    KF_EPS,
    KF_KNP,
    KF_RHO,
    KF_WC,
    N_KF,
    N_KF_PV,
)
from service.vehicle.model import (
    GEO,
    ITH,
    KT,
    MU,
    N_DOF,
    G,
    ModelArrays,
    Y,
    accelerations_reference,
    centripetal_ay,
    jacobian,
    wheel_positions,
)
from service.vehicle.params import N_WHEELS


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
    zdd0: float = 0.0,
) -> np.ndarray:
    """:func:`service.estimation.observer.model_form.smo_cycle` written with numpy vectors and the
    M(θ)
    reference solve.

    f comes from :func:`service.vehicle.model.accelerations_reference` with the road under
    the wheels at the road states û_r and the a_y whose specific force is the
    measured one; without the road model (road_bw = 0) the tyre terms are
    neutralised instead: a road that follows the wheel (u = z_w, u̇ = ż_w, so
    ΔFt = 0) and no geometric transfer. Returns f at the last sub-step; updates the
    state in place.
    """
    h1, eps1, tau1, h2, eps2, tau2 = g[:6, :N_DOF]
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
        th = y[ITH]
        jac = jacobian(th, m)
        zw = wheel_positions(y, m)
        zwd = jac @ x2t
        ay = centripetal_ay(am, th, m.scalar[G])
        f, _ = accelerations_reference(y, x2t, ur[:N_WHEELS] if on else zw, zwd, ay, arrays)
        f[:N_WHEELS] -= zdd0  # the weighed static load: z̈ and q̈_i = z̈ + … less it
        f[N_WHEELS] -= zdd0
        inj = h2 * np.clip((x2t - x2) / eps2, -1, 1)
        v2 += ts / tau2 * (inj - v2)
        x1 += ts * (x2 + h1 * sat1)
        x2 += ts * (f + inj)
        if on:
            ur[:N_WHEELS] += ts * road_bw * w[:, MU] / w[:, KT] * (jac @ v2)
    return f


def kf_cycle_reference(
    x: np.ndarray,
    y: np.ndarray,
    yp: np.ndarray,
    start: bool,
    am0: float,
    am1: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    m: ModelArrays,
) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`service.estimation.observer.kalman.kf_cycle` with numpy vectors, on the stacked
    state
    x = [q̂, q̂̇, û_r, u̇_r, d_z, d_θ, b] (34,), the preview yp (4,) and whether it
    starts, which it returns updated with the wheel loads F̂n (6,) [N] and the mean
    square steer level innovation [m²]: the accelerations from
    :func:`service.vehicle.model.accelerations_reference` (the M(θ) solve) plus
    M(θ)-consistent body accelerations, RK4 written out."""
    ts = dt / n_sub
    wc = g[KF_WC, 0]
    q, qd = x[:N_DOF], x[N_DOF:_KF_U]
    u, s, d, b = x[_KF_U:_KF_S], x[_KF_S:_KF_D], x[_KF_D:N_KF], x[N_KF:]
    g_acc, y_i = m.scalar[G], m.wheel[:, Y]

    def acc(qq: np.ndarray, vv: np.ndarray, r: tuple[np.ndarray, np.ndarray, float]) -> np.ndarray:
        body = np.r_[d[0] + y_i * np.cos(qq[ITH]) * d[1], d]
        return accelerations_reference(qq, vv, r[0], r[1], r[2], m)[0] + body

    for k in range(n_sub):
        th = q[ITH]
        r = []
        for frac in (0.0, 0.5, 1.0):
            ay = centripetal_ay(am0 + (k + frac) / n_sub * (am1 - am0), th, g_acc)
            decay = math.exp(-wc * frac * ts)
            r.append((u + s * (1 - decay) / wc, s * decay, ay))
        k1 = acc(q, qd, r[0])
        v2 = qd + ts / 2 * k1
        k2 = acc(q + ts / 2 * qd, v2, r[1])
        v3 = qd + ts / 2 * k2
        k3 = acc(q + ts / 2 * v2, v3, r[1])
        v4 = qd + ts * k3
        k4 = acc(q + ts * v3, v4, r[2])
        q = q + ts / 6 * (qd + 2 * v2 + 2 * v3 + v4)
        qd = qd + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        u, s = r[2][0], r[2][1]
    xs = np.concatenate([q, qd, u, s, d, b])
    e = y - q
    eps, rho = g[KF_EPS, :N_DOF], g[KF_RHO, :N_DOF]
    phi = np.where(np.abs(e) <= eps, e, e + rho * np.sign(e))
    phi = np.where(np.isfinite(y), phi, 0.0)
    if np.isfinite(yp).all():
        if start:
            xs[N_KF:] = u[2:] - yp
        xs = xs + g[:N_KF_PV] @ np.r_[phi, yp - (u[2:] - xs[N_KF:])]
    else:
        xs[:N_KF] += g[KF_KNP : KF_KNP + N_KF, :N_DOF] @ phi
    inside = np.isfinite(y[_STEER]) & (np.abs(e[_STEER]) <= eps[_STEER])
    ms = float(np.mean(e[_STEER][inside] ** 2)) if inside.any() else math.nan
    q, u = xs[:N_DOF], xs[_KF_U:_KF_S]
    ay = centripetal_ay(am1, q[ITH], g_acc)
    return xs, accelerations_reference(q, xs[N_DOF:_KF_U], u, xs[_KF_S:_KF_D], ay, m)[1], ms
