"""The live decode path: one frame at a time, with E2E and health checks.

:class:`FrameParser` is modelled on opendbc's ``CANParser``: it tracks the
health of every input message (E2E CRC and counter, DLC, timeout from the
expected period, recovery after a run of good frames), exposes one ``valid``
flag, and a frame that fails any check never touches the decoded values.

A rejected frame (wrong DLC, CRC, counter) counts like a lost frame: the
message keeps its last values and stays valid; only persistent failures make
it invalid, as judged by AUTOSAR's E2E state machine over a window of frames
(:class:`~service.can.e2e.E2EStateMachine`, defaults in
:class:`~service.can.e2e.E2EWindowConfig`: invalid when more than 2 of the
last 10 frames failed). A timeout (no good frame for three cycles) makes it
invalid too and restarts the window.

Time: every timestamp is frame time (the receive timestamps, one timebase);
timeouts run on it, never on the wall clock. A frame stamped NaN or ±inf is
rejected and counted (``bad_timestamp``): it could neither be sequence-checked
nor time out. So is a frame stamped more than :data:`TIME_GATE_S` from the
latest frame time (:func:`time_gate`): one glitched stamp (+1e6 s) must not
time every input out, close a cycle an hour away or move every schedule; it is
a lost frame. Only when :data:`TIME_CONFIRM_FRAMES` frames in a row agree on the
new time (within the gate of the first) is it the clock's (an NTP or GPS step of
the wall clock that stamps SocketCAN frames, or the bus back after a silence):
the last of them is taken and the frame time moves there (counted,
``time_steps``); a step back also rebases the parser's times
(:meth:`FrameParser.rebase`). A frame stamped earlier than the latest one seen,
within the gate, is counted (``time_backwards``) and otherwise treated as any
frame: it passes the same checks, and if good its time becomes its message's
last-good time, so the message's timeout can only come earlier, never later.
The clocks that time inputs out and open, close and expire cycles take a frame's
time as :func:`corroborated` gives it: no more than :data:`AHEAD_S` after the latest
stamp before it, so one frame stamped ahead within the gate (a glitch) times no other
input out; after a real silence the clocks catch up with the next frame.

Frames are matched J1939 style: on the PGN (priority and source address
masked) and then on the expected source address, which defaults to the DBC's
and can be changed (or set to ``None`` to accept any) per message; a frame of the
PGN from another address is foreign and counted as the message's other sender.

A frame whose value moved further than its signal can in the time since the
message's last good frame is rejected as implausible
(:mod:`~service.can.plausibility`), like a frame with a bad CRC.

The hot path is generic, driven by the tables of :mod:`.database`: one
``int.from_bytes`` of the payload, then a shift, a mask and a range test per
signal. It is faster than cantools' ``Message.decode`` alone (see
:func:`sim.can_bench.bench_decode`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from numba import njit

from service.errors import ConfigError, DatabaseError, DecodeError
from service.jit import plain

from . import j1939
from .database import CanDatabase, MessageLayout
from .e2e import COUNTER_MASK, E2EStateMachine, E2EWindowConfig, P01Receiver, P01Status
from .plausibility import implausible, reanchored

if TYPE_CHECKING:  # pragma: no cover
    import can

TIME_GATE_S: Final = 1.0
"""A frame stamped further than this from the latest frame time [s] is far (suspect):
more than any jitter of the receive stamps (half a second is tolerated), less than a
clock step worth restarting the schedules for."""
TIME_CONFIRM_FRAMES: Final = 3
"""Far frames in a row that agree on a new frame time (the last is taken) [-]."""
TIME_OK, TIME_FAR, TIME_STEP_FORWARD, TIME_STEP_BACK = range(4)
"""Verdicts of :func:`time_gate`: taken; rejected (far, not confirmed); taken, the
frame time stepped forward / back to it."""
TG_LATEST, TG_CANDIDATE, TG_AGREED = range(3)
TG_N = 3
"""The gate's state (TG_N,) float64: the latest frame time [s] (-inf: none yet), the
first far frame's time [s], how many far frames in a row agree with it [-]."""


def new_gate() -> list[float]:
    """A :func:`time_gate` state with no frame seen yet (a list: the live parser calls
    the rule's plain body, :func:`service.jit.plain`; the kernels keep it in an array)."""
    return [-math.inf, math.nan, 0.0]


