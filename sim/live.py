"""Live simulation: the sensor frames of a scenario sent onto a CAN bus in real time.

:class:`LiveSimulator` is the simulator as its own ECU on a python-can bus
(``rollover sim --live``, or a thread of ``rollover demo`` on a ``virtual``
bus). It works in two phases:

1. **Simulate first, fast.** The plant is open-loop (the service's warnings
   do not feed back into the drive), so the whole scenario is simulated
   before the first frame is sent, chunk by chunk exactly as
   :func:`sim.offline.write_drive` does it (same chunks, same seeded sensor
   models, the same :class:`~sim.frames.SensorFrameEncoder` with its E2E
   counters): the frames are bit-identical to the offline ``rollover sim``
   frames of the same scenario and seed, in the same order. Each chunk's
   ``/truth`` goes to the drive log at once; its frames are kept as a compact
   tape (send time float64, identifier uint32, payload bytes, offset int32:
   24 B a frame). An hour of ``normal-mix`` is about 1.5 million frames, so
   about 35 MB (measured: 300 s, 122 883 frames, 2.9 MB), and takes about
   25 s to simulate (2.1 s for 300 s, with /truth written). Streaming
   the simulation alongside the sending is not done: one 10 s plant chunk is
   about 50 ms of numba code that holds the GIL, which would stall the sender
   for longer than the service's input timeout (35 ms).
2. **Replay on absolute deadlines.** Frame k, sent at sim time ``t_k`` [s],
   leaves at ``start + t_k / speedup`` on the monotonic clock, ``start``
   being sim time 0; the sender sleeps until each deadline (receiving the
   bus meanwhile) and never accumulates drift. A frame whose deadline has
   passed is sent at once and its lateness counted: the maximum [ms] and the
   frames later than their own message's cycle time (``cycle / speedup`` of
   wall time) are reported.

Between deadlines the sender takes the bus's incoming frames
(``bus.recv``, one thread): every frame goes to ``/can/rx``; the service's
outputs (CAN.md, any source address) are decoded by
:class:`service.can.FrameParser`, and each change of the received
``RolloverWarning.WarningLevel`` becomes a ``/warning`` event. The parser's
compiled rule is loaded (or compiled) between the two phases (:func:`warm_up`),
not at the first frame received: there it held up the sender at the start of
the replay (in the HIL's qemu guest 0.3 s to load it from numba's cache, and
minutes to compile it, the whole drive then sent late at once).

Time bases. Sim time is ``t = (monotonic - start) * speedup`` [s]. In the
drive log every MCAP log time is sim time [ns], so a live log lines up with
the offline one: ``/truth`` at its sample time; ``/can/tx`` at the frame's
scheduled send time (the offline log time); ``/can/rx`` and ``/warning`` at
the sim time of reception. The ``timestamp`` field of ``/can/tx`` and
``/can/rx`` follows python-can's frame timestamps, a ``time.time()`` wall
clock [s] as the service records it: for ``/can/tx`` the wall time just
before ``bus.send``, for ``/can/rx`` the bus's own reception timestamp. The
wall and monotonic clocks at sim time 0 go to the ``live`` metadata record.
As the truth is written in phase 1, a run stopped early (SIGTERM) has
``/truth`` for the whole simulated drive but frames only up to the stop
(``played_s`` in the summary).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import can
import numpy as np
import numpy.typing as npt

from service.can import CanDatabase, FrameParser, load_database
from service.can.parser import RateLimitedLog
from service.drivelog import DriveLogWriter, encode_json
from service.drivelog.topics import frame_to_record
from service.errors import ConfigError
from service.estimation.warning import AXLE_NONE, LEVEL_NAMES
from service.vehicle.params import Vehicle, load_vehicle
from sim.frames import SensorFrameEncoder
from sim.offline import (
    BLOCK_S,
    make_parent,
    simulate_scenario,
    truth_columns,
    truth_messages,
    write_run_metadata,
)
from sim.plant import PlantChunk
from sim.scenarios import ScenarioRun, get_scenario
from sim.sensors import SensorModel, SensorSpec, dbc_resolution

log = logging.getLogger(__name__)

OUTPUT_NODE: Final = "RolloverSvc"
"""The DBC node whose frames (the service's outputs) are decoded."""
WARNING_MESSAGE: Final = "RolloverWarning"
POLL_S: Final = 0.1
"""Longest blocking ``bus.recv`` [s of wall time]: the stop request's response time."""
DRAIN_S: Final = 0.2
"""The bus is still received this long after the last frame [s of wall time]."""
FLUSH_S: Final = 0.25
"""Buffered ``/can/tx`` and ``/can/rx`` records are written at least this often [s]."""
FLUSH_FRAMES: Final = 512
"""... and whenever this many are buffered."""


def output_parser(database: CanDatabase) -> FrameParser:
    """The parser of the service's outputs (the frames of :data:`OUTPUT_NODE`, from any
    source address)."""
    outputs = database.sent_by(OUTPUT_NODE)
    return FrameParser(database, outputs, source_addresses=dict.fromkeys(outputs, None))


def warm_up(database: CanDatabase | None = None) -> None:
    """Load (or compile) the compiled rule the replay calls for every frame received
    (:meth:`FrameParser.update`: :func:`service.can.parser.parse_frame`), on a parser of
    its own; nothing is logged."""
    db = database if database is not None else load_database()
    output_parser(db).update(0.0, 0, bytes(8))  # a foreign frame: the rule compiles whole


class _Stopped(Exception):
    """Raised inside the simulation phase when a stop is requested."""


@dataclass(frozen=True, slots=True, eq=False)
class _Tape:
    """The frames of one plant chunk, compact: 24 B a frame (see the module docstring).

    ``t``: scheduled send times [s of sim time]; ``ids``: 29-bit identifiers;
    ``blob``: the payloads back to back; ``offsets``: frame k is
    ``blob[offsets[k]:offsets[k + 1]]``.
    """

    t: npt.NDArray[np.float64]
    ids: npt.NDArray[np.uint32]
    blob: bytes
    offsets: npt.NDArray[np.int32]


@dataclass
class LiveSummary:
    """What ``rollover sim --live`` reports. Times are sim time [s] unless marked wall.

    ``first_level_s``: level name → first sim time at which the received
    ``WarningLevel`` was at or above that level; ``lead_time_by_level``: level
    name → ``t_liftoff`` minus that time [s] (positive: warned before lift-off),
    None without lift-off or without the level; ``lead_time_s`` is the
    Critical one. ``drift_s``: wall time between the first and last frame sent
    minus what the schedule asks for [s of wall time].
    """

    scenario: str
    seed: int
    duration_s: float
    speedup: float
    simulated_s: float = 0.0
    """Plant time simulated [s] (shorter than the duration after a rollover)."""
    played_s: float = 0.0
    """Sim time replayed onto the bus [s]."""
    presim_s: float = 0.0
    """Wall time of the simulation phase [s]."""
    stopped: bool = False
    """A stop was requested before the replay ended."""
    frames_tx: int = 0
    tx_errors: int = 0
    """Frames that ``bus.send`` refused (counted, not retried)."""
    frames_rx: int = 0
    frames_rx_by_message: dict[str, int] = field(default_factory=dict)
    rx_e2e_errors: int = 0
    """Received output frames with a bad CRC or counter."""
    late_frames: int = 0
    """Frames sent later than their message's cycle time after their deadline."""
    max_lateness_ms: float = 0.0
    """Largest delay of a send after its deadline [ms of wall time]."""
    drift_s: float = 0.0
    rolled_over: bool = False
    t_liftoff: float | None = None
    """First sample with a lifted wheel in the truth [s], or None."""
    first_level_s: dict[str, float] = field(default_factory=dict)
    warnings: list[dict[str, Any]] = field(default_factory=list)
    """The ``/warning`` events: ``t`` [s], ``level``, ``name``."""
    out: str | None = None

    def lead_time_by_level(self) -> dict[str, float | None]:
        """Level name → lead time [s] before lift-off (see the class docstring)."""
        return {
            name: (
                self.t_liftoff - self.first_level_s[name]
                if self.t_liftoff is not None and name in self.first_level_s
                else None
            )
            for name in LEVEL_NAMES[1:]
        }

    def to_json(self) -> dict[str, Any]:
        """The ``sim --live --json`` object."""
        d = dataclasses.asdict(self)
        by_level = self.lead_time_by_level()
        d["lead_time_s"] = by_level[LEVEL_NAMES[-1]]
        d["lead_time_by_level"] = by_level
        return d


class LiveSimulator:
    """Sends a scenario's sensor frames onto ``bus`` in (X times) real time.

    Parameters
    ----------
    bus:
        An open python-can bus (the caller owns it and shuts it down).
    scenario:
        The scenario name (``rollover scenarios``).
    duration_s:
        Simulated time [s]; None: the scenario's own.
    seed:
        The road's and the sensors' seed.
    speedup:
        Sim seconds per wall-clock second [-] (> 0).
    out:
        The MCAP drive log to write, or None.
    vehicle:
        The nominal vehicle (default: the packaged one).
    sensors:
        The sensor figures (default: :class:`SensorSpec`'s).
    database:
        The DBC (default: the packaged one).

    :meth:`run` does the work in the calling thread; :meth:`summary` and
    :meth:`sim_time_s` may be called from other threads meanwhile. Raises
    :class:`ConfigError` for a speedup that is not finite and > 0 and
    :class:`~service.errors.ScenarioError` for an unknown scenario.
    """

    def __init__(
        self,
        bus: can.BusABC,
        scenario: str,
        *,
        duration_s: float | None = None,
        seed: int = 0,
        speedup: float = 1.0,
        out: Path | None = None,
        vehicle: Vehicle | None = None,
        sensors: SensorSpec | None = None,
        database: CanDatabase | None = None,
    ) -> None:
        if not 0 < speedup < math.inf:
            raise ConfigError(f"speedup must be finite and > 0, got {speedup}")
        self.bus = bus
        self.run_spec: ScenarioRun = get_scenario(scenario).build(seed, duration_s)
        self.speedup = float(speedup)
        self.out = out
        self.vehicle = vehicle if vehicle is not None else load_vehicle()
        self.spec = sensors if sensors is not None else SensorSpec()
        self.db = database if database is not None else load_database()
        self._parser = output_parser(self.db)
        self._frames = SensorFrameEncoder(self.db)
        self._cycle_s = {
            self._frames.encoder.arbitration_id(m): self.db.message(m).cycle_time_s
            for m in self._frames.messages
        }
        """Identifier → cycle time [s] of the frames sent."""
        self._sent: list[tuple[float, float]] = []
        """(sim time [s], monotonic send time [s]) of the first and the last frame sent."""
        self._summary = LiveSummary(
            self.run_spec.name, seed, self.run_spec.duration_s, self.speedup, out=_str(out)
        )
        self._tapes: collections.deque[_Tape] = collections.deque()
        self._writer: DriveLogWriter | None = None
        self._start: float | None = None
        self._level = 0
        self._tx_buf: tuple[list[int], list[bytes]] = ([], [])
        self._rx_buf: tuple[list[int], list[bytes]] = ([], [])
        self._last_flush = 0.0
        self._log = RateLimitedLog(log)

    # ----------------------------------------------------------------- public

    def sim_time_s(self) -> float | None:
        """The sim time now [s], or None before the replay starts."""
        start = self._start
        return None if start is None else (time.monotonic() - start) * self.speedup

    def summary(self) -> LiveSummary:
        """A copy of the summary so far (complete once :meth:`run` has returned)."""
        s = dataclasses.replace(self._summary)
        s.frames_rx_by_message = {
            name: h.good_frames for name, h in self._parser.health.items() if h.good_frames
        }
        stats = self._parser.stats
        s.rx_e2e_errors = stats.crc_errors + stats.counter_errors
        s.first_level_s = dict(s.first_level_s)
        s.warnings = list(s.warnings)
        return s

    def run(self, stop: threading.Event | None = None) -> LiveSummary:
        """Simulate the scenario, replay its frames onto the bus, finish the log.

        ``stop``: set it (from a signal handler or another thread) to end the
        run early; the run then returns within about :data:`POLL_S` with the
        log finished. Returns :meth:`summary`. Raises
        :class:`~service.errors.LogError` when the drive log cannot be written.
        """
        stop = stop if stop is not None else threading.Event()
        if self.out is None:
            self._run(stop)
        else:
            make_parent(self.out)
            with DriveLogWriter(self.out, binary_chunks=True, chunk_window_s=BLOCK_S) as writer:
                self._writer = writer
                self._write_metadata(writer)
                try:
                    self._run(stop)
                finally:
                    self._flush()
                    self._writer = None
        s = self.summary()
        lead = s.to_json()["lead_time_s"]
        log.info(
            "%s: %.1f s of sim time replayed at %gx (%s), %d frames sent, %d received, "
            "%d late (max %.1f ms), drift %.1f ms, lead time %s",
            s.scenario,
            s.played_s,
            s.speedup,
            "stopped" if s.stopped else "complete",
            s.frames_tx,
            s.frames_rx,
            s.late_frames,
            s.max_lateness_ms,
            1e3 * s.drift_s,
            "none" if lead is None else f"{lead:.2f} s",
        )
        return s

    # -------------------------------------------------------------- phase 1

    def _run(self, stop: threading.Event) -> None:
        try:
            self._simulate(stop)
        except _Stopped:
            self._summary.stopped = True
            return
        warm_up(self.db)  # before the first deadline (the module docstring)
        self._play(stop)

    def _simulate(self, stop: threading.Event) -> None:
        """Simulate the whole scenario into tapes (and ``/truth``); see the module docstring."""
        run, nominal = self.run_spec, self.vehicle
        actual = run.actual_vehicle(nominal)
        model = SensorModel(
            nominal, actual, run.manoeuvre, self.spec, dbc_resolution(self.db), run.seed
        )
        frames = self._frames
        log.info("%s: simulating %.1f s first", run.name, run.duration_s)

        def sink(chunk: PlantChunk) -> None:
            if stop.is_set():
                raise _Stopped
            batch = frames.encode_batch(model.sample(chunk))
            lengths = np.fromiter((len(d) for d in batch.data), np.int32, len(batch))
            self._tapes.append(
                _Tape(
                    batch.timestamps_s,
                    batch.arbitration_ids.astype(np.uint32),
                    b"".join(batch.data),
                    np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32),
                )
            )
            if self._summary.t_liftoff is None:
                hit = np.flatnonzero(chunk.lifted.any(axis=1))
                if hit.size:
                    self._summary.t_liftoff = float(chunk.t[hit[0]])
            if self._writer is not None:
                truth = list(truth_messages(chunk))
                self._writer.write_encoded(
                    "/truth", [ns for ns, _ in truth], [encode_json(m) for _, m in truth]
                )
                if truth:
                    self._writer.write_encoded("/truth_raw", *truth_columns(chunk))

        sim = simulate_scenario(run, nominal, [sink])
        self._summary.simulated_s = sim.simulated_s
        self._summary.rolled_over = sim.rolled_over
        self._summary.presim_s = sim.elapsed_s
        n = sum(len(t.t) for t in self._tapes)
        log.info(
            "%s: %.1f s simulated in %.1f s, %d frames (%.1f MB) to replay",
            run.name,
            sim.simulated_s,
            sim.elapsed_s,
            n,
            sum(t.t.nbytes + t.ids.nbytes + len(t.blob) + t.offsets.nbytes for t in self._tapes)
            / 1e6,
        )

    # -------------------------------------------------------------- phase 2

    def _play(self, stop: threading.Event) -> None:
        """Send every frame at its absolute deadline; receive the bus in between."""
        s, x = self._summary, self.speedup
        start = time.monotonic()
        if self._writer is not None:
            self._writer.write_metadata(
                "live",
                {
                    "speedup": repr(x),
                    "wall_time_at_sim_zero_s": repr(time.time()),
                    "monotonic_at_sim_zero_s": repr(start),
                    "bus": str(self.bus.channel_info),
                },
            )
        self._start = self._last_flush = start
        log.info("%s: playing at %gx real time on %s", s.scenario, x, self.bus.channel_info)
        while self._tapes and not s.stopped:
            self._play_tape(self._tapes.popleft(), start, stop)
        self._tapes.clear()
        if self._sent:
            (t0, sent0), (t1, sent1) = self._sent
            s.drift_s = (sent1 - sent0) - (t1 - t0) / x
        if not s.stopped:
            s.stopped = not self._wait_until(time.monotonic() + DRAIN_S, stop)
            s.played_s = max(s.played_s, s.simulated_s)

    def _play_tape(self, tape: _Tape, start: float, stop: threading.Event) -> None:
        """Send the frames of one tape; sets ``stopped`` in the summary on a stop request."""
        s, x, bus = self._summary, self.speedup, self.bus
        offsets = tape.offsets.tolist()
        for k, (t, can_id) in enumerate(zip(tape.t.tolist(), tape.ids.tolist(), strict=True)):
            deadline = start + t / x
            if not self._wait_until(deadline, stop):
                s.stopped = True
                return
            data = tape.blob[offsets[k] : offsets[k + 1]]
            wall = time.time()
            now = time.monotonic()
            try:
                bus.send(can.Message(arbitration_id=can_id, is_extended_id=True, data=data))
            except can.CanError as exc:
                s.tx_errors += 1
                self._log.warning("send", "send of 0x%08X failed: %s", can_id, exc)
                continue
            lateness = now - deadline
            s.max_lateness_ms = max(s.max_lateness_ms, 1e3 * lateness)
            if lateness > self._cycle_s[can_id] / x:
                s.late_frames += 1
            if not self._sent:
                self._sent.append((t, now))
            self._sent[1:] = [(t, now)]
            s.frames_tx += 1
            s.played_s = t
            self._tx_buf[0].append(round(t * 1e9))
            self._tx_buf[1].append(encode_json(frame_to_record(wall, can_id, True, False, data)))
            if now - self._last_flush >= FLUSH_S or len(self._tx_buf[0]) >= FLUSH_FRAMES:
                self._flush()

    def _wait_until(self, deadline: float, stop: threading.Event) -> bool:
        """Receive the bus until ``deadline`` (monotonic [s]); False if a stop came first."""
        while True:
            if stop.is_set():
                return False
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return True
            try:
                msg = self.bus.recv(timeout=min(remaining, POLL_S))
            except can.CanError as exc:
                self._log.warning("recv", "receive failed: %s", exc)
                time.sleep(min(max(remaining, 0.0), POLL_S))
                continue
            if msg is not None:
                self._on_rx(msg)

    def _on_rx(self, msg: can.Message) -> None:
        """Record one received frame; decode the service's outputs; note level changes."""
        assert self._start is not None
        now = time.monotonic()
        t = (now - self._start) * self.speedup
        s = self._summary
        s.frames_rx += 1
        data = bytes(msg.data)
        self._rx_buf[0].append(max(0, round(t * 1e9)))
        self._rx_buf[1].append(
            encode_json(
                frame_to_record(
                    msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, data
                )
            )
        )
        if msg.is_error_frame or msg.is_remote_frame:
            return
        if (
            self._parser.update(now, msg.arbitration_id, data, msg.is_extended_id)
            != WARNING_MESSAGE
        ):
            return
        values = self._parser.values[WARNING_MESSAGE]
        level_f = values["WarningLevel"]
        if math.isnan(level_f) or int(level_f) == self._level:
            return
        level = self._level = int(level_f)
        name = LEVEL_NAMES[level]
        for reached in LEVEL_NAMES[1 : level + 1]:
            s.first_level_s.setdefault(reached, t)
        s.warnings.append({"t": t, "level": level, "name": name})
        log.info("t = %.2f s: %s received", t, name)
        if self._writer is not None:
            axle = values["CriticalAxle"]
            self._writer.write(
                "/warning",
                max(0, round(t * 1e9)),
                {
                    "t": t,
                    "level": level,
                    "name": name,
                    "ltr": values["LtrCritical"],
                    "ttr": values["TimeToRollover"],
                    "axle": AXLE_NONE if math.isnan(axle) else int(axle),
                },
            )

    def _flush(self) -> None:
        """Write the buffered ``/can/tx`` and ``/can/rx`` records (dropped without a log)."""
        self._last_flush = time.monotonic()
        for topic, (times, data) in (("/can/tx", self._tx_buf), ("/can/rx", self._rx_buf)):
            if self._writer is not None and data:
                self._writer.write_encoded(topic, times, data)
            times.clear()
            data.clear()

    def _write_metadata(self, writer: DriveLogWriter) -> None:
        write_run_metadata(writer, self.run_spec, self.vehicle, self.spec, self.db)


def _str(path: Path | None) -> str | None:
    return None if path is None else str(path)
