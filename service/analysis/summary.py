"""The figures of a drive, reduced block by block, and the JSON of CLI.md.

:class:`DriveTotals` takes the cycles of a drive a block at a time (O(1)
memory): LTR maxima, the warnings (one entry per level change to a level ≥ 1,
as the ``/warning`` topic has them, ended by the next change), the time in each
level, the mean wheel loads (onboard weighing), the dynamic load coefficient per
wheel over the whole drive (MODEL.md §8: σ(Fn)/mean(Fn) over the valid cycles
while moving, population σ) with its road stress factor, the distance from the
speed, and the IRI per track (MODEL.md §7) of the estimated road profile:
each wheel's elevation resampled at the distance travelled onto a 0.25 m grid
and run through the Sayers recursion (:class:`service.road.iri.IriStream`, the offline
:func:`service.road.iri.iri` step by step), the mean rectified slope of the whole
drive per wheel, averaged over the three axles of each side (left, right) as
:class:`service.road.roadstats.RoadStats` does over its window.

:func:`fleet_summary` aggregates several drives' summaries (``"fleet"``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.analysis.weighing import WeightLimits, weigh
from service.can.parser import ParserStats
from service.jsonsafe import json_safe
from service.road.iri import IriStream
from service.road.roadstats import road_stress_factor
from service.vehicle.params import Vehicle

DX_M = 0.25
"""IRI profile grid [m] (Sayers' spacing)."""
MAX_STEP_M = 2.0
"""A cycle covering more than this breaks the profile [m] (as RoadStats)."""
MIN_SPEED_M_S = 1.0
"""Slowest speed at which wheel loads count for the DLC [m/s] (as RoadStats)."""
WORST_EVENTS = 10
"""Events listed in the fleet summary [-]."""


@dataclass
class DriveTotals:
    """Running figures of one drive (module docstring); fc: static wheel loads (6,) [N].

    A figure no cycle has given yet is NaN (JSON null), never 0: ``max_abs_ltr_axles``
    (3,) [-] until the first valid cycle."""

    fc: np.ndarray
    last_level: int = 0
    max_abs_ltr_axles: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    warnings: list[dict[str, Any]] = field(default_factory=list)
    time_in_level: np.ndarray = field(default_factory=lambda: np.zeros(4))
    duration_s: float = 0.0
    """The span of the drive's finite frame times [s] (set by whoever read the frames)."""
    end_s: float = 0.0
    """The latest cycle time [s from start]: where a warning still open ends."""
    distance_m: float = 0.0
    cycles: int = 0
    valid_cycles: int = 0
    _load_n: int = 0
    _load_sum: np.ndarray = field(default_factory=lambda: np.zeros(6))
    _dlc_n: int = 0
    _dlc_sum: np.ndarray = field(default_factory=lambda: np.zeros(6))
    _dlc_sq: np.ndarray = field(default_factory=lambda: np.zeros(6))
    _iri: IriStream = field(default_factory=lambda: IriStream(DX_M, 6))
    _s_m: float = 0.0
    _next_grid_m: float = DX_M
    _u_prev: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    _rs_sum: np.ndarray = field(default_factory=lambda: np.zeros(6))
    _rs_n: np.ndarray = field(default_factory=lambda: np.zeros(6, np.int64))

    def add(
        self,
        t: np.ndarray,
        dt: np.ndarray,
        ltr_axles: np.ndarray,
        level: np.ndarray,
        axle: np.ndarray,
        valid: np.ndarray,
        speed: np.ndarray,
        fn: np.ndarray,
        u: np.ndarray,
    ) -> None:
        """One block of cycles: t (n,) [s from start], dt (n,) [s], ltr_axles (n, 3) [-],
        level, axle (n,), valid (n,), speed (n,) [m/s], fn (n, 6) [N], u (n, 6) [m]."""
        n = t.size
        if n == 0:
            return
        self.cycles += n
        self.valid_cycles += int(valid.sum())
        self.end_s = max(self.end_s, float(np.max(t)))
        mag = np.abs(np.where(valid[:, None], ltr_axles, np.nan))
        self.max_abs_ltr_axles = np.fmax(self.max_abs_ltr_axles, np.fmax.reduce(mag, axis=0))
        self._warnings(t, level, axle, ltr_axles)
        self.time_in_level += np.bincount(level.astype(np.int64), weights=dt, minlength=4)[:4]
        moving = np.isfinite(speed) & (speed >= 0)
        step = np.where(moving, speed * dt, np.nan)
        self.distance_m += float(np.nansum(step))
        ok = valid & np.isfinite(fn).all(axis=1)
        self._load_n += int(ok.sum())
        self._load_sum += fn[ok].sum(axis=0)
        dyn = ok & moving & (speed >= MIN_SPEED_M_S)
        x = fn[dyn] - self.fc  # about the static loads: well-conditioned sums
        self._dlc_n += int(dyn.sum())
        self._dlc_sum += x.sum(axis=0)
        self._dlc_sq += (x * x).sum(axis=0)
        self._profile(np.where(valid[:, None], u, np.nan), step)

    def _warnings(
        self, t: np.ndarray, level: np.ndarray, axle: np.ndarray, ltr_axles: np.ndarray
    ) -> None:
        previous = np.concatenate([[self.last_level], level[:-1]])
        for k in np.flatnonzero(level != previous).tolist():
            if self.warnings and self.warnings[-1]["t_end"] is None:
                self.warnings[-1]["t_end"] = float(t[k])
            lv = int(level[k])
            if lv > 0:
                a = int(axle[k])
                ltr = float(ltr_axles[k, a]) if a < 3 else math.nan
                self.warnings.append(
                    {"t_start": float(t[k]), "t_end": None, "level": lv, "axle": a, "ltr": ltr}
                )
        self.last_level = int(level[-1])

    def _profile(self, u: np.ndarray, step: np.ndarray) -> None:
        """Resample the road under each wheel onto the distance grid; the IRI sums."""
        broken = ~np.isfinite(step) | (step > MAX_STEP_M)
        u = np.where(broken[:, None], np.nan, u)
        s = self._s_m + np.cumsum(np.where(np.isfinite(step), step, 0.0))
        points = np.concatenate([[self._s_m], s])
        values = np.concatenate([self._u_prev[None, :], u])
        grid = np.arange(self._next_grid_m, points[-1] + 1e-12, DX_M)
        if grid.size:
            hi = np.clip(np.searchsorted(points, grid, side="left"), 1, points.size - 1)
            lo = hi - 1
            span = points[hi] - points[lo]
            with np.errstate(invalid="ignore", divide="ignore"):
                w = np.where(span > 0, (grid - points[lo]) / span, 1.0)
            y = values[lo] + w[:, None] * (values[hi] - values[lo])
            rs = self._iri.push_many(y)
            ok = np.isfinite(rs)
            self._rs_sum += np.where(ok, rs, 0.0).sum(axis=0)
            self._rs_n += ok.sum(axis=0)
            self._next_grid_m = float(grid[-1] + DX_M)
        self._s_m = float(points[-1])
        self._u_prev = values[-1].copy()

    def close_warnings(self) -> None:
        """End the warning still open at the end of the drive."""
        if self.warnings and self.warnings[-1]["t_end"] is None:
            self.warnings[-1]["t_end"] = self.end_s

    @property
    def wheel_load_mean_n(self) -> np.ndarray:
        """Mean wheel loads over the valid cycles (6,) [N]; NaN if none."""
        return self._load_sum / self._load_n if self._load_n else np.full(6, np.nan)

    @property
    def dlc(self) -> np.ndarray:
        """DLC per wheel over the drive (6,) [-]; NaN with fewer than two cycles."""
        n = self._dlc_n
        if n < 2:
            return np.full(6, np.nan)
        mean_x = self._dlc_sum / n
        var = np.maximum(self._dlc_sq / n - mean_x**2, 0.0)
        mean = self.fc + mean_x
        return np.where(mean > 0, np.sqrt(var) / np.where(mean > 0, mean, 1.0), np.nan)

    @property
    def iri_tracks(self) -> list[float] | None:
        """IRI of the left and right tracks [m/km]; None when no wheel has one."""
        per_wheel = np.where(
            self._rs_n > 0, 1000.0 * self._rs_sum / np.maximum(self._rs_n, 1), np.nan
        )
        if not np.isfinite(per_wheel).any():
            return None
        return [_finite_mean(per_wheel[0::2]), _finite_mean(per_wheel[1::2])]


def _finite_mean(values: np.ndarray) -> float:
    ok = np.isfinite(values)
    return float(values[ok].mean()) if ok.any() else math.nan


def drive_summary(
    path: Path,
    totals: DriveTotals,
    *,
    vehicle: Vehicle,
    limits: WeightLimits,
    frames: int,
    stats: ParserStats,
    extra: dict[str, Any],
    accuracy: dict[str, Any] | None,
    elapsed_s: float,
) -> dict[str, Any]:
    """The ``analyze --json`` object of one drive (CLI.md keys first, then more)."""
    totals.close_warnings()
    mean = totals.wheel_load_mean_n
    w = weigh(mean, totals.valid_cycles, vehicle.g, limits)
    dlc = totals.dlc
    duration = totals.duration_s
    out: dict[str, Any] = {
        "input": str(path),
        "duration_s": duration,
        "frames": frames,
        "bad_frames": stats.dropped,
        "max_abs_ltr": float(np.fmax.reduce(totals.max_abs_ltr_axles)),
        "warnings": totals.warnings,
        "time_in_level_s": {str(k): float(v) for k, v in enumerate(totals.time_in_level)},
        "wheel_load_mean_kn": (mean / 1000.0).tolist(),
        "dlc": dlc.tolist(),
        "road_stress_factor": np.asarray(road_stress_factor(dlc)).tolist(),
        "iri_m_per_km": totals.iri_tracks,
        "axle_load_static_kg": list(w.axle_kg),
        "gross_kg": w.gross_kg,
        "overload": w.overload,
        "accuracy": accuracy,
        "elapsed_s": elapsed_s,
        "realtime_factor": duration / elapsed_s if elapsed_s > 0 else math.inf,
        "ltr_axle_max": totals.max_abs_ltr_axles.tolist(),
        "max_level": max((e["level"] for e in totals.warnings), default=0),
        "distance_km": totals.distance_m / 1000.0,
        "valid_fraction": totals.valid_cycles / totals.cycles if totals.cycles else math.nan,
        "weight_limits_kg": [*limits.axles_kg, limits.gross_kg],
        "weight_tolerance": limits.tolerance,
        "frames_decoded": stats.decoded,
        "frames_foreign": stats.unknown_id,
        **extra,
    }
    return json_safe(out)


def fleet_summary(
    drives: Sequence[dict[str, Any]], skipped: Sequence[dict[str, str]] = ()
) -> dict[str, Any]:
    """The ``"fleet"`` aggregate of several drive summaries: drives ranked by max |LTR|,
    warnings (entries at level ≥ 1) per 1000 km and per hour, the worst events
    (highest level, then largest |LTR|) with their drive and time; ``skipped``: the
    drives left out as bad input (``{"input", "reason"}``), counted and listed."""
    hours = sum(d["duration_s"] for d in drives) / 3600.0
    km = sum(d.get("distance_km") or 0.0 for d in drives)
    n_warnings = sum(len(d["warnings"]) for d in drives)
    ranking = sorted(drives, key=lambda d: -(d["max_abs_ltr"] or 0.0))
    events = [{"input": d["input"], **e} for d in drives for e in d["warnings"]]
    events.sort(key=lambda e: (-e["level"], -abs(e["ltr"] or 0.0), e["input"], e["t_start"]))
    by_level = {str(k): sum(1 for e in events if e["level"] == k) for k in (1, 2, 3)}
    return json_safe(
        {
            "drives": len(drives),
            "duration_h": hours,
            "distance_km": km,
            "warnings": n_warnings,
            "warnings_by_level": by_level,
            "warnings_per_1000_km": n_warnings / km * 1000.0 if km > 0 else None,
            "warnings_per_hour": n_warnings / hours if hours > 0 else None,
            "ranking": [
                {"input": d["input"], "max_abs_ltr": d["max_abs_ltr"], "max_level": d["max_level"]}
                for d in ranking
            ],
            "worst_events": events[:WORST_EVENTS],
            "overloaded": [d["input"] for d in drives if d["overload"]],
            "frames": sum(d["frames"] for d in drives),
            "bad_frames": sum(d["bad_frames"] for d in drives),
            "skipped": len(skipped),
            "skipped_drives": list(skipped),
        }
    )
