"""Decode throughput of the live and batch paths against plain cantools.

:func:`bench_decode` builds one realistic recording of the service's inputs
(the five input messages of CAN.md at their contract rates, values of a
lane change at 80 km/h, E2E counters running), then decodes the very same
frames three ways and reports frames per second:

* ``decode_frames_per_s``: :meth:`FrameParser.update` per frame, with the
  J1939 lookup, DLC, E2E CRC and counter, and health checks included;
* ``batch_decode_frames_per_s``: :meth:`BatchDecoder.decode_frames` over the
  recording as arrays (split by message, E2E checked, all signals);
* ``cantools_decode_frames_per_s``: cantools ``Message.decode`` alone, the
  message already looked up (no checks at all).
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable

import numpy as np

from service.can import CanDatabase, FrameEncoder, FrameParser, load_database
from sim.can_batch import BatchDecoder

INPUT_NODE = "RolloverSvc"


def sample_values(name: str, t: float) -> dict[str, float]:
    """Plausible input signal values [DBC units] at time ``t`` [s] of a lane change."""
    w = 2 * math.pi * 0.4  # steering frequency [rad/s]
    roll = 2.5 * math.sin(w * t)  # [deg]
    if name == "SuspensionLevelTractor":
        q = 25.0 * math.sin(w * t)
        return {
            "LevelFrontLeft": -q + 1.0,
            "LevelFrontRight": q - 0.5,
            "LevelRearLeft": -1.2 * q,
            "LevelRearRight": 1.2 * q + 0.3,
        }
    if name == "SuspensionLevelTrailer":
        q = 30.0 * math.sin(w * t - 0.3)
        return {"LevelTrailerLeft": -q, "LevelTrailerRight": q}
    if name == "BodyMotion":
        return {
            "RollAngle": roll,
            "RollRate": 2.5 * w * math.cos(w * t),
            "Heave": 4.0 * math.sin(7.0 * t),
            "VerticalAccel": 0.8 * math.sin(9.0 * t),
        }
    if name == "CCVS1":
        return {"WheelBasedVehicleSpeed": 80.0 + 0.5 * math.sin(0.2 * t)}
    if name == "VDC2":
        return {
            "SteerWheelAngle": 1.2 * math.sin(w * t),
            "SteerWheelTurnCounter": 0,
            "SteerWheelAngleSensorType": 1,
            "YawRate": 0.15 * math.sin(w * t - 0.2),
            "LateralAcceleration": 3.0 * math.sin(w * t - 0.25),
            "LongitudinalAcceleration": -0.3,
        }
    raise KeyError(f"no sample values for message {name!r}")


def make_recording(
    database: CanDatabase, n_frames: int, *, names: tuple[str, ...] | None = None
) -> list[tuple[float, int, bytes]]:
    """``n_frames`` input frames ``(t [s], id, data)`` at the contract rates, in time order."""
    names = names or database.received_by(INPUT_NODE)
    encoder = FrameEncoder(database)
    layouts = [database.message(n) for n in names]
    periods = [m.cycle_time_s or 0.1 for m in layouts]
    rate = sum(1.0 / p for p in periods)
    duration = n_frames / rate
    events = []
    for i, period in enumerate(periods):
        k = np.arange(math.ceil(duration / period) + 1)
        phase = 1e-4 * (i + 1)  # distinct, deterministic offsets in each cycle
        events.extend((float(t), i) for t in k * period + phase)
    events.sort()
    frames = []
    for t, i in events[:n_frames]:
        name = layouts[i].name
        can_id, data = encoder.encode_frame(name, sample_values(name, t))
        frames.append((t, can_id, data))
    return frames


def _best_rates(n: int, runs: dict[str, Callable[[], object]], repeat: int) -> dict[str, float]:
    """Frames per second of each run, best of ``repeat`` interleaved rounds.

    Interleaving the contenders round by round keeps a noisy neighbour on a
    shared machine from favouring one of them; the garbage collector is off
    while a run is timed.
    """
    best = dict.fromkeys(runs, math.inf)
    for _ in range(repeat):
        for key, run in runs.items():
            gc.collect()
            gc.disable()
            try:
                t0 = time.perf_counter()
                run()
                elapsed = time.perf_counter() - t0
            finally:
                gc.enable()
            best[key] = min(best[key], elapsed)
    return {key: n / t for key, t in best.items()}


def bench_decode(n_frames: int = 20_000, *, repeat: int = 5) -> dict[str, float]:
    """Frames per second of the live path, the batch path and cantools, same frames.

    Returns ``decode_frames_per_s``, ``batch_decode_frames_per_s``,
    ``cantools_decode_frames_per_s``, the two ratios against cantools and
    ``n_frames``. Best of ``repeat`` runs each.
    """
    database = load_database()
    frames = make_recording(database, n_frames)
    n = len(frames)
    names = database.received_by(INPUT_NODE)
    parser = FrameParser(database, names)

    def live() -> None:
        parser.reset()
        update = parser.update
        for t, can_id, data in frames:
            update(t, can_id, data)

    ts = np.array([f[0] for f in frames], dtype=np.float64)
    ids = np.array([f[1] for f in frames], dtype=np.uint32)
    payloads = np.frombuffer(b"".join(f[2] for f in frames), dtype=np.uint8).reshape(n, 8)
    batch = BatchDecoder(database)

    def batched() -> None:
        batch.decode_frames(ts, ids, payloads, messages=names)

    by_id = {m.frame_id: m for m in database.dbc.messages}
    pairs = [(by_id[can_id], data) for _, can_id, data in frames]

    def cantools_decode() -> None:
        for message, data in pairs:
            message.decode(data)

    rates = _best_rates(n, {"live": live, "batch": batched, "cantools": cantools_decode}, repeat)
    live_rate, batch_rate, cantools_rate = rates["live"], rates["batch"], rates["cantools"]
    if parser.stats.decoded != n:
        raise RuntimeError(f"bench: live path decoded {parser.stats.decoded} of {n} frames")
    return {
        "n_frames": float(n),
        "decode_frames_per_s": live_rate,
        "batch_decode_frames_per_s": batch_rate,
        "cantools_decode_frames_per_s": cantools_rate,
        "decode_vs_cantools": live_rate / cantools_rate,
        "batch_vs_cantools": batch_rate / cantools_rate,
    }
