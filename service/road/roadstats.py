"""On-line road and load statistics: road roughness (IRI), DLC and road stress factor.

What ``WheelLoadsTrailer`` carries (CAN.md) besides the trailer wheel loads,
computed cycle by cycle from the estimate, O(1) per cycle (ring buffers and
running sums, nothing grows):

* **Road roughness** [m/km]: the IRI (Sayers golden car at 80 km/h,
  MODEL.md §7) of the road profile the estimator sees under each wheel,
  ``Estimate.u`` [m]. The samples are placed at the distance travelled
  (∫v dt), resampled by linear interpolation to a 0.25 m grid (Sayers' own
  spacing: the 250 mm moving average is then the slope between neighbours),
  and run through :class:`service.road.iri.IriStream`, which gives per grid step
  exactly what the offline :func:`service.road.iri.iri` gives on the same grid. Each
  wheel path is a profile of its own: the three axles run over the same track,
  so their IRIs estimate the same figure and their mean per side halves the
  estimator's noise without aligning them by the wheelbase. Reported: the mean
  rectified slope over the last ``window_m`` (100 m) of grid steps per wheel
  (×1000), averaged over the axles of each side (:attr:`RoadStats.iri_tracks`:
  left, right) and over both sides (:attr:`RoadStats.iri_m_per_km`). The
  recursion runs 11 m behind the vehicle (its initialisation slope), so the
  window is the 100 m ending 11 m back. NaN until at least half the window
  holds values.
* **Dynamic load coefficient** DLC = σ(Fn)/mean(Fn) per wheel (MODEL.md §8)
  over the last ``dlc_window_s`` (10 s) of cycles with a valid estimate while
  moving (speed ≥ ``min_speed_m_s``), population σ. The frame carries one
  number, the largest over the wheels (:attr:`RoadStats.dlc`; the most
  road-damaging wheel). NaN until the window is full.
* **Road stress factor** Φ = 1 + 6·DLC² + 3·DLC⁴ (fourth power law, Gaussian
  loads), per wheel and of the worst wheel.

Gaps: an invalid estimate, a non-finite ``u`` of a wheel or a non-finite,
negative speed (CCVS1 missing) breaks the profile of the affected wheels
(they restart with a new 11 m initialisation); with no speed the distance is
frozen and nothing is added, so every figure is held, never corrupted by a
guessed distance. A cycle that covers more than ``max_step_m`` (a stalled
loop) is a gap too, which bounds the grid samples per cycle.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

from service.errors import ConfigError
from service.estimation.estimator import Estimate
from service.road.iri import IriStream

__all__ = ["N_WHEELS", "RoadStats", "road_stress_factor"]

FloatArray = npt.NDArray[np.float64]

N_WHEELS: Final = 6
"""Wheels in MODEL.md order: steer L/R, drive L/R, trailer L/R."""
_LEFT: Final = np.array([0, 2, 4])
_RIGHT: Final = np.array([1, 3, 5])


def road_stress_factor(dlc: float | npt.ArrayLike) -> float | FloatArray:
    """Road stress factor Φ = 1 + 6·DLC² + 3·DLC⁴ [-] of a DLC [-] (MODEL.md §8)."""
    d2 = np.square(np.asarray(dlc, dtype=np.float64))
    phi = 1.0 + 6.0 * d2 + 3.0 * d2 * d2
    return float(phi) if phi.ndim == 0 else phi


class RoadStats:
    """Road roughness, DLC and road stress factor, updated every cycle (module docstring).

    Args:
        window_m: Distance over which the IRI is averaged [m].
        dlc_window_s: Time window of the DLC [s].
        cycle_s: Nominal cycle period [s] (sets the DLC window in samples).
        dx_m: Profile grid spacing [m].
        min_speed_m_s: Slowest speed at which load samples count for the DLC [m/s].
        max_step_m: Longest distance one cycle may cover before it counts as a gap [m].

    Raises:
        ConfigError: on a non-positive or inconsistent setting.
    """

    def __init__(
        self,
        *,
        window_m: float = 100.0,
        dlc_window_s: float = 10.0,
        cycle_s: float = 0.01,
        dx_m: float = 0.25,
        min_speed_m_s: float = 1.0,
        max_step_m: float = 2.0,
    ) -> None:
        for name, value in (
            ("window_m", window_m),
            ("dlc_window_s", dlc_window_s),
            ("cycle_s", cycle_s),
            ("dx_m", dx_m),
            ("max_step_m", max_step_m),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"road statistics: {name} must be positive, got {value}")
        if not (math.isfinite(min_speed_m_s) and min_speed_m_s >= 0):
            raise ConfigError(f"road statistics: min_speed_m_s must be >= 0, got {min_speed_m_s}")
        n_iri = round(window_m / dx_m)
        n_dlc = round(dlc_window_s / cycle_s)
        if n_iri < 2 or n_dlc < 2:
            raise ConfigError("road statistics: each window must hold at least two samples")
        self.dx_m = float(dx_m)
        self.min_speed_m_s = float(min_speed_m_s)
        self.max_step_m = float(max_step_m)
        self._stream = IriStream(self.dx_m, N_WHEELS)
        # profile resampling: distance of the last cycle [m], its elevations [m],
        # next grid point [m] (always beyond the last cycle's distance)
        self.distance_m = 0.0
        """Distance travelled with a known speed [m]."""
        self._u_prev = np.full(N_WHEELS, np.nan)
        self._next_grid_m = self.dx_m
        # IRI window: rectified slopes per grid step [m/m], NaN where none
        self._rs = np.full((n_iri, N_WHEELS), np.nan)
        self._rs_pos = 0
        self._rs_sum = np.zeros(N_WHEELS)
        self._rs_count = np.zeros(N_WHEELS, dtype=np.int64)
        self._rs_min_count = (n_iri + 1) // 2
        # DLC window: wheel loads minus a reference [N] (running sums stay well conditioned)
        self._fn = np.zeros((n_dlc, N_WHEELS))
        self._fn_pos = 0
        self._fn_count = 0
        self._fn_ref = np.zeros(N_WHEELS)
        self._fn_sum = np.zeros(N_WHEELS)
        self._fn_sq = np.zeros(N_WHEELS)

    def reset(self) -> None:
        """Forget everything (a new drive)."""
        self._stream.reset()
        self.distance_m = 0.0
        self._u_prev.fill(np.nan)
        self._next_grid_m = self.dx_m
        self._rs.fill(np.nan)
        self._rs_pos = 0
        self._rs_sum.fill(0.0)
        self._rs_count.fill(0)
        self._fn.fill(0.0)
        self._fn_pos = self._fn_count = 0
        self._fn_sum.fill(0.0)
        self._fn_sq.fill(0.0)

    def update(self, est: Estimate, speed_m_s: float, dt: float) -> None:
        """One cycle: estimate, vehicle speed [m/s] (NaN: unknown), cycle length dt [s]."""
        moving = math.isfinite(speed_m_s) and speed_m_s >= 0.0 and math.isfinite(dt) and dt > 0.0
        if not moving:  # distance unknown: break the profile, hold every figure
            self._u_prev.fill(np.nan)
            return
        u = est.u if est.valid else np.full(N_WHEELS, np.nan)
        self._profile(np.asarray(u, dtype=np.float64), speed_m_s * dt)
        if est.valid and speed_m_s >= self.min_speed_m_s:
            self._loads(np.asarray(est.fn, dtype=np.float64))

    def _profile(self, u: FloatArray, step_m: float) -> None:
        """Advance the distance by ``step_m`` [m]; grid samples of the elevations ``u`` [m]."""
        s0 = self.distance_m
        s1 = s0 + step_m
        self.distance_m = s1
        if step_m > self.max_step_m:  # a stalled loop: restart beyond it
            self._next_grid_m = (math.floor(s1 / self.dx_m) + 1) * self.dx_m
            self._u_prev = u.copy()
            return
        u0 = self._u_prev
        g = self._next_grid_m
        while g <= s1:
            y = u0 + (g - s0) / step_m * (u - u0)
            self._push_rectified(self._stream.push(y))
            g += self.dx_m
        self._next_grid_m = g
        self._u_prev = u.copy()

    def _push_rectified(self, rs: FloatArray) -> None:
        """Slide the IRI window by one grid step of rectified slopes ``rs`` (6,) [m/m]."""
        pos = self._rs_pos
        old = self._rs[pos]
        old_ok, new_ok = np.isfinite(old), np.isfinite(rs)
        self._rs_sum += np.where(new_ok, rs, 0.0) - np.where(old_ok, old, 0.0)
        self._rs_count += new_ok.astype(np.int64) - old_ok
        self._rs[pos] = rs
        pos = self._rs_pos = (pos + 1) % self._rs.shape[0]
        if pos == 0:  # once per window: drop the rounding drift of the running sum
            self._rs_sum = np.nansum(self._rs, axis=0)

    def _loads(self, fn: FloatArray) -> None:
        """Slide the DLC window by one cycle of wheel loads ``fn`` (6,) [N]."""
        if not np.isfinite(fn).all():
            return
        if self._fn_count == 0:
            self._fn_ref = fn.copy()
        x = fn - self._fn_ref
        pos = self._fn_pos
        n = self._fn.shape[0]
        if self._fn_count == n:
            old = self._fn[pos]
            self._fn_sum += x - old
            self._fn_sq += x * x - old * old
        else:
            self._fn_sum += x
            self._fn_sq += x * x
            self._fn_count += 1
        self._fn[pos] = x
        pos = self._fn_pos = (pos + 1) % n
        if pos == 0:  # once per window: drop the rounding drift of the running sums
            self._fn_sum = self._fn.sum(axis=0)
            self._fn_sq = np.square(self._fn).sum(axis=0)

    @property
    def iri_per_wheel(self) -> FloatArray:
        """IRI of each wheel path over the window [m/km] (6,), NaN where too few values."""
        count = self._rs_count
        enough = count >= self._rs_min_count
        return np.where(enough, 1000.0 * self._rs_sum / np.maximum(count, 1), np.nan)

    @property
    def iri_tracks(self) -> tuple[float, float]:
        """IRI of the left and right tracks [m/km]: mean over the axles that have one."""
        per_wheel = self.iri_per_wheel
        return _finite_mean(per_wheel[_LEFT]), _finite_mean(per_wheel[_RIGHT])

    @property
    def iri_m_per_km(self) -> float:
        """Road roughness [m/km]: the mean of the two tracks (of the one known); NaN if none."""
        return _finite_mean(np.array(self.iri_tracks))

    @property
    def dlc_per_wheel(self) -> FloatArray:
        """DLC of each wheel [-] (6,); NaN until the window is full or where mean(Fn) ≤ 0."""
        n = self._fn_count
        if n < self._fn.shape[0]:
            return np.full(N_WHEELS, np.nan)
        mean_x = self._fn_sum / n
        var = np.maximum(self._fn_sq / n - mean_x * mean_x, 0.0)
        mean = self._fn_ref + mean_x
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(mean > 0.0, np.sqrt(var) / mean, np.nan)

    @property
    def dlc(self) -> float:
        """The largest DLC over the wheels [-] (``DynamicLoadCoefficient``); NaN if none."""
        d = self.dlc_per_wheel
        ok = np.isfinite(d)
        return float(d[ok].max()) if ok.any() else math.nan

    @property
    def road_stress_factor_per_wheel(self) -> FloatArray:
        """Road stress factor Φ of each wheel [-] (6,), NaN where its DLC is."""
        return np.asarray(road_stress_factor(self.dlc_per_wheel))

    @property
    def road_stress_factor(self) -> float:
        """Road stress factor Φ of the wheel with the largest DLC [-]; NaN if none."""
        return float(road_stress_factor(self.dlc))


def _finite_mean(values: FloatArray) -> float:
    """Mean of the finite entries; NaN when there are none."""
    ok = np.isfinite(values)
    return float(values[ok].mean()) if ok.any() else math.nan
