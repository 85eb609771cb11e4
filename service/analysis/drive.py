"""One recorded drive → its analysis: the service's chain over the recorded frames.

:func:`analyze_drive` reads the frames (:mod:`service.analysis.readers`), runs
them through the live service's chain (:mod:`service.analysis.chains`: parser
with its E2E, counter and timeout checks, cycle assembler, estimator, TTR,
warning state machine; compiled for the onboard estimator, tested equal to the
Python objects) and reduces the cycles, block by block, to the summary of CLI.md
(:mod:`service.analysis.summary`) and, on request, to the per-cycle
:class:`DriveSeries` the report and the export plot.

Streaming: frames are read a block (an MCAP chunk, 4096 text lines) at a time and
cycles reduced :data:`~service.analysis.chains.BLOCK_CYCLES` or more at a time, so
the summary needs O(1) memory whatever the drive's length; the series
(``keep_series``, the default, which the report needs) grows with the drive, a few
hundred bytes a cycle.

The smoothed estimate (:class:`service.analysis.smoother.Smoother`) runs over those blocks
with :data:`SMOOTH_MARGIN_CYCLES` of overlap on both sides, which are dropped
(the lag of a fixed-lag smoother is a fraction of the margin). Its wheel loads
and road profile then give the weighing, DLC, road stress and IRI figures; the
warnings always stay the live ones.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.analysis.accuracy import TRUTH_FIELDS, AccuracySums, TruthCursor
from service.analysis.chains import ChainBlock, joined, make_chain, rows
from service.analysis.cycle_blocks import CycleArrays
from service.analysis.readers import FrameSource
from service.analysis.smoother import Smoother
from service.analysis.summary import DriveTotals, drive_summary
from service.analysis.weighing import WeightLimits
from service.drivelog import DriveLogReader
from service.errors import LogError
from service.estimation.warning import WarningConfig
from service.onboard.runtime import ServiceConfig
from service.vehicle.model import ITH, model_arrays
from service.vehicle.params import Vehicle

log = logging.getLogger(__name__)

SMOOTH_MARGIN_CYCLES = 500
"""Overlap of the smoothing windows on each side (5 s) [-]."""


@dataclass
class DriveSeries:
    """The drive per cycle, n cycles (the report's and the export's input).

    t (n,) [s] from the drive's start (its first frame); ltr_axles (n, 3) and
    ltr_vehicle (n,) [-]; fn (n, 6) [N] the live estimate; fn_smoothed (n, 6) [N]
    the smoothed one (:mod:`service.analysis.smoother`); roll (n,) [rad] measured θ; road (n, 6) [m]
    the estimated road under each wheel; level (n,) the warning level;
    valid (n,) the estimate was valid; speed (n,) [m/s]; truth_fn (n, 6) [N] the
    simulator's truth, when the log has ``/truth``.
    """

    t: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: np.ndarray
    fn: np.ndarray
    fn_smoothed: np.ndarray
    roll: np.ndarray
    road: np.ndarray
    level: np.ndarray
    valid: np.ndarray
    speed: np.ndarray
    truth_fn: np.ndarray | None


@dataclass
class DriveAnalysis:
    """summary: the CLI.md JSON object of this drive; series: per cycle (empty, n = 0,
    when analysed without ``keep_series``); thresholds: the caution, warning and
    critical |LTR| of the vehicle file [-]."""

    summary: dict[str, Any]
    series: DriveSeries
    thresholds: tuple[float, float, float]


class _WindowedSmoother:
    """Runs the smoother over overlapping windows; hands each block back with its smoothed
    wheel loads and road profile (one block later: it needs the next block's head)."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.smoother = Smoother(vehicle)
        self._pending: ChainBlock | None = None
        self._tail: CycleArrays | None = None

    def push(self, block: ChainBlock | None) -> tuple[ChainBlock, np.ndarray, np.ndarray] | None:
        """Take the next block (None: the drive ended); the previous one, smoothed."""
        previous, self._pending = self._pending, block
        if previous is None:
            return None
        parts = [p for p in (self._tail, previous.cycles) if p is not None]
        if block is not None:
            parts.append(rows(block.cycles, 0, SMOOTH_MARGIN_CYCLES))
        c = joined(parts)
        out = self.smoother.smooth_arrays(c.q, c.ay_meas, c.valid_speed, c.fresh, c.dt)
        a = len(self._tail) if self._tail is not None else 0
        b = a + len(previous)
        self._tail = rows(previous.cycles, -SMOOTH_MARGIN_CYCLES, copy=True)
        return previous, np.asarray(out.fn)[a:b], np.asarray(out.u)[a:b]


def analyze_drive(
    path: Path,
    *,
    vehicle: Vehicle,
    estimator: str = "smo",
    progress: bool = False,
    keep_series: bool = True,
    limits: WeightLimits | None = None,
    compiled: bool = True,
    input_addresses: Mapping[str, int] | None = None,
) -> DriveAnalysis:
    """Analyse one recorded drive (module docstring).

    path: an MCAP drive log or any python-can log; vehicle: the parameter set the
    service ran with; estimator: a registered estimator name; progress: a tqdm bar
    on stderr when it is a terminal; keep_series: build :attr:`DriveAnalysis.series`
    (the report needs it; without, memory stays bounded); limits: the overload
    limits (default: EU 96/53/EC, :mod:`service.analysis.weighing`); compiled: run
    the compiled chain where the estimator has one (False: the live service's Python
    objects, the reference; the results are the same, :mod:`service.analysis.chains`);
    input_addresses: the source address of an input by message name, as the service
    ran with (``--input-address``; default the DBC's).

    Raises :class:`LogError` for a log without any frame of the bus contract (or
    unreadable), :class:`ConfigError` for an unknown format or estimator.
    """
    started = time.perf_counter()
    source = FrameSource(path)
    chain = make_chain(
        vehicle,
        estimator,
        deadline_s=ServiceConfig().deadline_s,
        compiled=compiled,
        input_addresses=input_addresses,
    )
    smoother = _WindowedSmoother(vehicle)
    fc = model_arrays(vehicle).fc
    totals = DriveTotals(fc=fc)
    truth_reader = DriveLogReader(path) if source.has_truth else None
    truth = TruthCursor(truth_reader.array_blocks("/truth", TRUTH_FIELDS)) if truth_reader else None
    accuracy = AccuracySums(fc) if truth is not None else None
    parts: dict[str, list[np.ndarray]] = {}
    bar = tqdm(
        unit=" cycles",
        unit_scale=True,
        desc=path.name,
        disable=not (progress and sys.stderr.isatty()),
        file=sys.stderr,
    )

    def reduce(block: ChainBlock, fn_s: np.ndarray, u_s: np.ndarray) -> None:
        assert chain.times.first is not None
        c, r = block.cycles, block.results
        t = c.t - chain.times.first
        truth_fn = None
        if truth is not None and accuracy is not None:
            truth_fn, lifted = truth.at(c.opened)
            accuracy.add(
                t, r.valid, r.fn, fn_s, r.ltr_vehicle, r.level, totals.last_level, truth_fn, lifted
            )
        totals.add(t, c.dt, r.ltr_axles, r.level, r.axle, r.valid, c.speed, fn_s, u_s)
        if keep_series:
            columns = {
                "t": t,
                "ltr_axles": r.ltr_axles,
                "ltr_vehicle": r.ltr_vehicle,
                "fn": r.fn,
                "fn_smoothed": fn_s,
                "roll": c.q[:, ITH],
                "road": u_s,
                "level": r.level,
                "valid": r.valid,
                "speed": c.speed,
            }
            if truth_fn is not None:
                columns["truth_fn"] = truth_fn
            for key, column in columns.items():
                parts.setdefault(key, []).append(np.array(column))
        bar.update(len(block))

    try:
        for block in chain.blocks(source):
            done = smoother.push(block)
            if done is not None:
                reduce(*done)
        done = smoother.push(None)
        if done is not None:
            reduce(*done)
    finally:
        bar.close()
        if truth_reader is not None:
            truth_reader.close()
    stats = chain.stats
    totals.duration_s = chain.times.span_s
    if accuracy is not None and not accuracy.paired:
        log.warning(
            "%s: its /truth is on another clock than its frames (a `sim --live` log: bus "
            "time against simulation time): no accuracy block",
            path,
        )
    if stats.decoded == 0:
        raise LogError(
            f"{path}: no frames of the bus contract (CAN.md inputs) among {chain.frames} frames"
        )
    elapsed = time.perf_counter() - started
    summary = drive_summary(
        path,
        totals,
        vehicle=vehicle,
        limits=limits or WeightLimits(),
        frames=chain.frames,
        stats=stats,
        extra={
            "format": source.format,
            "topic": source.topic,
            "estimator": estimator,
            "smoothed": True,
            "frames_skipped": chain.skipped,
            "frames_out_of_order": chain.times.out_of_order,
            "cycles": chain.cycles,
            "cycles_merged": chain.merged,
            "divergences": chain.divergences,
            "chain_us_per_cycle": chain.cost_us(),
        },
        accuracy=accuracy.figures(True) if accuracy is not None and accuracy.paired else None,
        elapsed_s=elapsed,
    )
    config = WarningConfig.from_vehicle(vehicle)
    return DriveAnalysis(
        summary,
        _series(parts, truth is not None),
        (config.caution_ltr, config.warning_ltr, config.critical_ltr),
    )


def _series(parts: dict[str, list[np.ndarray]], truth: bool) -> DriveSeries:
    """Concatenate the kept blocks (empty arrays when none were kept)."""
    shapes = {"ltr_axles": (3,), "fn": (6,), "road": (6,), "fn_smoothed": (6,), "truth_fn": (6,)}
    dtypes = {"level": np.int8, "valid": bool}

    def column(key: str) -> np.ndarray:
        empty = np.empty((0, *shapes.get(key, ())), dtypes.get(key, np.float64))
        return np.concatenate([empty, *parts.get(key, [])])

    return DriveSeries(
        t=column("t"),
        ltr_axles=column("ltr_axles"),
        ltr_vehicle=column("ltr_vehicle"),
        fn=column("fn"),
        fn_smoothed=column("fn_smoothed"),
        roll=column("roll"),
        road=column("road"),
        level=column("level"),
        valid=column("valid"),
        speed=column("speed"),
        truth_fn=column("truth_fn") if truth else None,
    )
