"""Constant-velocity Kalman filters on independent signals (the TTR's trends).

Per signal the state is [s, ṡ] with F = [[1, dt], [0, 1]], H = [1, 0], Q filterpy's
discretised continuous white-acceleration model (``Q_continuous_white_noise``) of
spectral density ``psd`` [unit²/s³] and R = noise² [unit²]: filterpy's
``KalmanFilter`` equations written out for the 2-state case and compiled
(:func:`cv_kalman_step`): filterpy's own object costs more per step than the rest
of the warning chain (docs/studies.md).
:mod:`service.estimation.ttr` runs one on the LTR of each axle group and one on a_y.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def cv_kalman_step(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, dt: float, psd: float, r: float
) -> None:
    """One predict + update of n independent constant-velocity Kalman filters, in place.

    x (n, 2): [value, rate] per signal; p (n, 2, 2): their covariances; z (n,): the
    measurements (NaN: missing, that filter only predicts); dt [s]; psd: spectral
    density of the white acceleration [unit²/s³]; r: measurement variance [unit²].
    These are filterpy's ``KalmanFilter.predict``/``update`` equations for
    F = [[1, dt], [0, 1]], Q = ``Q_continuous_white_noise(2, dt, psd)``, H = [1, 0],
    with its Joseph-form covariance update, written out for the 2-state case
    (tests/test_ttr.py holds the two to 1e-12).
    """
    q11, q12, q22 = psd * dt**3 / 3.0, psd * dt**2 / 2.0, psd * dt
    for k in range(x.shape[0]):
        v = x[k, 0] + dt * x[k, 1]
        rate = x[k, 1]
        p00, p01, p10, p11 = p[k, 0, 0], p[k, 0, 1], p[k, 1, 0], p[k, 1, 1]
        a00 = p00 + dt * (p01 + p10) + dt * dt * p11 + q11
        a01 = p01 + dt * p11 + q12
        a10 = p10 + dt * p11 + q12
        a11 = p11 + q22
        if math.isfinite(z[k]):
            k0 = a00 / (a00 + r)
            k1 = a10 / (a00 + r)
            innov = z[k] - v
            v += k0 * innov
            rate += k1 * innov
            b00, b01 = (1.0 - k0) * a00, (1.0 - k0) * a01
            b10, b11 = a10 - k1 * a00, a11 - k1 * a01
            a00 = b00 * (1.0 - k0) + k0 * k0 * r
            a01 = b01 - b00 * k1 + k0 * k1 * r
            a10 = b10 * (1.0 - k0) + k1 * k0 * r
            a11 = b11 - b10 * k1 + k1 * k1 * r
        x[k, 0], x[k, 1] = v, rate
        p[k, 0, 0], p[k, 0, 1], p[k, 1, 0], p[k, 1, 1] = a00, a01, a10, a11


@njit(cache=True)
def trend_update(
    x: np.ndarray, p: np.ndarray, on: np.ndarray, z: np.ndarray, dt: float, psd: float, r: float
) -> None:
    """One cycle of n filters, in place: the first call with a finite entry only sets
    the values (a missing signal starts at 0, every rate at 0) and marks the filters
    started (``on[0]`` 1); after that :func:`cv_kalman_step`. x (n, 2), p (n, 2, 2):
    the filters' state and covariances; on (1,): started; z (n,) (NaN: missing); dt
    [s]; psd [unit²/s³]; r [unit²]."""
    if not on[0]:
        any_ok = False
        for k in range(z.shape[0]):
            ok = np.isfinite(z[k])
            any_ok = any_ok or ok
            x[k, 0] = z[k] if ok else 0.0
        if any_ok:
            on[0] = 1.0
        return
    cv_kalman_step(x, p, z, dt, psd, r)


@njit(cache=True)
def trend_reset(x: np.ndarray, p: np.ndarray, on: np.ndarray, p0: np.ndarray) -> None:
    """Forget the trend of n filters (x (n, 2), p (n, 2, 2), on (1,)): values and rates
    0, every covariance p0 (2, 2), not started (the next finite measurement sets the
    values)."""
    x[:] = 0.0
    for k in range(p.shape[0]):
        p[k] = p0
    on[0] = 0.0


class TrendFilter:
    """Constant-velocity Kalman filters on n independent signals: the holder of
    :func:`trend_update`'s state.

    Per signal, state [s, ṡ]; Q is filterpy's discretised continuous
    white-acceleration model with spectral density ``psd`` [unit²/s³]; R = noise²
    [unit²]. A non-finite entry of a measurement is left out of that update (the
    filter predicts through it). The step is :func:`cv_kalman_step` (filterpy's
    ``KalmanFilter`` equations, compiled: filterpy's own object is far slower per
    step than the rest of the warning chain).
    """

    def __init__(
        self,
        n: int,
        noise: float,
        psd: float,
        *,
        rate_sigma0: float = 1.0,
        value_sigma0: float = 1.0,
    ) -> None:
        self.n = n
        self.psd = psd
        self.r = noise**2
        """Measurement variance [unit²]."""
        self.p0 = np.diag([value_sigma0**2, rate_sigma0**2])
        """The initial covariance of each signal (2, 2)."""
        self.x = np.zeros((n, 2))
        """[value, rate] per signal."""
        self.p = np.tile(self.p0, (n, 1, 1))
        """Their covariances."""
        self.on = np.zeros(1)
        """1 once a finite measurement has started the filters."""
        self.reset()

    @property
    def started(self) -> bool:
        """A finite measurement has initialised the values."""
        return bool(self.on[0])

    def reset(self) -> None:
        """Forget the trend: the next finite measurement initialises the values."""
        trend_reset(self.x, self.p, self.on, self.p0)

    def update(self, z: np.ndarray, dt: float) -> None:
        """One cycle: predict over dt [s], then update with z (n,) (NaN: missing)."""
        z = np.asarray(z, float).reshape(self.n)
        trend_update(self.x, self.p, self.on, z, dt, self.psd, self.r)

    def value(self, k: int) -> float:
        """Filtered value of signal k."""
        return float(self.x[k, 0])

    def rate(self, k: int) -> float:
        """Filtered rate of signal k [unit/s]."""
        return float(self.x[k, 1])

    def rate_sigma(self, k: int) -> float:
        """Standard deviation of the rate estimate of signal k [unit/s]."""
        return math.sqrt(float(self.p[k, 1, 1]))


__all__ = ["TrendFilter", "cv_kalman_step", "trend_reset", "trend_update"]
