"""The onboard service (``rollover run``): frames in, warnings out, every 10 ms.

One loop in one thread owns everything that decides a warning, so that nothing
can reorder it:

1. ``BusLink.recv`` with a timeout up to the next deadline (the open cycle's, the
   output schedule's, the housekeeping's);
2. J1939 network management frames (address claim, requests) go to the
   :class:`~service.can.address_claim.AddressClaimer`; input frames go to the
   :class:`~service.chain.cycle.CycleAssembler`, which closes a sensor cycle when its
   frames are in (or at its deadline when some are missing);
3. each closed cycle runs the pipeline (estimator → TTR → warning), the online road
   statistics and the fault monitor, and sends the output frames that are due
   (:class:`~service.onboard.outputs.OutputScheduler`) and the DM1;
4. the drive log and the Foxglove stream get copies through queues: neither can
   hold the loop.

Clocks (see :mod:`service.chain.cycle`): frame timestamps (python-can's wall-clock
reception time, kernel timestamps on SocketCAN) drive the estimator and every
time in the outputs, so that a replay of the recorded ``/can/rx`` gives the same
estimates; the loop's deadlines use ``time.monotonic``. When no input frame
arrives at all, the loop still sends ``RolloverWarning`` (estimate invalid, sensor
fault), ``RolloverStatus`` and the DM1 on frame-time deadlines derived from the
wall clock: the service never falls silent.

Service state (``RolloverStatus.ServiceState``): Init until the first cycle,
Converging until the estimate is valid, Running; Degraded while an input is stale
or failing, the bus is down, the estimate is invalid after it had run, or the
observer diverged in the last second; Fault from a "cannot claim" until an address
is claimed again (the claim is retried with backoff). Without an address nothing but
the J1939 claim goes out (J1939-81): Fault shows in the cannot-claim message, the
log, ``/status``, ``STATUS=`` and the summary, not in ``RolloverStatus``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import can

from service.can import CanDatabase, load_database
from service.can.address_claim import (
    ADDRESS_CLAIM_PGN,
    REQUEST_PGN,
    AddressClaimer,
    ClaimState,
    make_name,
)
from service.can.dm1 import Dm1Transmitter
from service.can.e2e import E2EState
from service.can.faults import Fault, FaultMonitor
from service.can.j1939 import pgn_of
from service.can.parser import TIME_FAR, MessageHealth
from service.chain.cycle import Cycle, CycleAssembler
from service.chain.pipeline import CycleResult, RolloverPipeline
from service.chain.replay import is_management, service_parser
from service.drivelog.topics import estimate_message, frame_to_record
from service.errors import ConfigError
from service.estimation.inputs import INPUT_MESSAGES
from service.onboard.anomalies import DEGRADED_HOLD_S, Anomalies
from service.onboard.busio import BusLink, bus_factory
from service.onboard.claim_retry import ClaimRetry
from service.onboard.clock import ServiceClock
from service.onboard.housekeeping import Housekeeping
from service.onboard.loopstats import LatencyProbe, LoopStats
from service.onboard.outputs import OutputScheduler
from service.onboard.recorder import Recorder, log_time_ns
from service.onboard.status import ServiceState, ServiceStatus
from service.road.roadstats import RoadStats
from service.vehicle.params import Vehicle

log = logging.getLogger(__name__)

J1939_MANAGEMENT_FILTERS = (
    {"can_id": ADDRESS_CLAIM_PGN << 8, "can_mask": 0x03FF0000, "extended": True},
    {"can_id": REQUEST_PGN << 8, "can_mask": 0x03FF0000, "extended": True},
)
"""Receive filters for the J1939 frames the service answers (claims, requests)."""

E2E_INPUTS = ("SuspensionLevelTractor", "SuspensionLevelTrailer", "BodyMotion")
"""The E2E-protected inputs (CAN.md): their persistent failure is the E2E DTC."""
ERROR_LOG_EVERY_S = 10.0
"""Rate limit of the loop's unexpected-error log [s]."""