@njit(cache=True)
def time_gate(g: np.ndarray | list[float], t: float, commit: bool) -> int:
    """The verdict on a frame stamped t [s] (finite), given the gate's state g (TG_N,);
    with ``commit`` the state follows it (without: a query, g unchanged). The one rule
    of the live parser and the analysis kernel (the module docstring, "Time")."""
    latest = g[TG_LATEST]
    if abs(t - latest) <= TIME_GATE_S or latest == -math.inf:
        if commit:
            g[TG_LATEST] = max(latest, t)
            g[TG_AGREED] = 0.0
        return TIME_OK
    agreed = 1.0
    if g[TG_AGREED] > 0 and abs(t - g[TG_CANDIDATE]) <= TIME_GATE_S:
        agreed = g[TG_AGREED] + 1.0
    if agreed < TIME_CONFIRM_FRAMES:
        if commit:
            if agreed == 1.0:
                g[TG_CANDIDATE] = t
            g[TG_AGREED] = agreed
        return TIME_FAR
    if commit:
        g[TG_LATEST] = t
        g[TG_AGREED] = 0.0
    return TIME_STEP_BACK if t < latest else TIME_STEP_FORWARD


AHEAD_S: Final = 0.02
"""The most one frame's time may lead the latest stamp before it [s]: a lost sensor
cycle (two cycles of 10 ms), less than an input's timeout (3.5 cycles) minus the cycle
since its last frame, so that one frame stamped ahead times no other input out."""


@njit(cache=True)
def corroborated(g: np.ndarray | list[float], t: float) -> float:
    """The time [s] a frame stamped t [s] (finite) gives the clocks that time out inputs
    and open, close and expire cycles, given the time gate's state g (TG_N,) before
    the frame: its stamp, but no more than :data:`AHEAD_S` after the latest stamp
    before it. One frame stamped further ahead (within the gate) moves no clock further
    alone: the next frame's stamp must say so (the module docstring, "Time"). A frame
    the gate takes more than :data:`TIME_GATE_S` ahead confirms a step: its stamp."""
    latest = g[TG_LATEST]
    if latest == -math.inf or t <= latest + AHEAD_S or t > latest + TIME_GATE_S:
        return t
    return latest + AHEAD_S


log = logging.getLogger(__name__)

_gate = plain(time_gate)
_corroborated = plain(corroborated)
_implausible = plain(implausible)
_reanchored = plain(reanchored)
_NAN: Final = math.nan
_MISS: Final = object()
_LAST_ACCEPTED: Final = P01Status.INITIAL
_WRONG_CRC: Final = P01Status.WRONG_CRC
_ID_CACHE_MAX: Final = 4096
"""Most identifiers remembered (known or unknown) for the O(1) lookup."""


class RateLimitedLog:
    """Log a repeated warning at most once per ``interval_s`` [s] per key.

    Suppressed repetitions are counted and reported with the next message
    that gets through, so nothing is lost silently (opendbc's
    ``rate_limited_log``). Uses the monotonic wall clock, not frame times.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._last: dict[Any, float] = {}
        self._suppressed: dict[Any, int] = {}

    def warning(self, key: Any, msg: str, *args: Any) -> None:
        """Log ``msg % args`` as a warning unless ``key`` was logged recently."""
        self.log(logging.WARNING, key, msg, *args)

    def log(self, level: int, key: Any, msg: str, *args: Any) -> None:
        """Log ``msg % args`` at ``level`` unless ``key`` was logged recently."""
        if not self._logger.isEnabledFor(level):
            return
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last[key] = now
        n = self._suppressed.pop(key, 0)
        if n:
            self._logger.log(level, msg + " (%d more since last report)", *args, n)
        else:
            self._logger.log(level, msg, *args)


REJECTIONS: Final = ("wrong_dlc", "crc_errors", "counter_errors", "bad_timestamp", "implausible")
"""The counters of frames a check rejected, in :class:`MessageHealth` and
:class:`ParserStats` alike (a rejected frame is a lost frame)."""


@dataclass(slots=True)
class MessageHealth:
    """Health and latest values of one input message.

    ``values`` is replaced as a whole by every good frame (never partially
    updated); a missing signal (not available, error, out of range, or no good
    frame yet) is NaN.
    """

    name: str
    values: dict[str, float]
    window: E2EStateMachine
    """The E2E_SM over this message's frame results (every check, not only E2E)."""
    receiver: P01Receiver | None = None
    """The Profile 1 counter/CRC check (None: a message without E2E)."""
    valid: bool = False
    """The window is ``VALID`` and the message has not timed out."""
    timed_out: bool = True
    """No good frame for more than the timeout (True until the first one)."""
    timestamp_s: float | None = None
    """Reception time [s] of the last good frame."""
    good_frames: int = 0
    wrong_dlc: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    """Repeated, jumped (more than max delta) or invalid (15) counters."""
    bad_timestamp: int = 0
    """Frames stamped NaN or ±inf, or far from the frame time (rejected)."""
    implausible: int = 0
    """Frames with a signal that moved faster than it can (:mod:`.plausibility`)."""
    implausible_run: int = 0
    """Implausible frames in a row (:func:`~.plausibility.reanchored`)."""
    timeouts: int = 0
    other_sender: int = 0
    """Frames of this message's PGN from another source address (foreign, dropped)."""
    other_sender_s: float = -math.inf
    """Reception time [s] of the latest such frame."""
    other_sender_sa: int | None = None
    """Source address of the latest such frame."""

    @property
    def frames(self) -> int:
        """Frames of this message received (good or not)."""
        return self.good_frames + self.rejected

    @property
    def rejected(self) -> int:
        """Frames of this message that failed a check [-]."""
        return sum(getattr(self, name) for name in REJECTIONS)

    @property
    def last_counter(self) -> int | None:
        """E2E counter of the last authentic frame (CRC good, counter 0..14)."""
        return None if self.receiver is None else self.receiver.last_counter


