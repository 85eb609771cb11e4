"""Benchmarks behind ``rollover bench``: each returns figures for the JSON of CLI.md.

Speed is measured here, never asserted in tests. Where a figure has a natural
baseline (cantools decode, the UKF) it is measured in the same run, so ratios
hold on a noisy machine.
"""

from __future__ import annotations

import logging
import os
import platform
import time
from typing import Any

from service.can import bench_decode
from service.params import load_vehicle
from sim.offline import simulate_scenario
from sim.scenarios import get_scenario

log = logging.getLogger(__name__)


def machine() -> str:
    """CPU model, core count and Python version of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def bench_sim(quick: bool = False) -> dict[str, float]:
    """sim_realtime_factor: plant, road and inputs of ``normal-mix`` (1 h, quick: 5 min)."""
    vehicle = load_vehicle()
    scenario = get_scenario("normal-mix")
    simulate_scenario(scenario.build(0, 20.0), vehicle, [])  # compile / warm caches
    duration = 300.0 if quick else 3600.0
    t0 = time.perf_counter()
    summary = simulate_scenario(scenario.build(0, duration), vehicle, [])
    elapsed = time.perf_counter() - t0  # includes building the road and the manoeuvre
    return {
        "sim_realtime_factor": summary.simulated_s / elapsed,
        "sim_hour_s": elapsed * 3600.0 / summary.simulated_s,
    }


def bench_can(quick: bool = False) -> dict[str, float]:
    """The live and batch decoders against plain cantools, same frames, same run."""
    return bench_decode(n_frames=20_000 if quick else 50_000, repeat=3 if quick else 5)


def run_all(quick: bool = False) -> dict[str, Any]:
    """Every benchmark, in one dict."""
    out: dict[str, Any] = {"machine": machine()}
    for bench in (bench_can, bench_sim):
        log.info("bench: %s", bench.__name__)
        out.update(bench(quick))
    return out
