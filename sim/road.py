"""Road profiles for the two wheel tracks (MODEL.md §7).

Every road answers two questions for a vector of distances ``x`` [m] along the
path: the elevation of the left and right wheel tracks [m] and their slope
dh/dx [m/m] (the simulator turns the slope into the wheel's vertical input
velocity as ``slope · speed`` [m/s]). Both come back with shape ``(2, len(x))``,
row 0 the left track (y > 0, ISO 8855) and row 1 the right track.

Roads add: ``iso + Bump(...) + Step(...)`` or ``CompositeRoad([...])`` is the
sum of the parts' elevations and slopes. ``sum(parts)`` works too.

The road module does not know about axles: a rear axle sees the front
profile delayed by its wheelbase, so the simulator evaluates the road at
``x - wheelbase`` for it. Tabulated roads (:class:`IsoRoad`,
:class:`MeasuredRoad`) are defined on ``[x_start, x_end]`` only and, by
default, raise :class:`~service.errors.RoadError` outside it (``beyond="raise"``);
with ``beyond="wrap"`` they repeat periodically. The ISO road is exactly
periodic (see :class:`IsoRoad`), so wrapping it is seamless; wrapping a
measured profile jumps by ``h(x_end) - h(x_start)`` at the seam. Events and
the flat road are defined everywhere. A simulation that starts with the front
axle at x = 0 must therefore either start the vehicle at x ≥ its longest
wheelbase or wrap the road.

Evaluate in bulk where possible: one call costs roughly 5–20 µs of Python
overhead whatever the number of points (5 µs for an ISO road, whose
interpolation kernel is compiled with numba; the first call compiles it,
about 0.6 s, cached on disk afterwards), so a speed profile known in advance
is best turned into wheel positions for the whole run and evaluated once.
"""

from __future__ import annotations

import abc
import logging
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal

import numba
import numpy as np
import numpy.typing as npt
import scipy.fft

from service.errors import RoadError

__all__ = [
    "ISO8608_GD_N0",
    "ISO8608_N0",
    "MEASURED_STANDIN_SEED",
    "Bump",
    "CompositeRoad",
    "Crossfall",
    "FlatRoad",
    "IsoRoad",
    "MeasuredRoad",
    "Pothole",
    "Road",
    "Step",
    "iso8608_coherence",
    "iso8608_road",
    "measured_standin_road",
    "write_measured_standin",
]

_log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Side = Literal["left", "right", "both"]
Beyond = Literal["raise", "wrap"]

#: ISO 8608 reference spatial frequency n0 [cycle/m].
ISO8608_N0: Final[float] = 0.1

#: ISO 8608 class means of the displacement PSD at n0, Gd(n0) [m^3]; the class
#: limits are the mean ×2 and ÷2 (the geometric means between classes).
ISO8608_GD_N0: Final[dict[str, float]] = {
    "A": 16e-6,
    "B": 64e-6,
    "C": 256e-6,
    "D": 1024e-6,
    "E": 4096e-6,
    "F": 16384e-6,
    "G": 65536e-6,
    "H": 262144e-6,
}

_SIDE_MASK: Final[dict[str, FloatArray]] = {
    "left": np.array([1.0, 0.0]),
    "right": np.array([0.0, 1.0]),
    "both": np.array([1.0, 1.0]),
}


# --------------------------------------------------------------------------- base


