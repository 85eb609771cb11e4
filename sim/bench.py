"""Benchmarks behind ``rollover bench``: each returns figures for the JSON of CLI.md.

Speed is measured here, never asserted in tests. Where a figure has a natural
baseline (cantools decode, the UKF) it is measured in the same run, so ratios
hold on a noisy machine.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can

from service.chain.pipeline import RolloverPipeline
from service.chain.replay import Replay
from service.drivelog import read_topic_arrays
from service.drivelog.topics import TOPICS
from service.estimation.estimator import (
    ESTIMATORS,
    Estimator,
    Measurement,
    make_estimator,
)
from service.onboard.runtime import ServiceConfig
from service.vehicle.params import load_vehicle
from sim.can_bench import bench_decode
from sim.offline import simulate_scenario, write_drive
from sim.scenarios import get_scenario
from sim.sensed import simulate
from sim.service_bench import bench_service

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
    """The simulator on ``normal-mix`` (1 h; quick: 5 min), after a 20 s warm-up run.

    ``sim_realtime_factor`` [-] is end to end, what ``rollover sim --out`` does:
    road, manoeuvre, plant, sensors, CAN frames, ``/truth`` and ``/can/tx``
    written to an MCAP drive log in a temporary directory, finished and
    fsynced (``sim_hour_s`` [s]: the same as wall time per simulated hour).
    ``plant_realtime_factor`` [-] is the plant with its road and inputs alone,
    no sinks. ``sim_log_mb_per_hour`` [MB, 10⁶ B] is the size of the drive log
    per simulated hour; ``sim_log_read_truth_msgs_per_s`` [1/s] reads every
    ``/truth`` field of that log back through the bulk path of analysis
    (:func:`service.drivelog.read_topic_arrays`).
    """
    vehicle = load_vehicle()
    scenario = get_scenario("normal-mix")
    duration = 300.0 if quick else 3600.0
    with tempfile.TemporaryDirectory(prefix="rollover-bench-") as tmp:
        out = Path(tmp) / "normal-mix.mcap"
        write_drive(scenario.build(0, 20.0), vehicle, out)  # compile / warm caches
        t0 = time.perf_counter()
        plant = simulate_scenario(scenario.build(0, duration), vehicle, [])
        plant_elapsed = time.perf_counter() - t0  # includes building the road and the manoeuvre
        t0 = time.perf_counter()
        summary = write_drive(scenario.build(0, duration), vehicle, out)
        elapsed = time.perf_counter() - t0
        size_mb = out.stat().st_size / 1e6
        t0 = time.perf_counter()
        truth = read_topic_arrays(out, "/truth", list(TOPICS["/truth"].schema["properties"]))
        read_elapsed = time.perf_counter() - t0
    return {
        "sim_realtime_factor": summary.simulated_s / elapsed,
        "sim_hour_s": elapsed * 3600.0 / summary.simulated_s,
        "plant_realtime_factor": plant.simulated_s / plant_elapsed,
        "sim_log_mb_per_hour": size_mb * 3600.0 / summary.simulated_s,
        "sim_log_read_truth_msgs_per_s": len(truth["log_time_ns"]) / read_elapsed,
    }


def bench_can(quick: bool = False) -> dict[str, float]:
    """The live and batch decoders against plain cantools, same frames, same run."""
    return bench_decode(n_frames=20_000 if quick else 50_000, repeat=3 if quick else 5)


def bench_chain(quick: bool = False) -> dict[str, float]:
    """The service's whole chain for one cycle, frames in → warning decided
    (:class:`service.chain.replay.Replay`: the service's parser, cycle assembler and pipeline,
    fed the frames of a simulated ramp turn, 30 s; quick: 15 s; read into memory first),
    timed from one cycle's result to the next, after a warm-up pass.

    ``chain_cycle_us`` [µs]: the median over the cycles in which the TTR model was not
    propagated (screened far from rollover, aged, or the trend's); ``ttr_model_cycle_us``
    [µs]: the median over those in which it was (the propagation included);
    ``ttr_model_share`` [-]: their fraction of the cycles.
    """
    vehicle = load_vehicle()
    duration = 15.0 if quick else 30.0
    with tempfile.TemporaryDirectory(prefix="rollover-bench-") as tmp:
        path = Path(tmp) / "ramp-turn.log"
        write_drive(get_scenario("ramp-turn").build(0, duration), vehicle, None, candump=path)
        frames = [
            (m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id)
            for m in can.LogReader(path)
        ]
    plain: list[float] = []
    model: list[float] = []
    for warm_up in (True, False):  # the first pass loads the compiled kernels
        replay = Replay(vehicle, "smo", deadline_s=ServiceConfig().deadline_s)
        ttr = replay.pipeline.ttr
        plain, model = [], []
        t0 = time.perf_counter()
        for _ in replay.cycles(frames[: len(frames) // 10] if warm_up else frames):
            elapsed = time.perf_counter() - t0
            (model if ttr.model_ran else plain).append(elapsed * 1e6)
            t0 = time.perf_counter()
    return {
        "chain_cycle_us": statistics.median(plain),
        "ttr_model_cycle_us": statistics.median(model) if model else math.nan,
        "ttr_model_share": len(model) / (len(model) + len(plain)),
    }


def _pass_us(estimator: Estimator, data: list[Measurement]) -> float:
    """The mean cost of one step over one pass of ``data`` from a reset [µs]."""
    estimator.reset()
    t0 = time.perf_counter()
    for m in data:
        estimator.step(m, 0.01)
    return (time.perf_counter() - t0) / len(data) * 1e6


def bench_estimators(quick: bool = False) -> dict[str, float]:
    """observer_step_us, kf_step_us, ukf_step_us, naive_step_us: one 10 ms cycle each on the same
    sensed lane change, same run: the median of interleaved passes (after a warm-up
    pass that compiles), so that a busy spell hits every estimator alike (kf_step_us,
    the road-state Kalman filter, with its wheelbase preview: the speeds are the
    drive's); decision_us and pipeline_us: the TTR and warning stage
    and the whole chain behind the SMO (also after a warm-up pass)."""
    vehicle = load_vehicle()
    data = simulate("lane-change", 1, 10.0 if quick else 20.0, vehicle=vehicle).measurements
    repeat = 3 if quick else 5
    estimators = {name: make_estimator(name, vehicle) for name in ESTIMATORS}
    for est in estimators.values():
        _pass_us(est, data[:50])  # warm-up: compiles
    passes: dict[str, list[float]] = {name: [] for name in estimators}
    for _ in range(repeat):  # interleaved, so that a busy spell hits every estimator
        for name, est in estimators.items():
            passes[name].append(_pass_us(est, data))
    out = {
        f"{'observer' if name == 'smo' else name}_step_us": statistics.median(runs)
        for name, runs in passes.items()
    }
    for warm_up in (True, False):  # the first pass loads the compiled kernels
        pipe = RolloverPipeline(vehicle, "smo")
        for m in data[:50] if warm_up else data:
            pipe.step(m, 0.01)
    cost = pipe.cost_us()
    out["decision_us"] = cost["decision"]
    out["pipeline_us"] = sum(cost.values())
    out["ukf_vs_observer"] = out["ukf_step_us"] / out["observer_step_us"]
    return out


_ANALYZE_CHILD = """
import json, sys, time
from pathlib import Path
from service.analysis.drive import analyze_drive
from service.vehicle.params import load_vehicle
v = load_vehicle()
compiled = sys.argv[4] == "1"
analyze_drive(Path(sys.argv[2]), vehicle=v, compiled=compiled)  # compile / warm caches
t0 = time.perf_counter()
a = analyze_drive(Path(sys.argv[1]), vehicle=v, keep_series=sys.argv[3] == "1", compiled=compiled)
elapsed = time.perf_counter() - t0
with open("/proc/self/status") as f:  # VmHWM: ru_maxrss keeps the forking parent's peak
    rss = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024
print(json.dumps({"elapsed_s": elapsed, "rss_mb": rss, "summary": a.summary}))
"""


def _analyze_child(
    path: Path, warm: Path, keep_series: bool, compiled: bool = True
) -> dict[str, Any]:
    """One ``analyze_drive`` in a fresh process (after one on ``warm``, which loads or
    compiles the kernels): wall time [s], peak RSS [MB], summary."""
    flags = ["1" if keep_series else "0", "1" if compiled else "0"]
    out = subprocess.run(
        [sys.executable, "-c", _ANALYZE_CHILD, str(path), str(warm), *flags],
        capture_output=True,
        text=True,
        timeout=3600,
        check=True,
    )
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def _bench_drive(duration: float) -> tuple[Path, Path]:
    """normal-mix of ``duration`` [s] as MCAP + candump, simulated once and cached in
    ``$ROLLOVER_BENCH_CACHE`` (default: a directory under the system temp dir)."""
    cache = Path(
        os.environ.get("ROLLOVER_BENCH_CACHE", Path(tempfile.gettempdir()) / "rollover-bench")
    )
    cache.mkdir(parents=True, exist_ok=True)
    mcap, dump = (
        cache / f"normal-mix-{duration:.0f}s.mcap",
        cache / f"normal-mix-{duration:.0f}s.log",
    )
    if not (mcap.exists() and dump.exists()):
        log.info(
            "bench: simulating normal-mix, %.0f s, for analyze (cached in %s)", duration, cache
        )
        write_drive(
            get_scenario("normal-mix").build(0, duration), load_vehicle(), mcap, candump=dump
        )
    return mcap, dump


def _frames_per_s(frames: Iterable[Any]) -> float:
    t0 = time.perf_counter()
    n = sum(1 for _ in frames)
    return n / (time.perf_counter() - t0)


def bench_analyze(quick: bool = False) -> dict[str, float]:
    """``rollover analyze`` on ``normal-mix`` (1 h; quick: 5 min), each run in a fresh process.

    ``analyze_realtime_factor`` [-]: drive seconds per wall second from the MCAP log
    (its raw-frame channel), summary only; ``analyze_peak_rss_mb`` [MB]: that
    process's peak RSS; ``analyze_series_peak_rss_mb``: the same keeping the
    per-cycle series (what ``--report`` needs); ``analyze_candump_realtime_factor``:
    from the candump log (the fast reader). Reading alone, frames/s:
    ``read_raw_fps`` (MCAP raw channel), ``read_json_fps`` (MCAP ``/can/tx``, one
    JSON message a frame), ``read_candump_fps`` (the fast reader) and
    ``read_python_can_fps`` (python-can's ``LogReader``, the baseline, same file,
    same run). The chain per 10 ms cycle [µs]: ``analyze_parse_us`` (frames →
    cycles) and ``analyze_pipeline_us`` (SMO, TTR, warning) of the compiled chain.
    Against the Python chain (the service's own objects, ``compiled=False``, the
    reference the compiled one is tested equal to), on the 5-minute drive in the same
    run: ``analyze_python_realtime_factor`` and ``analyze_compiled_vs_python``. Fleet:
    ``fleet_speedup`` [-], the throughput of ``fleet_workers`` processes over one
    process's, on as many copies of a 5-minute drive as workers × 2.
    """
    from service.analysis.fleet import analyze_many, default_workers
    from service.analysis.readers import FrameSource
    from service.drivelog import DriveLogReader

    duration = 300.0 if quick else 3600.0
    mcap, dump = _bench_drive(duration)
    warm, warm_dump = _bench_drive(20.0)
    run = _analyze_child(mcap, warm, keep_series=False)
    series = _analyze_child(mcap, warm, keep_series=True)
    from_dump = _analyze_child(dump, warm_dump, keep_series=False)
    summary = run["summary"]
    out: dict[str, float] = {
        "analyze_realtime_factor": summary["duration_s"] / run["elapsed_s"],
        "analyze_peak_rss_mb": run["rss_mb"],
        "analyze_series_peak_rss_mb": series["rss_mb"],
        "analyze_candump_realtime_factor": summary["duration_s"] / from_dump["elapsed_s"],
        "analyze_drive_s": summary["duration_s"],
    }
    cost = summary["chain_us_per_cycle"]
    out.update({f"analyze_{stage}_us": us for stage, us in cost.items()})
    with DriveLogReader(mcap) as r:
        out["read_raw_fps"] = _frames_per_s(f for b in r.frame_blocks("/can/tx_raw") for f in b.t)
        out["read_json_fps"] = _frames_per_s(f for b in r.frame_blocks("/can/tx") for f in b.t)
    out["read_candump_fps"] = _frames_per_s(FrameSource(dump).frames())
    out["read_python_can_fps"] = _frames_per_s(can.LogReader(dump))
    five, _ = _bench_drive(300.0)
    fast = _analyze_child(five, warm, keep_series=False)
    slow = _analyze_child(five, warm, keep_series=False, compiled=False)
    out["analyze_python_realtime_factor"] = slow["summary"]["duration_s"] / slow["elapsed_s"]
    out["analyze_compiled_vs_python"] = slow["elapsed_s"] / fast["elapsed_s"]
    workers = default_workers()
    with tempfile.TemporaryDirectory(prefix="rollover-fleet-") as tmp:
        short = five
        copies = [Path(tmp) / f"d{k}.mcap" for k in range(2 * workers)]
        for c in copies:
            shutil.copy(short, c)
        vehicle = load_vehicle()
        t0 = time.perf_counter()
        analyze_many(copies[:2], vehicle=vehicle, workers=1)
        one = 2 / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        analyze_many(copies, vehicle=vehicle, workers=workers)
        many = len(copies) / (time.perf_counter() - t0)
    out["fleet_workers"] = float(workers)
    out["fleet_speedup"] = many / one
    return out


def run_all(quick: bool = False) -> dict[str, Any]:
    """Every benchmark, in one dict."""
    out: dict[str, Any] = {"machine": machine()}
    benches = (bench_estimators, bench_chain, bench_can, bench_sim, bench_service, bench_analyze)
    for bench in benches:
        log.info("bench: %s", bench.__name__)
        out.update(bench(quick))
    return out
