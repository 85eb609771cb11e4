"""International Roughness Index (IRI) of a longitudinal profile (Sayers).

The IRI is the average rectified suspension velocity of the "golden car", a
reference quarter car driven at 80 km/h over the profile, per distance:

    IRI = (1/L)·∫|ż_s − ż_u| dt   [m/km when multiplied by 1000]

Golden car (per unit sprung mass): k1 = kt/ms = 653 s⁻², k2 = ks/ms = 63.3 s⁻²,
c = cs/ms = 6.0 s⁻¹, μ = mu/ms = 0.15. The profile is first smoothed with a
250 mm moving average (no smoothing when the spacing is 0.25 m or coarser).

Method (World Bank Technical Paper 46, Sayers, Gillespie & Queiroz 1986):
the linear model is driven by the smoothed profile *slope*, which is held
constant over each sample interval (the exact discretisation of a profile
linearly interpolated between samples). In slope form the states are the
elevation-form states [z_s, ż_s, z_u, ż_u] differentiated with respect to
distance (same A and B), so z_1 − z_3 = (ż_s − ż_u)/v and
(1/L)∫|ż_s − ż_u| dt = mean over distance of |z_1 − z_3|. The recursion is
z_{i+1} = ST·z_i + PR·u_i with
ST = expm(A·dt), PR = A⁻¹(ST − I)·B, dt = dx/v, and the IRI is the mean of
|z_1 − z_3| over the steps (m/m, ×1000 for m/km). Initialisation per Sayers:
z_1 = z_3 = (y(11 m) − y(0))/11 m, z_2 = z_4 = 0.

Vectorisation: ST has four distinct eigenvalues (two under-damped modes), so
in modal coordinates w = V⁻¹z the recursion splits into four first-order
complex recursions w_{i+1} = λ·w_i + β·u_i, each one call of
``scipy.signal.lfilter`` over the whole profile (and both tracks at once).
This is the same recursion, not an approximation; the tests compare it with
the step-by-step loop.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import Final

import numpy as np
import numpy.typing as npt
import scipy.linalg
from numba import njit

from service.errors import RoadError

__all__ = [
    "GOLDEN_C",
    "GOLDEN_K1",
    "GOLDEN_K2",
    "GOLDEN_MU",
    "IRI_SPEED_MPS",
    "IriStream",
    "golden_car",
    "iri",
    "iri_from_time_series",
    "rectified_slope",
]

_log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

GOLDEN_K1: Final[float] = 653.0
"""Tyre stiffness over sprung mass [s⁻²]."""
GOLDEN_K2: Final[float] = 63.3
"""Suspension stiffness over sprung mass [s⁻²]."""
GOLDEN_C: Final[float] = 6.0
"""Suspension damping over sprung mass [s⁻¹]."""
GOLDEN_MU: Final[float] = 0.15
"""Unsprung over sprung mass [-]."""
IRI_SPEED_MPS: Final[float] = 80.0 / 3.6
"""Simulated speed of the golden car [m/s] (80 km/h)."""
SMOOTHING_BASE_M: Final[float] = 0.25
"""Base length of the moving average applied to the profile [m]."""
INIT_LENGTH_M: Final[float] = 11.0
"""Length over which the initial slope is taken [m]."""


def golden_car() -> tuple[FloatArray, FloatArray]:
    """Continuous state-space (A [s⁻¹ …], B) of the golden car.

    State [z_s, ż_s, z_u, ż_u] (elevations [m], velocities [m/s]); input the
    road elevation [m]. The same matrices hold in slope form (states and input
    differentiated with respect to distance).
    """
    k1, k2, c, mu = GOLDEN_K1, GOLDEN_K2, GOLDEN_C, GOLDEN_MU
    a = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k2, -c, k2, c],
            [0.0, 0.0, 0.0, 1.0],
            [k2 / mu, c / mu, -(k1 + k2) / mu, -c / mu],
        ]
    )
    b = np.array([0.0, 0.0, 0.0, k1 / mu])
    return a, b


@functools.lru_cache(maxsize=32)
def _discrete(dx_m: float) -> tuple[FloatArray, FloatArray]:
    """ST, PR of the exact zero-order-hold discretisation for a step of dx_m [m]."""
    a, b = golden_car()
    st = scipy.linalg.expm(a * (dx_m / IRI_SPEED_MPS))
    pr = np.linalg.solve(a, (st - np.eye(4)) @ b)
    return st, pr


def _smoothing_samples(dx_m: float) -> int:
    """Samples in the 250 mm moving average base (1: no smoothing) [-]."""
    return max(1, round(SMOOTHING_BASE_M / dx_m))


def rectified_slope(profile_m: npt.ArrayLike, dx_m: float) -> FloatArray:
    """Per-step rectified slope |z_s' − z_u'| of the golden car [m/m].

    Args:
        profile_m: Elevations [m] at uniform spacing, shape (n,) or (tracks, n)
            (distance along the last axis), e.g. ``Road.elevation(x)``.
        dx_m: Sample spacing [m].

    Returns:
        Shape (..., n − k) with k the moving-average length in samples: the
        value at the end of each step. Its mean ×1000 is the IRI [m/km]; the
        mean over a segment gives that segment's IRI.

    Raises:
        RoadError: on non-finite input, bad spacing or a profile shorter than
            the 11 m needed for the initialisation.
    """
    import scipy.signal  # offline only: the onboard service never loads it (memory)

    y = np.asarray(profile_m, dtype=np.float64)
    if y.ndim not in (1, 2):
        raise RoadError(f"IRI: profile must be 1-D or 2-D (tracks, n), got shape {y.shape}")
    if not (math.isfinite(dx_m) and dx_m > 0):
        raise RoadError(f"IRI: sample spacing must be positive, got {dx_m} m")
    if not np.isfinite(y).all():
        raise RoadError("IRI: profile contains NaN or inf")
    n = y.shape[-1]
    i11 = round(INIT_LENGTH_M / dx_m)
    if i11 >= n:
        raise RoadError(
            f"IRI: profile of {(n - 1) * dx_m:.2f} m is shorter than the "
            f"{INIT_LENGTH_M:g} m needed for the initialisation"
        )
    k = _smoothing_samples(dx_m)
    # Slope of the k-sample moving average = (y[i + k] − y[i]) / (k·dx).
    u = (y[..., k:] - y[..., :-k]) / (k * dx_m)
    s0 = (y[..., i11] - y[..., 0]) / (i11 * dx_m)
    z0 = np.stack([s0, np.zeros_like(s0), s0, np.zeros_like(s0)], axis=-1)  # (..., 4)

    st, pr = _discrete(float(dx_m))
    lam, vec = np.linalg.eig(st)
    vinv = np.linalg.inv(vec)
    beta = vinv @ pr  # (4,)
    w0 = z0 @ vinv.T  # (..., 4)
    out_row = np.array([1.0, 0.0, -1.0, 0.0]) @ vec  # z1 − z3 in modal coordinates
    d = np.zeros(u.shape, dtype=np.complex128)
    for m in range(4):
        zi = (lam[m] * w0[..., m])[..., None]
        wm, _ = scipy.signal.lfilter([beta[m]], [1.0, -lam[m]], u, axis=-1, zi=zi)
        d += out_row[m] * wm
    return np.abs(d.real)


def iri(profile_m: npt.ArrayLike, dx_m: float) -> float | FloatArray:
    """International Roughness Index [m/km] of a profile at uniform spacing.

    Args:
        profile_m: Elevations [m], shape (n,) or (tracks, n), spacing ``dx_m``.
        dx_m: Sample spacing [m] (Sayers recommends 0.25 m or finer).

    Returns:
        A float for a 1-D profile, else an array with one IRI per track [m/km].
    """
    rs = rectified_slope(profile_m, dx_m)
    value = 1000.0 * rs.mean(axis=-1)
    if value.ndim == 0:
        return float(value)
    return value


def iri_from_time_series(
    elevation_m: npt.ArrayLike,
    sample_rate_hz: float,
    speed_mps: float | npt.ArrayLike,
    *,
    dx_m: float | None = None,
) -> float | FloatArray:
    """IRI [m/km] of a road elevation estimated in time under a moving wheel.

    The samples (e.g. the observer's road estimate at 100 Hz) are placed at
    the distance travelled, x(t) = ∫v dt (trapezoidal rule), resampled by
    linear interpolation to a uniform grid and passed to :func:`iri`. The IRI
    is a property of the profile: the golden car always runs at 80 km/h,
    whatever the measuring speed. Samples taken while standing still (no
    progress in distance) are dropped.

    Args:
        elevation_m: Elevations [m], shape (n,) or (tracks, n), time along the last axis.
        sample_rate_hz: Sampling rate [Hz].
        speed_mps: Vehicle speed [m/s], a scalar or one value per sample (≥ 0).
        dx_m: Resampling spacing [m]; default the median distance between
            samples (v/fs, 0.25 m at 25 m/s and 100 Hz), so nothing is invented
            between samples.

    Raises:
        RoadError: on bad rate, negative or non-finite speed, or a distance
            covered too short for :func:`iri`.
    """
    y = np.asarray(elevation_m, dtype=np.float64)
    n = y.shape[-1] if y.ndim else 0
    if y.ndim not in (1, 2) or n < 2:
        raise RoadError(f"IRI: time series must be (n,) or (tracks, n) with n >= 2, got {y.shape}")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise RoadError(f"IRI: sample rate must be positive, got {sample_rate_hz} Hz")
    v = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), (n,))
    if not (np.isfinite(v).all() and (v >= 0).all()):
        raise RoadError("IRI: speed must be finite and non-negative")
    dt = 1.0 / sample_rate_hz
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    keep = np.concatenate([[True], np.diff(x) > 0])
    x, y = x[keep], y[..., keep]
    if x.size < 2:
        raise RoadError("IRI: the vehicle did not move during the time series")
    if dx_m is None:
        dx_m = float(np.median(np.diff(x)))
    if not (math.isfinite(dx_m) and dx_m > 0):
        raise RoadError(f"IRI: resampling spacing must be positive, got {dx_m} m")
    grid = np.arange(0.0, x[-1] + 1e-9 * dx_m, dx_m)
    yg = np.interp(grid, x, y) if y.ndim == 1 else np.vstack([np.interp(grid, x, r) for r in y])
    _log.debug("IRI: %d time samples -> %d distance samples at %.3f m", n, grid.size, dx_m)
    return iri(yg, dx_m)


class IriStream:
    """The Sayers recursion of :func:`rectified_slope`, one profile sample at a time.

    For on-line use (:class:`service.road.roadstats.RoadStats`): each :meth:`push`
    takes one elevation per track at the next point of a uniform grid of
    spacing ``dx_m`` and returns each track's rectified slope |z_s' − z_u'|
    [m/m] of one step, the same numbers :func:`rectified_slope` gives offline,
    in the same order. The Sayers initialisation needs the slope over the first
    11 m, so the recursion runs 11 m (``lag_samples``) behind the newest
    sample: the value returned with sample j belongs to the step that ends at
    sample j − lag + k (k: moving-average length), and it is NaN while a track
    has fewer than lag + 1 consecutive finite samples. A non-finite sample
    restarts its track (a new 11 m initialisation); the others go on.
    Cost: a few small numpy operations per sample, O(1) memory.

    Args:
        dx_m: Grid spacing [m] (0.25 m: no smoothing, as :func:`iri`).
        tracks: Number of profiles followed side by side.

    Raises:
        RoadError: on a spacing that is not positive or coarser than 11 m.
    """

    def __init__(self, dx_m: float = SMOOTHING_BASE_M, tracks: int = 1) -> None:
        if not (math.isfinite(dx_m) and 0 < dx_m <= INIT_LENGTH_M):
            raise RoadError(f"IRI: sample spacing must be in (0, 11] m, got {dx_m} m")
        if tracks < 1:
            raise RoadError(f"IRI: need at least one track, got {tracks}")
        self.dx_m = float(dx_m)
        self.lag_samples = round(INIT_LENGTH_M / dx_m)
        """Samples between the newest one and the start of the step being computed [-]."""
        self._k = _smoothing_samples(dx_m)
        st, pr = _discrete(self.dx_m)
        self._st_t = st.T.copy()
        self._pr = pr
        self._ring = np.full((self.lag_samples + 1, tracks), np.nan)
        self._pos = 0
        self._run = np.zeros(tracks, dtype=np.int64)
        self._z = np.zeros((tracks, 4))

    @property
    def tracks(self) -> int:
        """Number of tracks [-]."""
        return self._z.shape[0]

    def reset(self) -> None:
        """Restart every track (as after a gap in the profile)."""
        self._ring.fill(np.nan)
        self._run.fill(0)
        self._z.fill(0.0)

    def push(self, elevation_m: npt.ArrayLike) -> FloatArray:
        """Add one grid sample per track [m] (NaN: none); each track's rectified slope [m/m].

        Returns shape (tracks,), NaN where a track is not yet initialised.
        """
        y = np.asarray(elevation_m, dtype=np.float64).reshape(1, self.tracks)
        return self.push_many(y)[0]

    def push_many(self, elevation_m: npt.ArrayLike) -> FloatArray:
        """:meth:`push` of m samples at once, (m, tracks) [m] → (m, tracks) [m/m] (one
        compiled loop: the analysis pushes a drive's whole profile, 4 samples a metre)."""
        y = np.ascontiguousarray(elevation_m, dtype=np.float64).reshape(-1, self.tracks)
        out = np.empty_like(y)
        self._pos = _sayers_stream(
            y, self._ring, self._pos, self._run, self._z, self._st_t, self._pr,
            self._k, self.dx_m, self.lag_samples, out,
        )  # fmt: skip
        return out


@njit(cache=True)
def _sayers_stream(
    y: np.ndarray,
    ring: np.ndarray,
    pos: int,
    run: np.ndarray,
    z: np.ndarray,
    st_t: np.ndarray,
    pr: np.ndarray,
    k: int,
    dx: float,
    lag: int,
    out: np.ndarray,
) -> int:
    """:class:`IriStream`'s recursion over the samples y (m, tracks) [m], state (ring of
    the last lag + 1 samples, its position, the finite run per track, the golden-car
    states z (tracks, 4)) updated in place; each sample's rectified slope into out
    (m, tracks) [m/m]; returns the ring's new position."""
    size = ring.shape[0]
    tracks = y.shape[1]
    znew = np.empty(4)
    for j in range(y.shape[0]):
        pos = (pos + 1) % size
        ring[pos] = y[j]
        first, ahead = (pos + 1) % size, (pos + 1 + k) % size
        finite = True
        for c in range(tracks):
            if not math.isfinite(y[j, c]):
                finite = False
        if finite:
            for c in range(tracks):
                run[c] += 1
        else:
            for c in range(tracks):
                run[c] = run[c] + 1 if math.isfinite(y[j, c]) else 0
        for c in range(tracks):
            if run[c] <= lag:  # not initialised (Sayers: the first 11 m)
                out[j, c] = math.nan
                continue
            if run[c] == lag + 1:  # z1 = z3 = slope over the first 11 m, z2 = z4 = 0
                s0 = (y[j, c] - ring[first, c]) / (lag * dx)
                z[c, 0], z[c, 1], z[c, 2], z[c, 3] = s0, 0.0, s0, 0.0
            u = (ring[ahead, c] - ring[first, c]) / (k * dx)
            for i in range(4):
                acc = u * pr[i]
                for m in range(4):
                    acc += z[c, m] * st_t[m, i]
                znew[i] = acc
            z[c] = znew
            out[j, c] = abs(znew[0] - znew[2])
    return pos