@dataclass(frozen=True, slots=True)
class ParserStats:
    """Counters over all frames given to :meth:`FrameParser.update` (a snapshot).

    Plain Python ints (unbounded); whoever encodes one into a 16-bit signal
    saturates it there.
    """

    frames: int = 0
    decoded: int = 0
    """Frames that passed every check and updated the values."""
    unknown_id: int = 0
    """Frames of no tracked message (other PGN, other source address, 11-bit)."""
    wrong_dlc: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    bad_timestamp: int = 0
    """Frames of tracked messages stamped NaN or ±inf, or far from the frame time and
    not confirmed (:func:`time_gate`; rejected)."""
    implausible: int = 0
    """Frames with a signal that moved faster than it can (rejected)."""
    other_sender: int = 0
    """Frames of a tracked message's PGN from another source address (in ``unknown_id``)."""
    time_backwards: int = 0
    """Frames stamped earlier than the latest frame seen (counted, then checked as usual)."""
    time_steps: int = 0
    """Confirmed steps of the frame time, forward or back (:func:`time_gate`)."""
    timeouts: int = 0
    ignored: int = 0
    """Remote and error frames (python-can messages only)."""

    @property
    def dropped(self) -> int:
        """Frames of tracked messages that failed a check (foreign traffic is not counted)."""
        return sum(getattr(self, name) for name in REJECTIONS)


@dataclass(slots=True, eq=False)
class _Rx:
    """The compiled, mutable receive state of one tracked message."""

    layout: MessageLayout
    health: MessageHealth
    expected_sa: int | None
    table: tuple[tuple[str, int, int, float, float, int], ...]
    """(name, start, mask, scale, offset, raw_max) of unsigned signals with raw_min 0."""
    general: tuple[tuple[str, int, int, float, float, int, int, int], ...]
    """(name, start, mask, scale, offset, raw_min, raw_max, sign bit or 0) of the rest."""
    length: int
    """Expected DLC [bytes]."""
    timeout_s: float
    """No good frame for this long [s] = timed out; also the silence after which the
    E2E counter sequence restarts."""
    limits: tuple[tuple[str, float], ...]
    """(signal, largest change in one cycle [DBC unit]) of the checked signals."""
    period_s: float
    """The message's cycle time [s] (inf: none)."""
    names: tuple[str, ...] = field(default=())


