"""Offline simulation: run a scenario as fast as possible and write its drive log.

The plant runs chunk by chunk. Every sample the sensors see (100 Hz) becomes a
``/truth`` message; the sensor models (:mod:`sim.sensors`, seeded with the
run's seed, quantised to the DBC's resolutions) sample the chunk and
:mod:`sim.frames` encodes what they send into CAN frames, which go to
``/can/tx`` (log time = send time, interleaved with ``/truth`` in time order)
and/or to a candump ``-L`` log. The run's scenario, seed, sensor figures and
events go to MCAP metadata.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from can.io import CanutilsLogWriter

from service.can import CanDatabase, load_database
from service.drivelog import DriveLogWriter, encode_json
from service.drivelog.topics import encode_columns, encode_frame_block, frame_to_record
from service.errors import LogError
from service.vehicle.model import ltr
from service.vehicle.params import Vehicle
from sim.frames import SensorFrameEncoder, to_can_message
from sim.plant import Plant, PlantChunk, RunLog
from sim.scenarios import ScenarioRun
from sim.sensors import SensorModel, SensorSpec, dbc_resolution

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
    candump: str | None = None
    frames: int = 0
    """CAN frames written (each once, whether to ``/can/tx``, the candump log or both)."""
    frames_by_message: dict[str, int] = field(default_factory=dict)
    saturated: dict[str, int] = field(default_factory=dict)
    """"Message.Signal" → sensor values sent saturated at the signal's range limit."""

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second [-]."""
        return self.simulated_s / self.elapsed_s if self.elapsed_s > 0 else math.inf

    def to_json(self) -> dict[str, Any]:
        """The ``sim --json`` object."""
        return {
            "scenario": self.scenario,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "simulated_s": self.simulated_s,
            "elapsed_s": self.elapsed_s,
            "realtime_factor": self.realtime_factor,
            "rolled_over": self.rolled_over,
            "max_abs_ltr": self.max_abs_ltr,
            "events": self.events,
            "out": self.out,
            "candump": self.candump,
            "frames": self.frames,
            "frames_by_message": self.frames_by_message,
            "saturated": self.saturated,
        }


BLOCK_S = 1.0
"""Simulated time [s] that one binary block (raw frames, truth columns) and one chunk of
the simulator's drive logs span at most: what one damaged chunk can cost."""


BLOCK_NS = round(BLOCK_S * 1e9)


def time_slices(times_ns: np.ndarray) -> list[slice]:
    """Consecutive index ranges of the log times ``times_ns`` [ns], each within one
    window ``[k·BLOCK_S, (k + 1)·BLOCK_S)``: the same windows as the drive log's chunks
    (``DriveLogWriter(chunk_window_s=BLOCK_S)``), so a chunk holds one window's data."""
    if not times_ns.size:
        return []
    window = times_ns // BLOCK_NS
    edges = [0, *(np.flatnonzero(np.diff(window)) + 1).tolist(), times_ns.size]
    return [slice(a, b) for a, b in itertools.pairwise(edges)]


def truth_columns(c: PlantChunk) -> tuple[list[int], list[bytes]]:
    """(log times [ns] of their first samples, ``/truth_raw`` messages): the chunk's truth
    as column blocks of :data:`BLOCK_S` each (:func:`service.drivelog.topics.encode_columns`),
    the same numbers as its ``/truth`` messages, with their log times."""
    axles, veh = ltr(c.fn)
    times = _times_ns(c.t)
    columns = {
        "log_time_ns": times,
        "t": c.t,
        "q": c.q,
        "qd": c.qd,
        "fn": c.fn,
        "ltr_axles": axles,
        "ltr_vehicle": veh,
        "u": c.u,
        "ay": c.ay,
        "speed": c.speed,
        "lifted": c.lifted,
    }
    parts = time_slices(times)
    return (
        [int(times[part.start]) for part in parts],
        [encode_columns({k: v[part] for k, v in columns.items()}) for part in parts],
    )


def truth_messages(c: PlantChunk) -> Iterator[tuple[int, dict[str, Any]]]:
    """(log time [ns], ``/truth`` message) for every sample of a chunk (CLI.md fields).

    Vector fields are NumPy rows (views into the chunk's arrays), which the
    drive log writes as JSON arrays; an undefined LTR (an axle group without
    load) is NaN here and ``null`` in the log. Rows rather than lists: a chunk
    turned into lists is thousands of containers that outlive a garbage
    collection and then make full collections frequent.
    """
    axles, veh = ltr(c.fn)
    cols = zip(
        _times_ns(c.t).tolist(),
        c.t.tolist(),
        c.q,
        c.qd,
        c.fn,
        axles,
        veh.tolist(),
        c.u,
        c.ay.tolist(),
        c.speed.tolist(),
        c.lifted,
        strict=True,
    )
    for t_ns, t, q, qd, fn, la, lv, u, ay, v, lifted in cols:
        yield (
            t_ns,
            {
                "t": t,
                "q": q,
                "qd": qd,
                "fn": fn,
                "ltr_axles": la,
                "ltr_vehicle": lv,
                "u": u,
                "ay": ay,
                "speed": v,
                "lifted": lifted,
            },
        )


