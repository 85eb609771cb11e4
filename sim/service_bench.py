"""``rollover bench``'s service figures: the real service over python-can's virtual bus.

Traffic: the sensor frames of a simulated lane change (10 ms cycles, E2E running),
replayed at real time on absolute deadlines by a sender thread, each 10 ms slot
filled up with foreign frames (IDs outside the service's filters) to a total rate.
The service runs its own loop in a second thread (:meth:`RolloverService.poll`).

* ``max_sustained_fps``: the highest total rate of the ladder at which, over the
  run, the service closed every sensor cycle complete (no cycle lost to a deadline),
  no frame was left unread in its receive queue at the end (the virtual bus has an
  unbounded queue, so "dropped" here is the backlog the service could not clear),
  and the sender kept its schedule. python-can's virtual bus filters in software
  in the receiver (SocketCAN filters in the kernel), and both threads share one
  interpreter lock, so this is a lower bound for SocketCAN.
* ``latency_ms_p50``/``p99``: the cycle's last input frame (its virtual-bus send
  stamp) to the ``RolloverWarning`` of that cycle sent, at the nominal input load.
* ``processing_ms_p50``/``p99``: the service's own share of that: the trigger frame
  taken from the bus → the warning frame handed to it (``perf_counter``); the rest is
  the virtual bus and the other thread holding the interpreter lock.
* ``latency_ms_p99_contended``: ``latency_ms_p99`` with a CPU-bound process on every
  core (a gateway also runs telematics), the bench process at the unit's ``Nice=``;
  ``latency_ms_p99_contended_normal`` and ``_fifo``: the same at nice 0 and under
  SCHED_FIFO (:mod:`service.onboard.scheduling` says why the unit does not use it); None where
  the policy was refused; ``contended_scheduling``: what each run's loop ran under. The
  sender shares the process (and the interpreter lock) with the service here, which a
  truck's kernel socket does not: an upper bound.
* ``service_rss_mb``: the peak resident memory (VmHWM) of a separate process that
  runs the service for a few seconds on replayed frames (imports, compiled kernels,
  drive log writer included; no simulator loaded).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import can

from service.onboard.scheduling import POLICIES, apply
from service.onboard.warmup import warm_up
from service.vehicle.params import load_vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario
from sim.service_load import run_load, slots

log = logging.getLogger(__name__)

LADDER_FPS = (2_000, 4_000, 8_000, 12_000, 16_000)
"""Total frame rates tried for max_sustained_fps [frames/s]."""


def _frames(seconds: float) -> list[tuple[float, int, bytes]]:
    """(t, id, data) of the simulated sensor frames of a lane change."""
    with tempfile.TemporaryDirectory(prefix="rollover-bench-") as tmp:
        path = Path(tmp) / "traffic.log"
        write_drive(
            get_scenario("lane-change").build(0, seconds), load_vehicle(), None, candump=path
        )
        return [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(path)]


def bench_service(quick: bool = False) -> dict[str, Any]:
    """max_sustained_fps, dropped, latency_ms_p50/p99, service_rss_mb (module docstring)."""
    seconds = 2.0 if quick else 5.0
    frames = _frames(seconds)
    ladder_slots = slots(frames)
    warm_up()  # the kernels loaded before the bus, as ``rollover run`` does
    nominal = run_load(ladder_slots, 0, None)
    best = 0.0
    dropped = 0
    runs = []
    for fps in LADDER_FPS:
        r = run_load(ladder_slots, fps, None)
        runs.append(r)
        ok = r["backlog"] == 0 and r["incomplete"] == 0 and r["late_slots"] == 0
        log.info("bench service: %s", r)
        if not ok:
            break
        best, dropped = float(fps), r["dropped"] + r["backlog"]
    with tempfile.TemporaryDirectory(prefix="rollover-bench-") as tmp:
        dump = Path(tmp) / "rss.log"
        with can.CanutilsLogWriter(dump, channel="vcan0") as w:
            for t, can_id, data in frames:
                w.on_message_received(
                    can.Message(timestamp=t, arbitration_id=can_id, data=data, is_extended_id=True)
                )
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                f"from sim.service_load import rss_probe; rss_probe({str(dump)!r})",
            ],
            capture_output=True,
            text=True,
            check=True,
            timeout=300,
        )
    rss = json.loads(out.stdout.strip().splitlines()[-1])["service_rss_mb"]
    contended = {policy: _contended(ladder_slots, policy) for policy in POLICIES}
    return {
        "max_sustained_fps": best,
        "dropped": dropped,
        "latency_ms_p50": nominal["p50"],
        "latency_ms_p99": nominal["p99"],
        "processing_ms_p50": nominal["own_p50"],
        "processing_ms_p99": nominal["own_p99"],
        "latency_ms_p99_at_max_fps": next((r["p99"] for r in runs if r["fps"] == best), None),
        "service_rss_mb": rss,
        "latency_ms_p99_contended": contended["nice"][0],
        "latency_ms_p99_contended_normal": contended["normal"][0],
        "latency_ms_p99_contended_fifo": contended["fifo"][0],
        "contended_scheduling": "; ".join(f"{k}: {v[1]}" for k, v in contended.items()),
    }


def _contended(
    ladder_slots: list[list[tuple[int, bytes]]], policy: str
) -> tuple[float | None, str]:
    """latency_ms_p99 at the nominal load with a CPU-bound process on every core this
    process may use, the bench process under ``policy`` (:func:`service.onboard.scheduling.apply`
    before the service's thread starts: it and the sender inherit it, as every thread
    of the unit's process gets the unit's setting). Returns the p99 [ms] (None when the
    policy was refused) and what the loop ran under, with the cycles it lost."""
    hogs = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(len(os.sched_getaffinity(0)))
    ]
    try:
        refused = apply(policy)
        if refused is not None:
            return None, refused
        r = run_load(ladder_slots, 0, None)
    finally:
        apply("normal")
        for hog in hogs:
            hog.kill()
            hog.wait()
    lost = r["incomplete"] + r["backlog"] + r["late_slots"]
    return r["p99"], r["policy"] + (f" ({lost} cycles incomplete, late or left)" if lost else "")