class Publisher(Protocol):
    """Where the live topics go besides the drive log (the Foxglove stream)."""

    def publish(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Publish one message; never blocks, never raises."""


class Notifier(Protocol):
    """systemd's notification protocol (:class:`service.onboard.notify.SystemdNotifier`)."""

    def ready(self, status: str = "") -> None: ...
    def watchdog(self) -> None: ...
    def stopping(self) -> None: ...
    def status(self, text: str) -> None: ...


@dataclass
class ServiceConfig:
    """Settings of the service beyond the vehicle file (``rollover run`` options).

    estimator: registered estimator name; source_address: preferred J1939 address;
    identity_number, manufacturer_code: fields of the J1939 NAME; deadline_s: how
    long after its first frame an incomplete cycle is closed [s]; status_period_s:
    period of the ``/status`` topic [s]; watchdog_s: WATCHDOG=1 period [s] (None:
    no watchdog); silence_s: with no cycle for this long the outputs are sent
    with an invalid estimate [s].
    """

    estimator: str = "smo"
    source_address: int = 0x2A
    input_addresses: Mapping[str, int] = field(default_factory=dict)
    """Source address of an input by message name, instead of the DBC's."""
    identity_number: int = 0x1A2B3
    manufacturer_code: int = 0x7FF
    deadline_s: float = 0.008
    status_period_s: float = 0.1
    watchdog_s: float | None = None
    silence_s: float = 0.035
    speedup: float = 1.0
    """Sensor seconds per wall second [-]: a drive replayed X times real time (the
    simulator's ``--speedup``, a stretched canplayer log). Frame timestamps and the
    service's clock are multiplied by it, so every timeout, deadline, schedule and
    hold runs on the sensors' timebase, and the recording (its ``/can/rx`` and
    ``/can/tx`` timestamps on that timebase) replays as the real-time drive it was."""


@dataclass
class LiveView:
    """What a live view reads (replaced as a whole once per cycle; read-only)."""

    t: float = math.nan
    drive_s: float = math.nan
    """Time since the first frame received [s]."""
    state: ServiceState = ServiceState.INIT
    result: CycleResult | None = None
    status: ServiceStatus | None = None
    frames_rx: int = 0
    frames_tx: int = 0
    rx_rate: float = 0.0
    tx_rate: float = 0.0
    latest_tx: dict[str, str] = field(default_factory=dict)


class RolloverService:
    """The real-time service on one bus (see the module docstring).

    link: the bus; vehicle: the nominal parameter set; recorder, publisher,
    notifier: optional sinks; on_cycle: called after each cycle with the view
    (for the demo's terminal view; must be quick).
    """

    def __init__(
        self,
        link: BusLink,
        vehicle: Vehicle,
        config: ServiceConfig | None = None,
        *,
        database: CanDatabase | None = None,
        recorder: Recorder | None = None,
        publisher: Publisher | None = None,
        notifier: Notifier | None = None,
        on_cycle: Callable[[LiveView], None] | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.config = config or ServiceConfig()
        x = self.config.speedup
        if not (math.isfinite(x) and x > 0):
            raise ConfigError(f"speedup must be finite and > 0, got {x!r}")
        self.clocks = ServiceClock.started(x, clock)
        """The frames' timebase and the schedules' clock (:mod:`service.onboard.clock`)."""
        self.clock: Callable[[], float] = clock if clock is not None else self.clocks.now
        """Now on the frames' timebase [s] (a replay or a test passes its own)."""
        self.link = link
        self.vehicle = vehicle
        self.db = database if database is not None else load_database()
        self.recorder = recorder
        self.publisher = publisher
        self.notifier = notifier
        self.on_cycle = on_cycle
        self.parser = service_parser(self.config.input_addresses)
        self.pipeline = RolloverPipeline(vehicle, self.config.estimator)
        self.assembler = CycleAssembler(
            self.parser, needs=self.pipeline.estimator.needs, deadline_s=self.config.deadline_s
        )
        sa = self.config.source_address
        self.claimer = AddressClaimer(
            make_name(
                identity_number=self.config.identity_number,
                manufacturer_code=self.config.manufacturer_code,
            ),
            sa,
        )
        self.claim = ClaimRetry()
        """When to send the address claim again (:mod:`service.onboard.claim_retry`)."""
        self.outputs = OutputScheduler(self.db, sa)
        self.dm1 = Dm1Transmitter(sa)
        self.faults = FaultMonitor()
        self.roadstats = RoadStats()
        self.state = ServiceState.INIT
        self.view = LiveView()
        self.stats = LoopStats()
        """The loop's counters (:mod:`service.onboard.loopstats`)."""
        self.latency = LatencyProbe()
        """Trigger frame → RolloverWarning latency samples (:mod:`service.onboard.loopstats`)."""
        self.anomalies = Anomalies()
        """The evidence behind the held faults (:mod:`service.onboard.anomalies`)."""
        self.housekeeping = Housekeeping(self.config.status_period_s)
        """/status, systemd, road figures, a pending DM1 (:mod:`service.onboard.housekeeping`)."""
        self._last_result: CycleResult | None = None
        self._last_cycle_t = self.clock()
        """Frame time the silence limit counts from [s]: the latest cycle's (after a silent
        cycle, one sensor cycle less than the limit before it; after a clock step, the
        step's)."""
        self._started_t = self._last_cycle_t
        """When the service started [s] (frame timebase): never-received inputs count
        from here (:meth:`_stale`)."""
        self._warning_pgn = self.db.message("RolloverWarning").pgn

    # --------------------------------------------------------------- sending

    def _send(self, frames: list[tuple[int, bytes]], t_frame: float) -> None:
        """Send (can_id, data) frames and record them on /can/tx."""
        stats, latency = self.stats, self.latency
        for can_id, data in frames:
            msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=True)
            if self.link.send(msg):
                stats.frames_tx += 1
                if latency.warning_sent is None and pgn_of(can_id) == self._warning_pgn:
                    latency.warning_sent = time.perf_counter()
                if self.recorder is not None:
                    ts = self.clock()
                    self.recorder.put(
                        "/can/tx", log_time_ns(ts), frame_to_record(ts, can_id, True, False, data)
                    )

    # ------------------------------------------------------------- receiving

    def _on_frame(self, msg: can.Message) -> None:
        latency, stats = self.latency, self.stats
        latency.rx_perf = time.perf_counter()
        # wall clock: the frames' stamps are wall-clock receive times
        latency.rx_wall = time.time() * self.config.speedup
        stats.frames_rx += 1
        t = msg.timestamp * self.config.speedup
        # a frame stamped far from the frame time (one glitched stamp) moves no clock or
        # deadline: the parser rejects it; a step its gate confirms is the clock's
        verdict = self.parser.time_verdict(t) if math.isfinite(t) else TIME_FAR
        now = self.parser.frame_time(t) if verdict != TIME_FAR else math.nan
        if verdict != TIME_FAR:
            if stats.first_frame_t is None:
                stats.first_frame_t = t
            # deadlines and silence follow the latest stamp (as corroborated: one frame
            # stamped ahead moves nothing), as the replay's do (a clock kept ahead of
            # the stamps made every cycle "silent" after a step back of less than the
            # gate: no warning at all); the output schedules do not
            self.clocks.follow(now)
        data = bytes(msg.data)
        if self.recorder is not None and math.isfinite(t) and not msg.is_remote_frame:
            self.recorder.put_frame(
                "/can/rx", t, msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, data
            )
        if msg.is_error_frame or msg.is_remote_frame:
            self.parser.update_message(msg)  # counted as ignored
            return
        if is_management(msg.arbitration_id, msg.is_extended_id):
            self._on_management(msg.arbitration_id, data)
            return
        merged = self.assembler.merged
        closed = self.assembler.expire(now) if verdict != TIME_FAR else None
        if closed is not None:
            self._run_cycle(closed)
        steps_back = self.assembler.steps_back
        closed = self.assembler.feed(t, msg.arbitration_id, data, msg.is_extended_id)
        if self.assembler.steps_back != steps_back:  # the step the cycles restart on
            self._clock_stepped_back(t)
        if closed is not None:
            self._run_cycle(closed)
        elif self.assembler.merged != merged:
            self._merged_cycle()

    def _clock_stepped_back(self, t: float) -> None:
        """The frames' timebase stepped back (the wall clock was set back; the parser
        rebases its own times when it takes the frame): restart every schedule at ``t``
        [s] instead of waiting for the old due times to come round again."""
        self.stats.clock_steps += 1
        log.warning("frame clock stepped back to %.3f s; schedules and the estimator restarted", t)
        self.outputs.restart_schedules()
        self.dm1.restart_schedule()
        # the estimators' timers count on frame time too: the next cycle restarts them
        # (Cycle.restart, as offline; the estimate is invalid for the observer's
        # convergence time)
        self.housekeeping.restart()
        self._last_cycle_t = t
        self._started_t = min(self._started_t, t)
        # the faults held for a second after their last sign: from the new time on
        self.anomalies.clock_stepped_back(t)

    def _on_management(self, can_id: int, data: bytes) -> None:
        now = self.clocks.schedule_now()  # the claim's timers: no frame stamp moves them
        frames, dm1_requested = self.claimer.on_frame(now, can_id, data)
        self._send(frames, now)
        self._sync_address()
        if dm1_requested:
            self._send_dm1(now, requested=True)

    def _sync_address(self) -> None:
        sa = self.claimer.address
        if sa is not None and sa != self.outputs.source_address:
            log.warning("J1939 address now %#04x", sa)
            self.outputs.source_address = sa
            self.dm1.source_address = sa

    # ---------------------------------------------------------------- cycles

    def _run_cycle(self, cycle: Cycle) -> None:
        m = cycle.measurement
        self.stats.closed_by[cycle.closed_by] += 1
        t0 = time.perf_counter()
        result = self.pipeline.step(m, cycle.dt, restart=cycle.restart)
        if result.diverged:
            self.anomalies.diverged_t = m.t
        self._after_cycle(m.t, result, m.inputs_fresh, fresh=m.fresh, needed_missing=cycle)
        if cycle.closed_by == "complete":
            # the cycle's last input frame (its bus stamp; taken from the bus) -> warning sent
            self.latency.sample(m.t, self.config.speedup)
        self.roadstats.update(result.estimate, m.speed, cycle.dt)  # after the frames went out
        if time.perf_counter() - t0 > self.assembler.cycle_s / self.config.speedup:
            self.stats.overruns += 1  # longer than a sensor cycle of wall time

    def _merged_cycle(self) -> None:
        """A cycle merged into the next (no estimator step: frames faster than the
        sensor cycle, or stamps jittered back): the outputs keep their schedule, with
        the last cycle's result (no new warning event, nothing recorded)."""
        last = self._last_result
        now = self.clocks.schedule_now()
        if last is None or not (self.claim.sent and self.claimer.ready(now)):
            return
        result = replace(last, warning=replace(last.warning, changed=False))
        fresh = tuple(self.parser.health[n].valid for n in INPUT_MESSAGES)
        frames = self.outputs.cycle(now, result, self._status(fresh), *self.housekeeping.road)
        self._send(frames, self.clock())

    def _silent_cycle(self, t: float) -> None:
        """No cycle for ``silence_s``: the pipeline's silent cycle (an invalid estimate,
        the warning suppressed; nothing stepped, so a replay of the recorded frames gives
        the same estimates), reported and sent like any cycle."""
        self.parser.check_timeouts(t)
        result = self.pipeline.silent(t)
        fresh = tuple(self.parser.health[n].valid for n in INPUT_MESSAGES)
        self._after_cycle(t, result, fresh, fresh=False, needed_missing=None, silent=True)
        if self.recorder is not None:
            self.recorder.flush_frames()
        # while silent, the outputs keep their 10 ms cycle (RolloverWarning every 20 ms)
        self._last_cycle_t = t - self.config.silence_s + self.assembler.cycle_s

    def _after_cycle(
        self,
        t: float,
        result: CycleResult,
        inputs_fresh: tuple[bool, ...],
        *,
        fresh: bool,
        needed_missing: Cycle | None,
        silent: bool = False,
    ) -> None:
        if not silent:
            self.stats.cycles += 1
        self._last_result = result
        self._last_cycle_t = t
        anomalies = self.anomalies
        est = result.estimate
        if est.valid:
            anomalies.ran_valid = True
            self.stats.note_estimate(est)
        health = self.parser.health
        if needed_missing is not None:  # a stepped cycle: the pipeline counts missing signals
            anomalies.stepped(self.pipeline.missing_run if fresh else 0, self.assembler.merged)
        anomalies.count_implausible(t, sum(h.implausible for h in health.values()))
        stale = self._stale
        active = {
            Fault.LEVEL_SENSOR_TIMEOUT: stale("SuspensionLevelTractor", t)
            or stale("SuspensionLevelTrailer", t),
            Fault.BODY_MOTION_TIMEOUT: stale("BodyMotion", t),
            Fault.E2E_FAILURE: any(_failing(health[n]) for n in E2E_INPUTS),
            # no E2E on VDC2 and CCVS1: their window (wrong DLC, bad stamps) is part of
            # their own DTC, FMI 9 (no usable frames at the expected rate)
            Fault.VDC2_TIMEOUT: stale("VDC2", t) or _failing(health["VDC2"]),
            Fault.SPEED_TIMEOUT: stale("CCVS1", t) or _failing(health["CCVS1"]),
            Fault.OBSERVER_DIVERGENCE: anomalies.diverged_within_hold(t),
            Fault.IMPLAUSIBLE_INPUT: anomalies.implausible_input(t),
            Fault.RECORDING_FAILURE: self.recorder is not None and self.recorder.failed,
            Fault.TWO_SENDERS: any(t - h.other_sender_s < DEGRADED_HOLD_S for h in health.values()),
        }
        changed = self.faults.update(t, active)
        # the warning function does not depend on the recording: no Degraded for it
        faulty = any(on for fault, on in active.items() if fault is not Fault.RECORDING_FAILURE)
        self.state = self._state(result, inputs_fresh, faulty)
        status = self._status(inputs_fresh)
        frames: list[tuple[int, bytes]] = []
        # the output schedules run on a clock of their own, not on the frames' stamps:
        # jittered stamps move the cycles' times back and forth, never this clock
        now = self.clocks.schedule_now()
        claimed = self.claim.sent and self.claimer.ready(now)
        self.latency.warning_sent = None
        housekeeping = self.housekeeping
        if claimed:
            road = housekeeping.road_figures(t, self.roadstats)
            frames = self.outputs.cycle(now, result, status, *road)
            self._send(frames, t)
        housekeeping.dm1_pending |= changed  # remembered until there is an address to send from
        if claimed:
            self._send_dm1(now, changed=housekeeping.dm1_pending)
            housekeeping.dm1_pending = False
        self._record(t, result, status, silent=silent)
        self._notify(status)
        self._update_view(t, result, status, frames)

    def _stale(self, name: str, t: float) -> bool:
        """Input ``name`` is stale at ``t`` [s] for its DTC: timed out, or never received
        for its timeout since the service started (sensors that wake up a few cycles
        after the service raise no DTC; silent ones raise it one timeout after start)."""
        h = self.parser.health[name]
        if h.timestamp_s is None:
            return t - self._started_t > self.parser.timeout_s(name)
        return h.timed_out

    def _send_dm1(self, t: float, *, changed: bool = False, requested: bool = False) -> None:
        frames = self.dm1.poll(
            t, self.faults.active_dtcs, self.faults.lamps, changed=changed, requested=requested
        )
        self._send(frames, t)

    def _state(
        self, result: CycleResult, inputs_fresh: tuple[bool, ...], faulty: bool
    ) -> ServiceState:
        if self.claimer.unable:
            return ServiceState.FAULT
        if not self.link.up or faulty or not all(inputs_fresh):
            return ServiceState.DEGRADED
        if result.estimate.valid:
            return ServiceState.RUNNING
        return ServiceState.DEGRADED if self.anomalies.ran_valid else ServiceState.CONVERGING

    def _status(self, inputs_fresh: tuple[bool, ...]) -> ServiceStatus:
        stats, loop = self.parser.stats, self.stats
        return ServiceStatus(
            state=self.state,
            observer_converged=bool(self._last_result and self._last_result.estimate.valid),
            inputs_fresh=tuple(bool(x) for x in inputs_fresh),
            e2e_errors=stats.crc_errors + stats.counter_errors,
            frames_dropped=stats.dropped + (self.recorder.dropped if self.recorder else 0),
            cycle_overruns=loop.overruns,
            source_address=self.claimer.address,
            frames_rx=loop.frames_rx,
            frames_tx=loop.frames_tx,
            active_dtcs=tuple(f"{d.spn}/{d.fmi}" for d in self.faults.active_dtcs),
            recording=(
                "off" if self.recorder is None else "failed" if self.recorder.failed else "on"
            ),
        )

    def _record(
        self, t: float, result: CycleResult, status: ServiceStatus, *, silent: bool
    ) -> None:
        """/estimate of every stepped cycle (not of a silent one: a replay of the
        recorded frames has none), /warning on a change, /status at 10 Hz."""
        t_ns = log_time_ns(t)
        sinks = [s for s in (self.recorder, self.publisher) if s is not None]
        if not sinks:
            return
        messages = [] if silent else [("/estimate", estimate_message(result.estimate, result.ttr))]
        event = result.warning.event
        if event is not None:
            messages.append(("/warning", event.to_message()))
        if self.housekeeping.status_due(t):
            messages.append(("/status", status.to_message(t)))
        for sink in sinks:
            put = sink.put if isinstance(sink, Recorder) else sink.publish
            for topic, message in messages:
                put(topic, t_ns, message)

    def _notify(self, status: ServiceStatus) -> None:
        """READY once the bus is open and the address claim has settled (claimed, or
        "cannot claim": the service runs and reports Fault, a restart would not help),
        with or without sensor traffic (silent sensors are reported as Degraded with
        their DTCs, not by a restart); STATUS= whenever the state, the address or the
        DTCs change; WATCHDOG from the cycle loop, sensor and silent cycles alike, so that
        it stops when the loop stalls."""
        if self.notifier is None:
            return
        hk = self.housekeeping
        if not hk.ready_sent:
            if not (self.link.up and self.claimer.settled(self.clocks.schedule_now())):
                return
            line = self._status_line(status)
            self.notifier.ready(line)
            hk.ready_sent = True
            hk.status_sent = line
        else:
            line = self._status_line(status)
            if line != hk.status_sent:
                self.notifier.status(line)
                hk.status_sent = line
        wd = self.config.watchdog_s
        if wd is not None and hk.watchdog_due(time.monotonic(), wd):
            self.notifier.watchdog()

    @staticmethod
    def _status_line(status: ServiceStatus) -> str:
        """The one-line STATUS= of ``systemctl status``: state, address, DTCs."""
        sa = status.source_address
        where = "no address (cannot claim)" if sa is None else f"SA {sa:#04x}"
        dtcs = " ".join(status.active_dtcs) or "none"
        return f"{status.state.label}, {where}, DTCs {dtcs}"

    def _update_view(
        self, t: float, result: CycleResult, status: ServiceStatus, frames: list[tuple[int, bytes]]
    ) -> None:
        stats = self.stats
        event = result.warning.event
        if event is not None:
            stats.note_warning(t, event)
        if self.on_cycle is None:
            return
        rx_rate, tx_rate = self.housekeeping.rates(
            time.monotonic(), stats.frames_rx, stats.frames_tx
        )
        latest = dict(self.view.latest_tx)
        for can_id, data in frames:
            layout = self.db.match(can_id)
            if layout is not None:
                latest[layout.name] = data.hex(" ")
        t_first = stats.first_frame_t if stats.first_frame_t is not None else t
        self.view = LiveView(
            t=t,
            drive_s=t - t_first,
            state=self.state,
            result=result,
            status=status,
            frames_rx=stats.frames_rx,
            frames_tx=stats.frames_tx,
            rx_rate=rx_rate,
            tx_rate=tx_rate,
            latest_tx=latest,
        )
        self.on_cycle(self.view)

    # ------------------------------------------------------------------ loop

    def start(self) -> None:
        """Claim the J1939 address (the loop answers contests from then on)."""
        self._claim()
        if self.recorder is not None:
            self.recorder.metadata(
                "service",
                {
                    "source_address": str(self.claimer.address),
                    "speedup": repr(self.config.speedup),
                    "estimator": self.config.estimator,
                },
            )

    def _claim(self) -> None:
        """Send the address claim; the 250 ms wait counts only from a claim that went out
        (retried every second until one does, and again after each bus rebuild)."""
        now = self.clocks.schedule_now()
        frames = self.claimer.start(now)
        before = self.stats.frames_tx
        self._send(frames, now)
        self.claim.tried(self.stats.frames_tx > before, self.link.rebuilds)

    def run(self, stop: threading.Event, *, until_mono: float = math.inf) -> dict[str, Any]:
        """The loop, until ``stop`` is set (or ``until_mono``, a monotonic time [s]);
        returns :meth:`summary`."""
        self.start()
        while not stop.is_set() and time.monotonic() < until_mono:
            self.poll()
        if self.notifier is not None:
            self.notifier.stopping()
        return self.summary()

    def poll(self, max_wait_s: float = 0.05) -> None:
        """One turn of the loop: receive (waiting at most up to the next deadline: the
        open cycle's, or the silence limit) and run what is due. Deadlines and silence
        are judged only when the receive queue is empty, so frames that waited in the
        socket during a stall still close their own cycles. An unexpected exception is
        logged (rate-limited), counted in ``stats.loop_errors`` and survived."""
        try:
            self._poll(max_wait_s)
        except Exception:  # the loop must never stop warning silently
            stats = self.stats
            stats.loop_errors += 1
            if time.monotonic() >= stats.loop_error_logged_mono + ERROR_LOG_EVERY_S:
                stats.loop_error_logged_mono = time.monotonic()
                log.exception("service loop: unexpected error (%d so far)", stats.loop_errors)

    def _poll(self, max_wait_s: float) -> None:
        if self.claim.due(self.link.rebuilds):
            self._claim()  # a claim that never went out, or a new bus: claim (again)
        retry = self.claimer.poll(self.clocks.schedule_now())  # after "cannot claim", its backoff
        if retry:
            self._send(retry, self.clock())
            self._sync_address()
        now = self.clock()
        wait = min(max_wait_s, self._last_cycle_t + self.config.silence_s - now)
        opened = self.assembler.opened_s
        if opened is not None:
            wait = min(wait, opened + self.config.deadline_s - now)
        msg = self.link.recv(max(0.0, wait) / self.config.speedup)  # sensor time -> wall
        if msg is not None:
            self._on_frame(msg)
            return  # more may be queued: deadlines only once the queue is empty
        now = self.clock()
        opened = self.assembler.opened_s
        if opened is not None and now > opened + self.config.deadline_s:
            merged = self.assembler.merged
            closed = self.assembler.expire(now)
            if closed is not None:
                self._run_cycle(closed)
            elif self.assembler.merged != merged:
                self._merged_cycle()
        if now - self._last_cycle_t > self.config.silence_s:
            self._silent_cycle(now)
        if not self.claim.ready_logged and self.claimer.state is ClaimState.CLAIMED:
            self.claim.ready_logged = True
            log.info("J1939 address %#04x claimed", self.claimer.address)

    def summary(self) -> dict[str, Any]:
        """Counters and latency figures so far (the demo's and run's summary); the
        latency percentiles [ms] are None before the first cycle with a latency."""
        stats, loop = self.parser.stats, self.stats
        return {
            "cycles": loop.cycles,
            "frames_rx": loop.frames_rx,
            "frames_tx": loop.frames_tx,
            "dropped": stats.dropped + (self.recorder.dropped if self.recorder else 0),
            "e2e_errors": stats.crc_errors + stats.counter_errors,
            "unknown_frames": stats.unknown_id,
            "cycle_overruns": loop.overruns,
            "estimator_resets": self.pipeline.errors,
            "bus_rebuilds": self.link.rebuilds,
            "closed_by": dict(loop.closed_by),
            "cycles_merged": self.assembler.merged,
            "loop_errors": loop.loop_errors,
            "clock_steps": loop.clock_steps,
            **self.latency.summary(),
            "max_abs_ltr": loop.max_abs_ltr,
            "warnings": list(loop.warnings),
            "source_address": self.claimer.address,
            "state": self.state.name,
            "claim": self.claimer.state.value,
            "claim_retries": self.claimer.retries,
        }


def _failing(health: MessageHealth) -> bool:
    """The message fails its checks persistently (its window INVALID) while frames
    still arrive (a timeout is the stale case)."""
    return health.window.state is E2EState.INVALID and not health.timed_out


def open_link(interface: str, channel: str, bitrate: int | None) -> BusLink:
    """The service's bus with its receive filters (inputs with the source address
    masked, J1939 claims and requests)."""
    filters = [*service_parser().can_filters(), *J1939_MANAGEMENT_FILTERS]
    return BusLink(bus_factory(interface, channel, bitrate=bitrate, filters=filters))