def _times_ns(t_s: np.ndarray) -> np.ndarray:
    """Times [s] as integer nanoseconds, ``round(t * 1e9)`` element by element (int64)."""
    return np.rint(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


ChunkSink = Callable[[PlantChunk], None]


def simulate_scenario(
    run: ScenarioRun,
    nominal: Vehicle,
    sinks: list[ChunkSink],
    *,
    chunk_s: float = 10.0,
) -> SimSummary:
    """Run ``run`` on the plant (its true vehicle) and hand every chunk to each sink."""
    actual = run.actual_vehicle(nominal)
    plant = Plant(actual)
    run_log = RunLog()
    max_ltr = 0.0
    t0 = time.perf_counter()
    for chunk in plant.run(run.inputs(nominal), run.duration_s, chunk_s=chunk_s, log_out=run_log):
        axles, _ = ltr(chunk.fn)
        if axles.size:
            max_ltr = max(max_ltr, float(np.nanmax(np.abs(axles), initial=0.0)))
        for sink in sinks:
            sink(chunk)
    elapsed = time.perf_counter() - t0
    events = [{"t": e.t, "kind": e.kind, "wheel": e.wheel} for e in run_log.events]
    return SimSummary(
        run.name,
        run.seed,
        run.duration_s,
        run_log.end_t + plant.sample_dt,
        elapsed,
        run_log.rolled_over,
        max_ltr,
        events,
    )


CANDUMP_CHANNEL = "vcan0"
"""Interface name written into candump logs."""


class DriveRecorder:
    """A chunk sink that senses each chunk and records truth and frames.

    sensors: the seeded sensor models; frames: their encoder (E2E counters);
    drive_log: where ``/truth``, ``/can/tx`` and its compact twin ``/can/tx_raw``
    (one block of frames per chunk) go (or None); candump: a
    candump ``-L`` writer for the same frames (or None).

    ``/can/tx`` messages are interleaved with ``/truth`` by log time [ns]: a
    frame is held back until no later chunk can hold a truth sample before it
    (the latency may carry frames past the chunk end); call :meth:`close`
    after the last chunk. At equal log times truth comes first (the sample is
    taken before its frame is sent).
    """

    def __init__(
        self,
        sensors: SensorModel,
        frames: SensorFrameEncoder,
        drive_log: DriveLogWriter | None,
        candump: CanutilsLogWriter | None,
    ) -> None:
        self.sensors = sensors
        self.frames = frames
        self.drive_log = drive_log
        self.candump = candump
        self.count = 0
        """Frames recorded [-]."""
        self._pending_ns = np.empty(0, dtype=np.int64)
        """Log times [ns] of the ``/can/tx`` messages held back to a later chunk."""
        self._pending_data: list[bytes] = []
        """Those messages, JSON-encoded."""

    def __call__(self, chunk: PlantChunk) -> None:
        """Sense one chunk, encode its frames and record everything up to the chunk's end."""
        batch = self.frames.encode_batch(self.sensors.sample(chunk))
        self.count += len(batch)
        if self.candump is not None:
            for f in batch.frames():
                self.candump.on_message_received(to_can_message(f, CANDUMP_CHANNEL))
        if self.drive_log is None:
            return
        frame_ns = _times_ns(batch.timestamps_s)
        parts = time_slices(frame_ns)  # the compact twin of /can/tx that analyze
        self.drive_log.write_encoded(  # reads, one block a BLOCK_S
            "/can/tx_raw",
            [int(frame_ns[part.start]) for part in parts],
            [
                encode_frame_block(
                    batch.timestamps_s[part],
                    batch.arbitration_ids[part],
                    [True] * (part.stop - part.start),
                    [False] * (part.stop - part.start),
                    batch.data[part],
                )
                for part in parts
            ],
        )
        frame_data = [  # encoded at once: only bytes stay alive until written
            encode_json(frame_to_record(t, can_id, True, False, data))
            for t, can_id, data in zip(
                batch.timestamps_s.tolist(), batch.arbitration_ids.tolist(), batch.data, strict=True
            )
        ]
        pending_ns = np.concatenate([self._pending_ns, frame_ns])
        pending_data = self._pending_data + frame_data
        by_time = np.argsort(pending_ns, kind="stable")  # keeps the order of equal times
        truth_ns = _times_ns(chunk.t)
        truth_data = [encode_json(msg) for _, msg in truth_messages(chunk)]
        if truth_ns.size:
            self.drive_log.write_encoded("/truth_raw", *truth_columns(chunk))
        horizon_ns = truth_ns[-1] if truth_ns.size else -1
        k = int(np.searchsorted(pending_ns[by_time], horizon_ns, side="right"))
        due, later = by_time[:k], by_time[k:]
        # truth first: the stable sort puts a sample before the frames of its own time
        keys = np.concatenate([truth_ns, pending_ns[due]])
        data = truth_data + [pending_data[i] for i in due.tolist()]
        order = np.argsort(keys, kind="stable")
        topics = np.where(order < truth_ns.size, "/truth", "/can/tx").tolist()
        self.drive_log.write_encoded(
            topics, keys[order].tolist(), [data[i] for i in order.tolist()]
        )
        self._pending_ns = pending_ns[later]
        self._pending_data = [pending_data[i] for i in later.tolist()]

    def close(self) -> None:
        """Write the frames still held back (those after the last truth sample)."""
        if self.drive_log is not None:
            order = np.argsort(self._pending_ns, kind="stable").tolist()
            self.drive_log.write_encoded(
                "/can/tx",
                self._pending_ns[order].tolist(),
                [self._pending_data[i] for i in order],
            )
        self._pending_ns = np.empty(0, dtype=np.int64)
        self._pending_data = []


def make_parent(path: Path) -> None:
    """Create the folder of an output file; :class:`LogError` naming the file when it
    cannot be (a file where a folder is expected, no permission, a full disk)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{path}: cannot create its folder ({exc.strerror})") from exc


def write_run_metadata(
    writer: DriveLogWriter, run: ScenarioRun, nominal: Vehicle, spec: SensorSpec, db: CanDatabase
) -> None:
    """The ``scenario`` and ``sensors`` metadata records of a simulated drive."""
    writer.write_metadata(
        "scenario",
        {
            "name": run.name,
            "seed": str(run.seed),
            "duration_s": str(run.duration_s),
            "payload_kg": str(run.payload_kg),
            "vehicle": nominal.name,
        },
    )
    writer.write_metadata(
        "sensors",
        {"dbc": db.path.name, **{k: repr(v) for k, v in dataclasses.asdict(spec).items()}},
    )


def write_drive(
    run: ScenarioRun,
    nominal: Vehicle,
    out: Path | None = None,
    *,
    candump: Path | None = None,
    sensors: SensorSpec | None = None,
    database: CanDatabase | None = None,
) -> SimSummary:
    """Simulate ``run`` and write its drive log and/or its frames as a candump log.

    out: the MCAP drive log (``/truth`` and ``/can/tx``), or None; candump: the
    candump ``-L`` log of the same frames, or None (at least one is needed);
    sensors: the sensor figures (default: :class:`SensorSpec`'s,
    :meth:`SensorSpec.noiseless` for perfect sensors); database: the DBC
    (default: the packaged one). The sensor models are seeded with the run's
    seed. Raises :class:`LogError` when a file cannot be created.
    """
    if out is None and candump is None:
        raise LogError("write_drive needs an MCAP file (out) or a candump log (candump)")
    db = database if database is not None else load_database()
    spec = sensors if sensors is not None else SensorSpec()
    actual = run.actual_vehicle(nominal)
    model = SensorModel(nominal, actual, run.manoeuvre, spec, dbc_resolution(db), run.seed)
    frames = SensorFrameEncoder(db)
    with contextlib.ExitStack() as stack:
        writer: DriveLogWriter | None = None
        if out is not None:
            make_parent(out)
            writer = stack.enter_context(
                DriveLogWriter(out, binary_chunks=True, chunk_window_s=BLOCK_S)
            )
            write_run_metadata(writer, run, nominal, spec, db)
        dump: CanutilsLogWriter | None = None
        if candump is not None:
            make_parent(candump)
            try:
                dump = stack.enter_context(CanutilsLogWriter(candump, channel=CANDUMP_CHANNEL))
            except OSError as exc:
                raise LogError(f"{candump}: cannot create candump log: {exc.strerror}") from exc
        recorder = DriveRecorder(model, frames, writer, dump)
        summary = simulate_scenario(run, nominal, [recorder])
        recorder.close()
        if writer is not None:
            writer.write_metadata(
                "events",
                {
                    str(k): f"{e['t']:.3f} {e['kind']} {e['wheel']}"
                    for k, e in enumerate(summary.events)
                },
            )
    summary.out = str(out) if out is not None else None
    summary.candump = str(candump) if candump is not None else None
    summary.frames = recorder.count
    summary.frames_by_message = dict(frames.frames_sent)
    summary.saturated = {f"{m}.{s}": n for (m, s), n in frames.saturated.items()}
    targets = " + ".join(str(p) for p in (out, candump) if p is not None)
    log.info(
        "%s: %.1f s simulated in %.2f s (%.0fx real time), %d frames -> %s",
        run.name,
        summary.simulated_s,
        summary.elapsed_s,
        summary.realtime_factor,
        summary.frames,
        targets,
    )
    return summary