class FrameParser:
    """Decode and supervise the input frames of the bus contract.

    Parameters
    ----------
    database:
        The compiled DBC (:func:`~service.can.database.load_database`).
    messages:
        Names of the messages to track (default: all in the database).
    source_addresses:
        Expected J1939 source address per message name, overriding the DBC's;
        ``None`` as a value accepts any source address. Frames of a tracked PGN from
        another address are foreign and counted per message (``other_sender``).
    max_steps:
        Per message name, per signal, the largest change in one cycle [DBC unit]: a
        frame with a signal that moved further (scaled by the cycles since the last
        good frame) is rejected as ``implausible``
        (:func:`~service.can.plausibility.implausible`).
    timeout_cycles:
        A message is stale after this many missed cycles: no good frame for
        ``(timeout_cycles + 0.5) * cycle_time`` [s] (the half cycle absorbs
        jitter of the last expected frame).
    window:
        The E2E state machine's configuration (default
        :class:`~service.can.e2e.E2EWindowConfig`): how many failed frames in
        a window make a message invalid and how many good ones make it valid
        again, at start and after a timeout.

    Timeouts are checked from inside :meth:`update` every half of the
    shortest cycle time of frame time; when the bus may fall silent call
    :meth:`check_timeouts` from the service's own cycle too.
    """

    def __init__(
        self,
        database: CanDatabase,
        messages: Iterable[str] | None = None,
        *,
        source_addresses: Mapping[str, int | None] | None = None,
        max_steps: Mapping[str, Mapping[str, float]] | None = None,
        timeout_cycles: float = 3,
        window: E2EWindowConfig | None = None,
    ) -> None:
        if not timeout_cycles > 0:
            raise ConfigError(f"timeout_cycles must be > 0, got {timeout_cycles}")
        self.database = database
        self.window = window if window is not None else E2EWindowConfig()
        self.timeout_cycles = timeout_cycles
        names = tuple(messages) if messages is not None else database.names
        source_addresses = dict(source_addresses or {})
        unknown = set(source_addresses) - set(names)
        if unknown:
            raise DatabaseError(f"source_addresses for untracked messages: {sorted(unknown)}")
        max_steps = dict(max_steps or {})
        unknown = set(max_steps) - set(names)
        if unknown:
            raise DatabaseError(f"max_steps for untracked messages: {sorted(unknown)}")
        self._unknown = 0
        self._ignored = 0
        self._backwards = 0
        self._steps = 0
        self._time = new_gate()
        self.health: dict[str, MessageHealth] = {}
        """Message name -> its health and latest values."""
        self._by_pgn: dict[int, _Rx] = {}
        self._by_id: dict[int, _Rx | None] = {}
        self._other: dict[int, _Rx] = {}
        """Identifiers of a tracked PGN from another source address -> that message."""
        self._rx: list[_Rx] = []
        for name in names:
            layout = database.message(name)
            rx = self._compile(
                layout,
                source_addresses.get(name, layout.source_address),
                max_steps.get(name, {}),
            )
            self._rx.append(rx)
            self._by_pgn[layout.pgn] = rx
            self.health[name] = rx.health
        cycles = [rx.layout.cycle_time_s for rx in self._rx if rx.layout.cycle_time_s]
        self._check_period_s = min(cycles) / 2 if cycles else math.inf
        self._next_check_s = -math.inf
        self._log = RateLimitedLog(log)

    def _compile(
        self, layout: MessageLayout, expected_sa: int | None, max_steps: Mapping[str, float]
    ) -> _Rx:
        unknown = set(max_steps) - set(layout.signal_names)
        if unknown:
            raise DatabaseError(f"max_steps: {layout.name} has no signals {sorted(unknown)}")
        if not all(step > 0 for step in max_steps.values()):
            raise ConfigError(f"max_steps of {layout.name} must be > 0, got {dict(max_steps)}")
        if max_steps and not layout.cycle_time_s:
            raise DatabaseError(f"max_steps: {layout.name} has no cycle time")
        table = []
        general = []
        for s in layout.signals:
            if s.is_signed or s.raw_min != 0:
                sign = 1 << (s.length - 1) if s.is_signed else 0
                general.append(
                    (s.name, s.start, s.mask, s.scale, s.offset, s.raw_min, s.raw_max, sign)
                )
            else:
                table.append((s.name, s.start, s.mask, s.scale, s.offset, s.raw_max))
        cycle = layout.cycle_time_s
        timeout_s = (self.timeout_cycles + 0.5) * cycle if cycle else math.inf
        return _Rx(
            layout=layout,
            health=self._new_health(layout, timeout_s),
            expected_sa=expected_sa,
            table=tuple(table),
            general=tuple(general),
            length=layout.length,
            timeout_s=timeout_s,
            limits=tuple((name, float(step)) for name, step in max_steps.items()),
            period_s=cycle or math.inf,
            names=layout.signal_names,
        )

    def _new_health(self, layout: MessageLayout, timeout_s: float) -> MessageHealth:
        e2e = layout.e2e
        receiver = None
        if e2e is not None:
            receiver = P01Receiver(
                e2e.data_id, max_delta=e2e.max_delta, reset_gap_s=timeout_s, length=layout.length
            )
        return MessageHealth(
            name=layout.name,
            values=dict.fromkeys(layout.signal_names, _NAN),
            window=E2EStateMachine(self.window),
            receiver=receiver,
        )

    # ------------------------------------------------------------------ status

    @property
    def valid(self) -> bool:
        """True when every tracked message is valid (opendbc's ``can_valid``)."""
        return all(rx.health.valid for rx in self._rx)

    @property
    def values(self) -> dict[str, dict[str, float]]:
        """Message name -> signal name -> latest good value [DBC unit] (NaN if missing).

        Each message's dict is replaced, never modified, by a good frame.
        """
        return {rx.layout.name: rx.health.values for rx in self._rx}

    @property
    def stats(self) -> ParserStats:
        """Counters over all frames so far."""
        frames = good = dlc = crc = counter = stamp = implausible_ = timeouts = other = 0
        for rx in self._rx:  # one pass (the service builds its status every cycle)
            h = rx.health
            frames += h.frames
            good += h.good_frames
            dlc += h.wrong_dlc
            crc += h.crc_errors
            counter += h.counter_errors
            stamp += h.bad_timestamp
            implausible_ += h.implausible
            timeouts += h.timeouts
            other += h.other_sender
        return ParserStats(
            frames=frames + self._unknown + self._ignored,
            decoded=good,
            unknown_id=self._unknown,
            wrong_dlc=dlc,
            crc_errors=crc,
            counter_errors=counter,
            bad_timestamp=stamp,
            implausible=implausible_,
            other_sender=other,
            time_backwards=self._backwards,
            time_steps=self._steps,
            timeouts=timeouts,
            ignored=self._ignored,
        )

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the tracked messages."""
        return tuple(rx.layout.name for rx in self._rx)

    def frame_time(self, t: float) -> float:
        """The clocks' time [s] of a frame stamped t [s] (finite) arriving now, by
        :func:`corroborated`; a query, nothing changes."""
        return _corroborated(self._time, t)

    def time_verdict(self, t: float) -> int:
        """What :meth:`update` would make of a frame stamped t [s] (finite), by
        :func:`time_gate` (``TIME_*``); a query, nothing changes."""
        return _gate(self._time, t, False)

    @property
    def check_period_s(self) -> float:
        """Frame time between the timeout checks made inside :meth:`update` [s]."""
        return self._check_period_s

    def timeout_s(self, name: str) -> float:
        """No good frame of message ``name`` for this long = timed out [s]."""
        return self._rx_of(name).timeout_s

    def expected_source_address(self, name: str) -> int | None:
        """The source address a frame of ``name`` must carry (None: any)."""
        return self._rx_of(name).expected_sa

    def max_step(self, name: str, signal: str) -> float:
        """The largest change of ``signal`` of ``name`` in one cycle [DBC unit] (inf:
        not checked)."""
        return dict(self._rx_of(name).limits).get(signal, math.inf)

    def _rx_of(self, name: str) -> _Rx:
        for rx in self._rx:
            if rx.layout.name == name:
                return rx
        raise DatabaseError(f"message {name!r} is not tracked")

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can / SocketCAN receive filters that pass only tracked PGNs.

        Each filter matches the PGN with the priority and the source address masked:
        the expected source address is checked in :meth:`update`, so that frames of
        an input's PGN from another sender are seen, counted and reported.
        """
        filters: list[dict[str, int | bool]] = []
        for rx in self._rx:
            layout = rx.layout
            pdu1 = ((layout.pgn >> 8) & 0xFF) < j1939.PDU2_MIN_PF
            mask = 0x03FF0000 if pdu1 else 0x03FFFF00
            filters.append({"can_id": layout.frame_id & mask, "can_mask": mask, "extended": True})
        return filters

    # ---------------------------------------------------------------- receive

    def _resolve(self, arbitration_id: int) -> _Rx | None:
        if not 0 <= arbitration_id <= j1939.ID_MASK:  # wider than 29 bits: no J1939 frame
            return None
        rx = self._by_pgn.get(j1939.pgn_of(arbitration_id))
        sa = arbitration_id & 0xFF
        if rx is not None and rx.expected_sa is not None and sa != rx.expected_sa:
            if len(self._other) < _ID_CACHE_MAX:
                self._other[arbitration_id] = rx
            rx = None
        if len(self._by_id) < _ID_CACHE_MAX:
            self._by_id[arbitration_id] = rx
        return rx

    def message_of(self, arbitration_id: int, is_extended: bool = True) -> str | None:
        """The tracked message a frame with this identifier belongs to (None: foreign)."""
        rx = self._by_id.get(arbitration_id, _MISS)
        if rx is _MISS:
            rx = self._resolve(arbitration_id)
        return rx.layout.name if rx is not None and is_extended else None

    def update(
        self, timestamp_s: float, arbitration_id: int, data: bytes, is_extended: bool = True
    ) -> str | None:
        """Take one received frame; return the message name if it updated values.

        ``timestamp_s`` is the reception time [s] (frame time, one timebase),
        ``arbitration_id`` the 29-bit identifier, ``data`` the payload.
        Frames of untracked messages are counted as ``unknown_id``; a frame of
        a tracked message with a non-finite or far timestamp, a wrong DLC, a
        failed CRC, a bad counter or an implausible value is counted, dropped
        (None) and fed to the message's E2E window as one failure; a frame of a
        tracked PGN from another source address is foreign (``other_sender``).
        """
        finite = timestamp_s - timestamp_s == 0.0  # False for NaN and ±inf
        if (  # the corroborated time is at most the stamp: no check due before it is
            finite
            and timestamp_s >= self._next_check_s
            and (now := _corroborated(self._time, timestamp_s)) >= self._next_check_s
            and _gate(self._time, timestamp_s, False) != TIME_FAR  # no far stamp
        ):
            self.check_timeouts(now)
        rx = self._by_id.get(arbitration_id, _MISS)
        if rx is _MISS:
            rx = self._resolve(arbitration_id)
        if rx is None or not is_extended:
            self._unknown += 1
            if is_extended:
                self._other_sender(timestamp_s, arbitration_id)
            return None
        h = rx.health
        if not finite:  # no sequence check or timeout could use this time
            h.bad_timestamp += 1
            self._fail(rx, "timestamp %r", timestamp_s)
            return None
        latest = self._time[TG_LATEST]
        verdict = _gate(self._time, timestamp_s, True)
        if verdict == TIME_FAR:
            h.bad_timestamp += 1
            self._fail(rx, "stamped %+.3f s from the frame time", timestamp_s - latest)
            return None
        if verdict == TIME_OK and timestamp_s < latest:
            self._backwards += 1
            self._log.warning(
                "backwards", "frame time went backwards by %.6f s", latest - timestamp_s
            )
        elif verdict != TIME_OK:
            self._steps += 1
            log.warning("frame time stepped %+.3f s", timestamp_s - latest)
            if verdict == TIME_STEP_BACK:
                self.rebase(timestamp_s)
        if len(data) != rx.length:
            h.wrong_dlc += 1
            self._fail(rx, "wrong DLC %d", len(data))
            return None
        receiver = h.receiver
        if receiver is not None:
            status = receiver.check(data, timestamp_s)
            if status > _LAST_ACCEPTED:
                if status is _WRONG_CRC:
                    h.crc_errors += 1
                    self._fail(rx, "E2E CRC error")
                else:
                    h.counter_errors += 1
                    self._fail(rx, "E2E counter %s (%d)", status.name, data[1] & COUNTER_MASK)
                return None
        raw = int.from_bytes(data, "little")
        values = {}
        for name, start, mask, scale, offset, hi in rx.table:
            r = (raw >> start) & mask
            values[name] = r * scale + offset if r <= hi else _NAN
        if rx.general:
            for name, start, mask, scale, offset, lo, hi, sign in rx.general:
                r = (((raw >> start) & mask) ^ sign) - sign
                values[name] = r * scale + offset if lo <= r <= hi else _NAN
        if rx.limits:
            old = h.values
            since = timestamp_s - h.timestamp_s if h.timestamp_s is not None else _NAN
            for name, step in rx.limits:
                if _implausible(values[name], old[name], since, step, rx.period_s):
                    if _reanchored(h.implausible_run):  # the held values are the outlier
                        self._log.warning(
                            (h.name, "reanchored"), "%s: taken after implausible frames", h.name
                        )
                        break
                    h.implausible += 1
                    h.implausible_run += 1
                    self._fail(rx, "implausible %s %.6g -> %.6g", name, old[name], values[name])
                    return None
            h.implausible_run = 0
        h.values = values
        h.timestamp_s = timestamp_s
        h.good_frames += 1
        h.timed_out = False
        window = h.window
        if window.ok() and not h.valid:
            h.valid = True
            self._log.log(logging.INFO, (h.name, "valid"), "%s valid again", h.name)
        return h.name

    def update_message(self, msg: can.Message) -> str | None:
        """:meth:`update` for a python-can message (remote and error frames ignored)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self._ignored += 1
            return None
        return self.update(msg.timestamp, msg.arbitration_id, msg.data, msg.is_extended_id)

    def _other_sender(self, timestamp_s: float, arbitration_id: int) -> None:
        """A frame of a tracked PGN from a source address other than the expected one."""
        rx = self._other.get(arbitration_id)
        if rx is None:
            return
        h = rx.health
        h.other_sender += 1
        h.other_sender_sa = arbitration_id & 0xFF
        finite = timestamp_s - timestamp_s == 0.0
        if finite and _gate(self._time, timestamp_s, False) != TIME_FAR:
            h.other_sender_s = max(h.other_sender_s, timestamp_s)  # a far stamp: counted only
        self._log.warning(
            (h.name, "other sender", h.other_sender_sa),
            "%s: frames from source address %#04x, expected %#04x: foreign, dropped",
            h.name,
            h.other_sender_sa,
            rx.expected_sa,
        )

    def _fail(self, rx: _Rx, reason: str, *args: Any) -> None:
        h = rx.health
        if not h.window.error() and h.valid:
            h.valid = False
            self._log.warning(
                (h.name, "invalid"),
                "%s: %d of the last %d frames failed its checks: invalid",
                h.name,
                h.window.error_count,
                self.window.window_size,
            )
        self._log.warning((h.name, reason), "%s: " + reason + ", frame dropped", h.name, *args)

    def check_timeouts(self, now_s: float) -> list[str]:
        """Mark messages with no good frame for their timeout as stale and invalid.

        ``now_s`` [s] is on the timebase of the frame timestamps (finite).
        Returns the names that timed out in this call; a timed-out message's
        E2E window restarts (``NODATA``).
        """
        if now_s - now_s != 0.0:
            raise DecodeError(f"check_timeouts: time must be finite, got {now_s!r}")
        self._next_check_s = now_s + self._check_period_s
        expired = []
        for rx in self._rx:
            h = rx.health
            if h.timed_out or h.timestamp_s is None:
                continue
            if now_s - h.timestamp_s > rx.timeout_s:
                h.timed_out = True
                h.valid = False
                h.window.reset()
                h.timeouts += 1
                expired.append(h.name)
                self._log.warning(
                    (h.name, "timeout"),
                    "%s: no good frame for %.3f s (timeout %.3f s)",
                    h.name,
                    now_s - h.timestamp_s,
                    rx.timeout_s,
                )
        return expired

    def rebase(self, t: float) -> None:
        """The frames' clock went back to ``t`` [s] (a wall-clock step): bring the
        times the parser keeps (last good frame, last authentic frame, next timeout
        check) back to at most ``t``, so that timeouts keep working; values, health
        and counters stay."""
        self._time[TG_LATEST] = min(self._time[TG_LATEST], t)
        self._next_check_s = min(self._next_check_s, t)
        for rx in self._rx:
            h = rx.health
            if h.timestamp_s is not None:
                h.timestamp_s = min(h.timestamp_s, t)
            if h.receiver is not None:
                h.receiver.rebase(t)
            h.other_sender_s = min(h.other_sender_s, t)

    def reset(self) -> None:
        """Forget all state and counters, as if freshly constructed."""
        self._unknown = 0
        self._ignored = 0
        self._backwards = 0
        self._steps = 0
        self._time = new_gate()
        self._next_check_s = -math.inf
        for rx in self._rx:
            rx.health = self._new_health(rx.layout, rx.timeout_s)
            self.health[rx.layout.name] = rx.health
