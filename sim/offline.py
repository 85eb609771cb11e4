"""Offline simulation: run a scenario as fast as possible and write its drive log.

The plant runs chunk by chunk; every sample the sensors see (100 Hz) becomes a
``/truth`` message; the run's scenario, seed and events go to MCAP metadata.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.drivelog import DriveLogWriter
from service.model import ltr
from service.params import Vehicle
from sim.plant import Plant, PlantChunk, RunLog
from sim.scenarios import ScenarioRun

log = logging.getLogger(__name__)


@dataclass
class SimSummary:
    """What ``rollover sim`` reports: simulated time [s], wall time [s], events."""

    scenario: str
    seed: int
    duration_s: float
    simulated_s: float
    elapsed_s: float
    rolled_over: bool
    max_abs_ltr: float
    events: list[dict[str, Any]] = field(default_factory=list)
    out: str | None = None

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second [-]."""
        return self.simulated_s / self.elapsed_s if self.elapsed_s > 0 else math.inf

    def to_json(self) -> dict[str, Any]:
        """The ``sim --json`` object."""
        return {
            "scenario": self.scenario, "seed": self.seed, "duration_s": self.duration_s,
            "simulated_s": self.simulated_s, "elapsed_s": self.elapsed_s,
            "realtime_factor": self.realtime_factor, "rolled_over": self.rolled_over,
            "max_abs_ltr": self.max_abs_ltr, "events": self.events, "out": self.out,
        }


def _none_if_nan(rows: list[Any]) -> list[Any]:
    return [None if isinstance(x, float) and math.isnan(x) else x for x in rows]


def truth_messages(c: PlantChunk) -> Iterator[tuple[int, dict[str, Any]]]:
    """(log time [ns], ``/truth`` message) for every sample of a chunk (CLI.md fields)."""
    axles, veh = ltr(c.fn)
    cols = zip(c.t.tolist(), c.q.tolist(), c.qd.tolist(), c.fn.tolist(), axles.tolist(),
               veh.tolist(), c.u.tolist(), c.ay.tolist(), c.speed.tolist(),
               c.lifted.tolist(), strict=True)
    for t, q, qd, fn, la, lv, u, ay, v, lifted in cols:
        yield round(t * 1e9), {
            "t": t, "q": q, "qd": qd, "fn": fn, "ltr_axles": _none_if_nan(la),
            "ltr_vehicle": None if math.isnan(lv) else lv, "u": u, "ay": ay, "speed": v,
            "lifted": lifted,
        }


ChunkSink = Callable[[PlantChunk], None]


def simulate_scenario(
    run: ScenarioRun, nominal: Vehicle, sinks: list[ChunkSink], *, chunk_s: float = 10.0,
) -> SimSummary:
    """Run ``run`` on the plant (its true vehicle) and hand every chunk to each sink."""
    actual = run.actual_vehicle(nominal)
    plant = Plant(actual)
    run_log = RunLog()
    max_ltr = 0.0
    t0 = time.perf_counter()
    for chunk in plant.run(run.inputs(nominal), run.duration_s, chunk_s=chunk_s,
                           log_out=run_log):
        axles, _ = ltr(chunk.fn)
        if axles.size:
            max_ltr = max(max_ltr, float(np.nanmax(np.abs(axles), initial=0.0)))
        for sink in sinks:
            sink(chunk)
    elapsed = time.perf_counter() - t0
    events = [{"t": e.t, "kind": e.kind, "wheel": e.wheel} for e in run_log.events]
    return SimSummary(run.name, run.seed, run.duration_s, run_log.end_t + plant.sample_dt,
                      elapsed, run_log.rolled_over, max_ltr, events)


def write_drive(run: ScenarioRun, nominal: Vehicle, out: Path) -> SimSummary:
    """Simulate ``run`` and write its drive log (``/truth``) to ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with DriveLogWriter(out) as writer:
        writer.write_metadata("scenario", {"name": run.name, "seed": str(run.seed),
                                           "duration_s": str(run.duration_s),
                                           "payload_kg": str(run.payload_kg),
                                           "vehicle": nominal.name})

        def to_truth(chunk: PlantChunk) -> None:
            for t_ns, msg in truth_messages(chunk):
                writer.write("/truth", t_ns, msg)

        summary = simulate_scenario(run, nominal, [to_truth])
        writer.write_metadata("events", {str(k): f"{e['t']:.3f} {e['kind']} {e['wheel']}"
                                         for k, e in enumerate(summary.events)})
    summary.out = str(out)
    log.info("%s: %.1f s simulated in %.2f s (%.0fx real time) -> %s", run.name,
             summary.simulated_s, summary.elapsed_s, summary.realtime_factor, out)
    return summary