class Road(abc.ABC):
    """A road profile for the left and right wheel tracks.

    Template method: the public :meth:`elevation`, :meth:`slope` and
    :meth:`elevation_and_slope` check and normalise ``x`` (1-D, finite, inside
    ``[x_start, x_end]``) and subclasses implement :meth:`_evaluate` only.
    """

    #: Human-readable description, used in error messages [-].
    name: str = "road"

    @property
    def x_start(self) -> float:
        """First distance at which the road is defined [m] (−inf: unbounded)."""
        return -math.inf

    @property
    def x_end(self) -> float:
        """Last distance at which the road is defined [m] (+inf: unbounded)."""
        return math.inf

    def elevation(self, x: npt.ArrayLike) -> FloatArray:
        """Elevation of the tracks at distances ``x`` [m]: shape (2, n), [left, right] [m]."""
        return self._evaluate(self._check_x(x))[0]

    def slope(self, x: npt.ArrayLike) -> FloatArray:
        """Slope dh/dx of the tracks at ``x`` [m]: shape (2, n), [left, right] [m/m]."""
        return self._evaluate(self._check_x(x))[1]

    def elevation_and_slope(self, x: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Both :meth:`elevation` [m] and :meth:`slope` [m/m] in one pass, each (2, n)."""
        return self._evaluate(self._check_x(x))

    @abc.abstractmethod
    def _evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Elevation [m] and slope [m/m], each (2, n), at checked 1-D distances ``x`` [m]."""

    def _check_x(self, x: npt.ArrayLike) -> FloatArray:
        xa = np.asarray(x, dtype=np.float64)
        if xa.ndim == 0:
            xa = xa.reshape(1)
        elif xa.ndim != 1:
            raise RoadError(f"{self.name}: distances must be a scalar or 1-D, got shape {xa.shape}")
        if xa.size == 0:
            return xa
        lo = float(xa.min())
        hi = float(xa.max())
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise RoadError(f"{self.name}: distances must be finite (got NaN or inf)")
        if lo < self.x_start or hi > self.x_end:
            bad = lo if lo < self.x_start else hi
            raise RoadError(
                f"{self.name}: x = {bad:.3f} m is outside the road [{self.x_start:.3f}, "
                f"{self.x_end:.3f}] m (build a longer road, start the vehicle further in, "
                f"or wrap a tabulated road with beyond='wrap')"
            )
        return xa

    def __add__(self, other: object) -> CompositeRoad:
        if not isinstance(other, Road):
            return NotImplemented
        return CompositeRoad([self, other])

    def __radd__(self, other: object) -> Road:
        # sum(roads) starts from 0
        if isinstance(other, int) and other == 0:
            return self
        if isinstance(other, Road):
            return CompositeRoad([other, self])
        return NotImplemented

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


class FlatRoad(Road):
    """A perfectly flat, level road: elevation and slope zero everywhere."""

    name = "flat road"

    def _evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        z = np.zeros((2, x.size))
        return z, z.copy()


class CompositeRoad(Road):
    """The sum of several roads: elevations and slopes add.

    Nested composites are flattened. The composite is defined where every
    part is (the intersection of their domains).
    """

    def __init__(self, parts: Iterable[Road]) -> None:
        flat: list[Road] = []
        for part in parts:
            if not isinstance(part, Road):
                raise RoadError(f"a composite road takes Road parts, got {type(part).__name__}")
            flat.extend(part.parts if isinstance(part, CompositeRoad) else [part])
        if not flat:
            raise RoadError("a composite road needs at least one part")
        self.parts: tuple[Road, ...] = tuple(flat)
        self._x_start = max(p.x_start for p in flat)
        self._x_end = min(p.x_end for p in flat)
        if self._x_start > self._x_end:
            raise RoadError("the parts of the composite road have no distance range in common")
        self.name = " + ".join(p.name for p in flat)

    @property
    def x_start(self) -> float:
        return self._x_start

    @property
    def x_end(self) -> float:
        return self._x_end

    def _evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        h = np.zeros((2, x.size))
        s = np.zeros((2, x.size))
        for part in self.parts:
            ph, ps = part._evaluate(x)  # x already checked against the intersection
            h += ph
            s += ps
        return h, s


# ---------------------------------------------------------------- tabulated roads


class _TabulatedRoad(Road):
    """A road known on a finite distance range [x_first, x_last]."""

    def __init__(self, x_first: float, x_last: float, beyond: Beyond, name: str) -> None:
        if beyond not in ("raise", "wrap"):
            raise RoadError(f"{name}: beyond must be 'raise' or 'wrap', got {beyond!r}")
        self._x_first = float(x_first)
        self._x_last = float(x_last)
        self.beyond: Beyond = beyond
        self.name = name

    @property
    def length_m(self) -> float:
        """Length of the tabulated range [m] (the period when wrapping)."""
        return self._x_last - self._x_first

    @property
    def x_start(self) -> float:
        return -math.inf if self.beyond == "wrap" else self._x_first

    @property
    def x_end(self) -> float:
        return math.inf if self.beyond == "wrap" else self._x_last

    def _map(self, x: FloatArray) -> FloatArray:
        if self.beyond == "wrap":
            return self._x_first + np.mod(x - self._x_first, self.length_m)
        return x


class IsoRoad(_TabulatedRoad):
    """A random two-track road profile of an ISO 8608 roughness class.

    Displacement PSD (one-sided, per track) Gd(n) = Gd(n0)·(n/n0)^−2 [m^3],
    n0 = 0.1 cycle/m, between ``n_min`` and ``n_max`` [cycle/m], zero outside.

    Synthesis. MODEL.md §7 writes the profile as a sum of sinusoids,
    h(x) = Σ_k A_k·cos(2π·n_k·x + φ_k) with A_k = √(2·Gd(n_k)·Δn) and φ_k
    uniform on [0, 2π). On the uniform frequency grid n_k = k/L, Δn = 1/L,
    L = N·dx, and at the grid points x_j = j·dx this sum is exactly an inverse
    real DFT: h(x_j) = Re Σ_k A_k·e^{iφ_k}·e^{2πi·kj/N} = irfft(X)[j] with
    X_k = (N/2)·A_k·e^{iφ_k} (Nyquist bin zero because n_max < 1/(2·dx)). The
    whole profile therefore costs one FFT, O(N log N), instead of O(N·K)
    cosines, and it is exactly periodic with period L (so ``beyond="wrap"`` is
    seamless). The slope comes from the same sum differentiated analytically,
    dh/dx(x_j) = irfft(i·2π·n_k·X_k)[j]. Between grid points the elevation is
    the cubic Hermite interpolant of the grid values and analytic slopes, and
    :meth:`slope` returns that interpolant's exact derivative: the two are
    consistent everywhere, the elevation is C¹, and both match the sum of
    sinusoids to within (2π·n_max·dx)^4/384 relative at the highest frequency
    (2e-3 for 3 cycle/m at 0.05 m).

    Left/right tracks. Each track is the full sum of sinusoids above with its
    own exact amplitudes A_k (so each keeps the PSD Gd line by line); the
    right track's phases are the left's plus ψ_k, ψ_k uniform on [−w_k, w_k]
    with sinc(w_k) = sin(w_k)/w_k = γ(n_k). Then the expected normalised
    cross-spectral density (the coherency, real here) is
    E[S_lr/Gd] = E[cos ψ_k] = γ(n_k), γ(n) = n_c²/(n_c² + n²)
    (:func:`iso8608_coherence`). Note that scipy's magnitude-squared coherence
    |S_lr|²/(S_ll·S_rr) estimates γ², not γ. (The alternative left = a·c +
    b·e1, right = a·c + b·e2 with unit-modulus phasors gives the same
    second-order statistics but line amplitudes A_k·|a·c + b·e| that scatter
    between A_k·|a−b| and A_k·(a+b), so the tracks would no longer be the
    deterministic-amplitude sum of sinusoids of MODEL.md.)

    Reproducibility: the phases come from ``numpy.random.default_rng(seed)``;
    the same arguments give the same road bit for bit on the same platform.
    Roads of different lengths (or dx) have different frequency grids and are
    unrelated, not prefixes of one another.

    The profile has zero mean over its period but h(0) ≠ 0 in general (of the
    order of the standard deviation, about 16 mm for class C): a simulator
    that starts from static equilibrium should start on the road, e.g. use
    ``elevation(x0)`` as the initial tyre deflection reference.
    """

    def __init__(
        self,
        road_class: str,
        length_m: float,
        seed: int,
        *,
        coherence_nc: float = 0.05,
        n_min: float = 0.01,
        n_max: float = 3.0,
        dx: float = 0.05,
        gd_n0: float | None = None,
        beyond: Beyond = "raise",
    ) -> None:
        """Generate the road.

        Args:
            road_class: ISO 8608 class "A" … "H" (case-insensitive); sets Gd(n0).
            length_m: Required length [m]; the generated length L = N·dx is
                rounded up to an FFT-friendly N (see :attr:`length_m`).
            seed: Seed of the numpy Generator that draws the phases [-].
            coherence_nc: n_c of the left/right coherence γ(n) [cycle/m];
                0 gives independent tracks, ``math.inf`` identical tracks.
            n_min, n_max: Spatial frequency band of the synthesis [cycle/m];
                n_max must stay below the grid's Nyquist frequency 1/(2·dx).
            dx: Grid spacing [m].
            gd_n0: Override of Gd(n0) [m^3] (e.g. a value between classes).
            beyond: "raise" (default) or "wrap" outside [0, L].
        """
        key = str(road_class).strip().upper()
        if key not in ISO8608_GD_N0:
            raise RoadError(f"unknown ISO 8608 road class {road_class!r} (expected one of A..H)")
        if not (math.isfinite(length_m) and length_m > 0):
            raise RoadError(f"ISO road length must be positive and finite, got {length_m} m")
        if not (math.isfinite(dx) and dx > 0):
            raise RoadError(f"ISO road spacing dx must be positive, got {dx} m")
        nyquist = 0.5 / dx
        if not (0 < n_min < n_max < nyquist):
            raise RoadError(
                f"ISO road band needs 0 < n_min < n_max < 1/(2·dx) = {nyquist:g} cycle/m, "
                f"got n_min = {n_min}, n_max = {n_max}"
            )
        if not coherence_nc >= 0:
            raise RoadError(f"coherence n_c must be >= 0, got {coherence_nc} cycle/m")
        gd = ISO8608_GD_N0[key] if gd_n0 is None else float(gd_n0)
        if not (math.isfinite(gd) and gd > 0):
            raise RoadError(f"Gd(n0) must be positive and finite, got {gd_n0} m^3")

        t0 = time.perf_counter()
        n_samples = scipy.fft.next_fast_len(math.ceil(length_m / dx - 1e-9), real=True)
        if n_samples % 2:
            n_samples = scipy.fft.next_fast_len(n_samples + 1, real=True)
        period = n_samples * dx
        k_lo = max(1, math.ceil(n_min * period - 1e-9))
        k_hi = min(n_samples // 2 - 1, math.floor(n_max * period + 1e-9))
        if k_hi < k_lo:
            raise RoadError(
                f"ISO road of {period:g} m has no frequency line k/L in "
                f"[{n_min}, {n_max}] cycle/m; make it longer"
            )
        k = np.arange(k_lo, k_hi + 1)
        n = k / period
        amplitude = np.sqrt(2.0 * gd * (n / ISO8608_N0) ** -2 / period)
        rng = np.random.default_rng(seed)
        phase_left = rng.uniform(0.0, 2.0 * np.pi, size=k.size)
        gamma = iso8608_coherence(n, coherence_nc)
        half_width = _inverse_sinc(gamma)
        phase_right = phase_left + half_width * rng.uniform(-1.0, 1.0, size=k.size)

        spectra = np.zeros((4, n_samples // 2 + 1), dtype=np.complex128)
        scale = 0.5 * n_samples * amplitude
        spectra[0, k] = scale * np.exp(1j * phase_left)
        spectra[1, k] = scale * np.exp(1j * phase_right)
        spectra[2:, k] = spectra[:2, k] * (2j * np.pi * n)
        grid = scipy.fft.irfft(spectra, n=n_samples, axis=1, workers=-1)
        del spectra
        grid[2:] *= dx
        # Close the period: sample N equals sample 0. Rows: h_l, h_r, slope_l·dx, slope_r·dx.
        self._table = np.concatenate([grid, grid[:, :1]], axis=1)
        del grid

        super().__init__(
            0.0,
            period,
            beyond,
            f"ISO 8608 class {key} road (Gd(n0) = {gd * 1e6:g}e-6 m^3, seed {seed}, {period:g} m)",
        )
        self.road_class: str = key
        self.gd_n0: float = gd
        self.seed: int = seed
        self.dx: float = float(dx)
        self.coherence_nc: float = float(coherence_nc)
        self.n_min: float = float(n_min)
        self.n_max: float = float(n_max)
        self._lines = (n, amplitude, phase_left, phase_right)
        _log.debug(
            "built %s: %d samples, %d lines, %.3f s",
            self.name,
            n_samples,
            k.size,
            time.perf_counter() - t0,
        )

    @property
    def grid_x(self) -> FloatArray:
        """Distances of the grid points [m], 0 … L inclusive (N + 1 points)."""
        return np.arange(self._table.shape[1]) * self.dx

    @property
    def grid_elevation(self) -> FloatArray:
        """Elevations at :attr:`grid_x`, shape (2, N + 1) [m] (a read-only view)."""
        view = self._table[:2].view()
        view.flags.writeable = False
        return view

    def sinusoids(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The lines of the sum of sinusoids.

        Returns:
            (n_k [cycle/m], A_k [m], φ_left,k [rad], φ_right,k [rad]): the road is
            h_track(x) = Σ_k A_k·cos(2π·n_k·x + φ_track,k), exactly at the grid
            points and to interpolation accuracy between them.
        """
        n, a, pl, pr = self._lines
        return n.copy(), a.copy(), pl.copy(), pr.copy()

    def _evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _hermite(self._table, self.dx, self._map(x))


iso8608_road = IsoRoad
"""Generate an ISO 8608 random two-track road (the function-style name of :class:`IsoRoad`)."""


def iso8608_coherence(n: npt.ArrayLike, n_c: float) -> FloatArray:
    """Left/right coherency γ(n) = n_c²/(n_c² + n²) [-] at spatial frequencies n [cycle/m].

    ``n_c`` [cycle/m]: 0 gives 0 (independent tracks), ``math.inf`` gives 1.
    """
    na = np.asarray(n, dtype=np.float64)
    if math.isinf(n_c):
        return np.ones_like(na)
    nc2 = n_c * n_c
    with np.errstate(invalid="ignore", divide="ignore"):
        g = nc2 / (nc2 + na * na)
    return np.where(np.isnan(g), 1.0, g)  # 0/0 at n = n_c = 0: taken as coherent


_SINC_W: Final = np.linspace(0.0, np.pi, 8193)
_SINC_V: Final = np.sinc(_SINC_W / np.pi)  # sin(w)/w, decreasing from 1 to 0 on [0, π]


def _inverse_sinc(gamma: FloatArray) -> FloatArray:
    """w in [0, π] with sin(w)/w = γ, γ in [0, 1] [rad]."""
    g = np.clip(gamma, 0.0, 1.0)
    return np.interp(g, _SINC_V[::-1], _SINC_W[::-1])


@numba.njit(cache=True, nogil=True)
def _hermite(table: FloatArray, dx: float, x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Cubic Hermite interpolation on a uniform grid starting at 0 and its derivative.

    table: shape (4, N + 1), rows [h_left, h_right] [m] and [slope_left,
    slope_right]·dx [m] at the grid points; dx: spacing [m]; x: distances in
    [0, N·dx] [m]. Per interval, with u in [0, 1], the polynomial is
    p0 + u·(d0 + u·(c2 + u·c3)), c2 = 3·(p1 − p0) − 2·d0 − d1,
    c3 = 2·(p0 − p1) + d0 + d1 (d = slope·dx), and its derivative /dx.
    Compiled with numba: about 1 µs per call for a few points (the numpy
    version of the same formula costs ~25 µs), 25 ns per point in bulk.
    """
    n = x.size
    last = table.shape[1] - 2
    elev = np.empty((2, n))
    slope = np.empty((2, n))
    for i in range(n):
        t = x[i] / dx
        jf = min(max(np.floor(t), 0.0), float(last))
        j = int(jf)
        u = t - jf
        for k in range(2):
            p0 = table[k, j]
            d0 = table[k + 2, j]
            dp = table[k, j + 1] - p0
            d1 = table[k + 2, j + 1]
            c2 = 3.0 * dp - 2.0 * d0 - d1
            c3 = d0 + d1 - 2.0 * dp
            elev[k, i] = p0 + u * (d0 + u * (c2 + u * c3))
            slope[k, i] = (d0 + u * (2.0 * c2 + 3.0 * u * c3)) / dx
    return elev, slope


class MeasuredRoad(_TabulatedRoad):
    """A two-track profile given at increasing distances, e.g. from an APL.

    Elevation is linearly interpolated between samples and :meth:`slope` is the
    exact derivative of that interpolant (constant on each interval, taken from
    the interval to the right at a sample point), so the two are consistent.
    Spacing may be non-uniform.
    """

    def __init__(
        self,
        distance_m: npt.ArrayLike,
        left_m: npt.ArrayLike,
        right_m: npt.ArrayLike,
        *,
        name: str = "measured road",
        beyond: Beyond = "raise",
    ) -> None:
        """Build from arrays.

        Args:
            distance_m: Strictly increasing distances [m], at least 2.
            left_m, right_m: Track elevations [m] at those distances.
            name: Used in error messages.
            beyond: "raise" (default) or "wrap" outside the measured range.
        """
        x = np.asarray(distance_m, dtype=np.float64)
        h = np.vstack([np.asarray(left_m, dtype=np.float64), np.asarray(right_m, dtype=np.float64)])
        if x.ndim != 1 or h.shape != (2, x.size):
            raise RoadError(f"{name}: distance, left and right must be 1-D of equal length")
        if x.size < 2:
            raise RoadError(f"{name}: needs at least 2 samples, got {x.size}")
        if not (np.isfinite(x).all() and np.isfinite(h).all()):
            raise RoadError(f"{name}: distances and elevations must be finite")
        if not (np.diff(x) > 0).all():
            raise RoadError(f"{name}: distances must be strictly increasing")
        super().__init__(x[0], x[-1], beyond, name)
        self._x = x
        self._hv = h
        self._seg_slope = np.diff(h, axis=1) / np.diff(x)

    @property
    def distance(self) -> FloatArray:
        """Sample distances [m] (a copy)."""
        return self._x.copy()

    @property
    def samples(self) -> FloatArray:
        """Sample elevations, shape (2, n), [left, right] [m] (a copy)."""
        return self._hv.copy()

    def _evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        xm = self._map(x)
        i = np.clip(np.searchsorted(self._x, xm, side="right") - 1, 0, self._x.size - 2)
        s = self._seg_slope[:, i]
        h = self._hv[:, i] + s * (xm - self._x[i])
        return h, s

    @classmethod
    def from_csv(
        cls, path: str | Path, *, delimiter: str | None = ",", beyond: Beyond = "raise"
    ) -> MeasuredRoad:
        """Read an APL-style CSV: distance [m], left [mm], right [mm].

        Format: one sample per line, three fields separated by ``delimiter``
        (None: any whitespace). '#' starts a comment (whole line or trailing);
        blank lines are ignored. The first non-comment line may be a header: it
        is one when none of its three fields is a number. Every other line must
        have exactly three finite numbers and strictly increasing distances.

        Raises:
            RoadError: naming the file and line of the first bad row, or when
                the file cannot be read or holds fewer than two samples.
        """
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as exc:
            raise RoadError(f"cannot read road profile {p}: {exc}") from exc
        rows: list[tuple[float, float, float]] = []
        first = True
        prev = -math.inf
        for lineno, raw in enumerate(text.splitlines(), start=1):
            content = raw.split("#", 1)[0].strip()
            if not content:
                continue
            fields = [f.strip() for f in content.split(delimiter)]
            values = [_parse_float(f) for f in fields]
            where = f"{p}, line {lineno}"
            if first:
                first = False
                if all(v is None for v in values):
                    if len(fields) != 3:
                        raise RoadError(
                            f"{where}: header has {len(fields)} columns, expected 3 "
                            f"(distance [m], left [mm], right [mm]): {content!r}"
                        )
                    continue
            if len(fields) != 3:
                raise RoadError(
                    f"{where}: expected 3 columns (distance [m], left [mm], right [mm]), "
                    f"got {len(fields)}: {content!r}"
                )
            for f, v in zip(fields, values, strict=True):
                if v is None:
                    raise RoadError(f"{where}: not a number: {f!r} in {content!r}")
            d, left, right = (float(v) for v in values)  # type: ignore[arg-type]
            if not (math.isfinite(d) and math.isfinite(left) and math.isfinite(right)):
                raise RoadError(f"{where}: non-finite value (NaN or inf) in {content!r}")
            if d <= prev:
                raise RoadError(
                    f"{where}: distance {d:g} m does not increase (previous {prev:g} m)"
                )
            prev = d
            rows.append((d, left, right))
        if len(rows) < 2:
            raise RoadError(f"{p}: a road profile needs at least 2 samples, found {len(rows)}")
        data = np.array(rows)
        _log.debug("read %d samples from %s", len(rows), p)
        return cls(
            data[:, 0],
            data[:, 1] * 1e-3,
            data[:, 2] * 1e-3,
            name=f"profile {p.name}",
            beyond=beyond,
        )

    def to_csv(
        self,
        path: str | Path,
        *,
        comments: Sequence[str] = (),
        distance_decimals: int = 4,
        mm_decimals: int = 1,
    ) -> None:
        """Write the samples as CSV: '#' comment lines, a header, then
        distance [m], left [mm], right [mm], rounded to the given decimals."""
        p = Path(path)
        data = np.column_stack([self._x, self._hv[0] * 1e3, self._hv[1] * 1e3])
        header = "".join(f"# {c}\n" if c else "#\n" for c in comments)
        header += "distance_m,left_mm,right_mm\n"
        fmt = [f"%.{distance_decimals}f", f"%.{mm_decimals}f", f"%.{mm_decimals}f"]
        try:
            with p.open("w", encoding="utf-8", newline="\n") as fh:
                fh.write(header)
                np.savetxt(fh, data, fmt=fmt, delimiter=",")
        except OSError as exc:
            raise RoadError(f"cannot write road profile {p}: {exc}") from exc


def _parse_float(field_text: str) -> float | None:
    try:
        return float(field_text)
    except ValueError:
        return None


# --------------------------------------------------------------------- events


@dataclass(frozen=True, repr=False)
class _Event(Road):
    """A discrete event starting at ``x0`` [m] on one or both tracks."""

    x0: float
    side: Side = field(default="both", kw_only=True)

    def __post_init__(self) -> None:
        if self.side not in _SIDE_MASK:
            raise RoadError(
                f"{self.kind}: side must be 'left', 'right' or 'both', got {self.side!r}"
            )
        if not math.isfinite(self.x0):
            raise RoadError(f"{self.kind}: x0 must be finite, got {self.x0}")

    @property
    def kind(self) -> str:
        return type(self).__name__

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"{self.kind} at {self.x0:g} m ({self.side})"

    @property
    def extent(self) -> tuple[float, float]:
        """Distance range [m] where the event's profile changes (outside it it is constant)."""
        return (self.x0, self.x0 + self._length())

    @abc.abstractmethod
    def _length(self) -> float: ...

    @abc.abstractmethod
    def _shape(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Profile [m] and its derivative [m/m] at s = x − x0 [m] (1-D)."""

    def _evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        h, dh = self._shape(x - self.x0)
        mask = _SIDE_MASK[self.side][:, None]
        return mask * h, mask * dh

    def _positive(self, **values: float) -> None:
        for key, v in values.items():
            if not (math.isfinite(v) and v > 0):
                raise RoadError(f"{self.kind}: {key} must be positive and finite, got {v}")


@dataclass(frozen=True, repr=False)
class Bump(_Event):
    """A raised-cosine bump from x0 to x0 + length.

    h(s) = height/2·(1 − cos(2π·s/length)) for 0 ≤ s ≤ length, 0 elsewhere
    (s = x − x0); the peak ``height`` [m] is at x0 + length/2. A negative
    height gives a smooth dip. ``length`` [m].
    """

    length: float
    height: float

    def __post_init__(self) -> None:
        super().__post_init__()
        self._positive(length=self.length)
        if not math.isfinite(self.height):
            raise RoadError(f"Bump: height must be finite, got {self.height}")

    def _length(self) -> float:
        return self.length

    def _shape(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        inside = (s >= 0) & (s <= self.length)
        arg = 2 * np.pi * s / self.length
        h = np.where(inside, 0.5 * self.height * (1 - np.cos(arg)), 0.0)
        dh = np.where(inside, self.height * np.pi / self.length * np.sin(arg), 0.0)
        return h, dh


@dataclass(frozen=True, repr=False)
class Pothole(_Event):
    """A pothole from x0 to x0 + length with a flat bottom ``depth`` [m] below the road.

    The edges are half-cosine ramps of length ``edge`` [m] (default 20 mm:
    sharp but with a finite slope), so the profile is C¹. ``depth`` > 0 is
    the depth (the elevation goes to −depth). A point-contact tyre drops fully
    into it; a real tyre bridges a pothole shorter than its contact patch.
    """

    length: float
    depth: float
    edge: float = 0.02

    def __post_init__(self) -> None:
        super().__post_init__()
        self._positive(length=self.length, depth=self.depth, edge=self.edge)
        if 2 * self.edge > self.length:
            raise RoadError(
                f"Pothole: two edges of {self.edge} m do not fit in a length of {self.length} m"
            )

    def _length(self) -> float:
        return self.length

    def _shape(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        e, length = self.edge, self.length
        w = np.zeros_like(s)
        dw = np.zeros_like(s)
        down = (s >= 0) & (s < e)
        flat = (s >= e) & (s <= length - e)
        up = (s > length - e) & (s <= length)
        w[down] = 0.5 * (1 - np.cos(np.pi * s[down] / e))
        dw[down] = 0.5 * np.pi / e * np.sin(np.pi * s[down] / e)
        w[flat] = 1.0
        r = length - s[up]
        w[up] = 0.5 * (1 - np.cos(np.pi * r / e))
        dw[up] = -0.5 * np.pi / e * np.sin(np.pi * r / e)
        return -self.depth * w, -self.depth * dw


@dataclass(frozen=True, repr=False)
class Step(_Event):
    """A smoothed step of ``height`` [m] (negative: step down) at x0.

    Half-cosine ramp over ``ramp`` [m] (default 50 mm):
    h(s) = height/2·(1 − cos(π·s/ramp)) for 0 ≤ s ≤ ramp, ``height`` after.
    """

    height: float
    ramp: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        self._positive(ramp=self.ramp)
        if not math.isfinite(self.height):
            raise RoadError(f"Step: height must be finite, got {self.height}")

    def _length(self) -> float:
        return self.ramp

    def _shape(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        inside = (s >= 0) & (s <= self.ramp)
        arg = np.pi * s / self.ramp
        ramp = np.where(inside, 0.5 * self.height * (1 - np.cos(arg)), 0.0)
        h = np.where(s > self.ramp, self.height, ramp)
        dh = np.where(inside, 0.5 * self.height * np.pi / self.ramp * np.sin(arg), 0.0)
        return h, dh


@dataclass(frozen=True, repr=False)
class Crossfall(_Event):
    """A one-sided ramp that gives the road a cross slope from x0 on.

    The track on ``side`` ("left" or "right") rises linearly by ``height`` [m]
    (negative: falls) over ``ramp_length`` [m] and stays there; the other
    track is unchanged. Parameter: the height difference between the tracks,
    because the road model has two tracks and no track width. With track
    width T [m] the road surface then has a roll angle atan((h_left −
    h_right)/T), positive when the right side is lower (ISO 8855 sign of θ);
    :meth:`from_angle` builds the event from that angle for a given T. The
    linear ramp has slope kinks (C⁰) at both ends.
    """

    ramp_length: float
    height: float

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.side == "both":
            raise RoadError("Crossfall: side must be 'left' or 'right' (both tracks is a grade)")
        self._positive(ramp_length=self.ramp_length)
        if not math.isfinite(self.height):
            raise RoadError(f"Crossfall: height must be finite, got {self.height}")

    @classmethod
    def from_angle(
        cls,
        x0: float,
        ramp_length: float,
        angle_rad: float,
        track_width_m: float,
        *,
        side: Literal["left", "right"] = "left",
    ) -> Crossfall:
        """Crossfall whose final road roll angle is ``angle_rad`` [rad] (ISO 8855:
        > 0 right side lower) over ``track_width_m`` [m], by moving ``side``."""
        if not (math.isfinite(track_width_m) and track_width_m > 0):
            raise RoadError(f"Crossfall: track width must be positive, got {track_width_m} m")
        dh = track_width_m * math.tan(angle_rad)
        return cls(x0, ramp_length, dh if side == "left" else -dh, side=side)

    def _length(self) -> float:
        return self.ramp_length

    def _shape(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        r = self.ramp_length
        h = self.height * np.clip(s / r, 0.0, 1.0)
        dh = np.where((s >= 0) & (s < r), self.height / r, 0.0)
        return h, dh


# ---------------------------------------------------- synthetic stand-in profile

#: Seed of the synthetic stand-in for measured APL data (sim/data/measured_profile.csv).
MEASURED_STANDIN_SEED: Final[int] = 8608

_STANDIN_LENGTH_M: Final = 2500.0
_STANDIN_DX_M: Final = 0.1
_STANDIN_GD_N0: Final = 128e-6  # the B/C class boundary [m^3]


def _standin_features() -> list[tuple[str, Road]]:
    """The discrete features of the stand-in profile with a one-line description each."""
    bridge_start, bridge_end = 1200.0, 1236.0
    return [
        (
            "rutting: right track 8 mm lower from 300 m to 900 m (25 m transitions)",
            Step(300.0, -0.008, ramp=25.0, side="right"),
        ),
        ("", Step(875.0, +0.008, ramp=25.0, side="right")),
        (
            "bridge approach settlement: 15 mm raised-cosine dip, 1185-1200 m, both tracks",
            Bump(bridge_start - 15.0, 15.0, -0.015),
        ),
        (
            "bridge joint at 1200 m: 10 mm deep 0.2 m gap, then the deck 5 mm higher",
            Pothole(bridge_start, 0.2, 0.010, edge=0.02),
        ),
        ("", Step(bridge_start + 0.2, +0.005, ramp=0.05)),
        (
            "bridge joint at 1236 m: 10 mm deep 0.2 m gap, then back down 5 mm",
            Pothole(bridge_end, 0.2, 0.010, edge=0.02),
        ),
        ("", Step(bridge_end + 0.2, -0.005, ramp=0.05)),
        (
            "bridge exit settlement: 15 mm raised-cosine dip, 1236.2-1251.2 m, both tracks",
            Bump(bridge_end + 0.2, 15.0, -0.015),
        ),
        (
            "patch: right track 6 mm proud from 1650.0 m to 1654.5 m, 50 mm edges",
            Step(1650.0, +0.006, ramp=0.05, side="right"),
        ),
        ("", Step(1654.5, -0.006, ramp=0.05, side="right")),
    ]


def measured_standin_road(seed: int = MEASURED_STANDIN_SEED) -> MeasuredRoad:
    """The synthetic stand-in for a measured APL profile (no real data available).

    An ISO 8608 random profile at the B/C class boundary (Gd(n0) = 128e-6 m^3,
    0.01 … 3 cycle/m, coherence n_c = 0.05 cycle/m, grid 0.1 m, 2500 m) plus
    rutting, a bridge with two joints and settlement dips, and a patch (see
    :func:`_standin_features`), sampled every 0.1 m from 0 to 2500 m.
    Not rounded: :func:`write_measured_standin` rounds to 0.1 mm. The ISO part
    has a period of exactly 2500 m and the features cancel (every step up has
    its step down), so h(2500 m) = h(0) and ``beyond="wrap"`` is seamless.
    """
    iso = IsoRoad(
        "B",
        _STANDIN_LENGTH_M,
        seed,
        gd_n0=_STANDIN_GD_N0,
        dx=_STANDIN_DX_M,
        coherence_nc=0.05,
    )
    road: Road = sum((r for _, r in _standin_features()), start=iso)  # type: ignore[arg-type]
    n = round(_STANDIN_LENGTH_M / _STANDIN_DX_M) + 1
    x = np.arange(n) * _STANDIN_DX_M
    h = road.elevation(x)
    return MeasuredRoad(x, h[0], h[1], name="synthetic APL stand-in")


def write_measured_standin(path: str | Path, seed: int = MEASURED_STANDIN_SEED) -> None:
    """Write :func:`measured_standin_road` as APL-format CSV with a header saying
    it is synthetic and exactly how it was made (0.1 mm, 0.1 m resolution)."""
    lines = [
        "SYNTHETIC stand-in for a longitudinal profile analyser (APL) measurement.",
        "This is NOT measured data: no real APL profile was available, so this file",
        "was generated to have the format and the kind of content of one.",
        "",
        "Made by: python -c 'from sim.road import write_measured_standin;",
        f'          write_measured_standin("sim/data/measured_profile.csv", seed={seed})\'',
        "(sim/road.py, measured_standin_road): an ISO 8608 random two-track profile,",
        f"Gd(n0) = {_STANDIN_GD_N0 * 1e6:g}e-6 m^3 (class B/C boundary), n = 0.01..3 cycle/m,",
        "left/right coherence n_c = 0.05 cycle/m, numpy seed as above, plus:",
    ]
    lines += [f"  - {d}" for d, _ in _standin_features() if d]
    lines += [
        f"Sampled every {_STANDIN_DX_M:g} m from 0 to {_STANDIN_LENGTH_M:g} m; "
        "elevations rounded to 0.1 mm.",
        "Columns: distance [m], left track elevation [mm], right track elevation [mm].",
        "The random part has a period of exactly 2500 m and the features cancel, so the",
        "last sample equals the first: the profile wraps without a jump.",
    ]
    measured_standin_road(seed).to_csv(path, comments=lines, distance_decimals=1, mm_decimals=1)
