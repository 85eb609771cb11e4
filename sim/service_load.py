"""The service under load on python-can's virtual bus (``rollover bench``'s service figures).

Imports nothing of the simulator, so that :func:`rss_probe` measures the memory of
the service alone (it runs in a child process). See :mod:`sim.service_bench`.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from service.onboard.recorder import Recorder
from service.onboard.runtime import RolloverService
from service.onboard.scheduling import policy_name
from service.vehicle.params import load_vehicle

FOREIGN_ID = 0x18FEEE00
"""A foreign J1939 frame (engine temperature, PGN 65262) the service filters out."""


def slots(frames: list[tuple[float, int, bytes]]) -> list[list[tuple[int, bytes]]]:
    """The frames grouped by 10 ms slot from the first."""
    t0 = frames[0][0]
    slots: list[list[tuple[int, bytes]]] = []
    for t, can_id, data in frames:
        k = int((t - t0) / 0.01 + 1e-6)
        while len(slots) <= k:
            slots.append([])
        slots[k].append((can_id, data))
    return slots


def run_load(slots: list[list[tuple[int, bytes]]], total_fps: float, record: Path | None) -> dict:
    """One run of the service under ``total_fps`` [frames/s]; its figures (``policy``:
    the scheduling the service's loop thread ran under, inherited from the caller)."""
    from service.onboard.runtime import open_link

    channel = f"bench-{os.getpid()}-{total_fps}-{time.monotonic_ns()}"
    link = open_link("virtual", channel, None)
    recorder = Recorder(record) if record is not None else None
    service = RolloverService(link, load_vehicle(), recorder=recorder)
    sender = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    got: list[str] = []

    def loop() -> None:
        got.append(policy_name())
        service.run(stop)

    thread = threading.Thread(target=loop, name="service")
    thread.start()
    time.sleep(0.4)  # address claim
    foreign = can.Message(arbitration_id=FOREIGN_ID, data=bytes(8), is_extended_id=True)
    late = 0
    t0 = time.monotonic()
    for k, slot in enumerate(slots):
        deadline = t0 + 0.01 * k
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.01:
            late += 1
        for can_id, data in slot:
            sender.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=True))
        for _ in range(max(0, round(total_fps * 0.01) - len(slot))):
            sender.send(foreign)
    time.sleep(0.05)
    backlog = link.bus.queue.qsize() if link.bus is not None else 0  # type: ignore[attr-defined]
    stop.set()
    thread.join()
    link.close()
    sender.shutdown()
    if recorder is not None:
        recorder.close()
    s = service.summary()
    cycles = service.stats.closed_by
    return {
        "fps": total_fps,
        "backlog": backlog,
        "late_slots": late,
        "complete": cycles.get("complete", 0),
        "incomplete": sum(v for k, v in cycles.items() if k != "complete"),
        "slots": len(slots),
        "p50": s["latency_ms_p50"],
        "p99": s["latency_ms_p99"],
        "own_p50": s["processing_ms_p50"],
        "own_p99": s["processing_ms_p99"],
        "dropped": s["dropped"],
        "policy": got[0] if got else "",
    }


def rss_probe(path: str) -> None:
    """(Child process) run the service on the candump frames in ``path`` for their
    length and print {"service_rss_mb": peak RSS} as JSON."""
    frames = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(path)]
    with tempfile.TemporaryDirectory(prefix="rollover-bench-") as tmp:
        run_load(slots(frames), 0, Path(tmp) / "rss.mcap")
    with open("/proc/self/status", encoding="ascii") as f:
        peak = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    sys.stdout.write(json.dumps({"service_rss_mb": peak / 1024}) + "\n")
