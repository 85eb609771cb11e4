"""The live decode path: one frame at a time, with E2E and health checks.

:class:`FrameParser` is modelled on opendbc's ``CANParser``: it tracks the
health of every input message (E2E CRC and counter, DLC, timeout from the
expected period, recovery after a run of good frames), exposes one ``valid``
flag, and a frame that fails any check never touches the decoded values.

Frames are matched J1939 style: on the PGN (priority and source address
masked) and then on the expected source address, which defaults to the DBC's
and can be changed (or set to ``None`` to accept any) per message.

The hot path is generic, driven by the tables of :mod:`.database`: one
``int.from_bytes`` of the payload, then a shift, a mask and a range test per
signal. It is faster than cantools' ``Message.decode`` alone (see
:func:`service.can.bench.bench_decode`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

from service.errors import DatabaseError

from . import j1939
from .database import CanDatabase, MessageLayout
from .e2e import COUNTER_MODULO, crc_function

if TYPE_CHECKING:  # pragma: no cover
    import can

log = logging.getLogger(__name__)

_NAN: Final = math.nan
_MISS: Final = object()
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


@dataclass(slots=True)
class MessageHealth:
    """Health and latest values of one input message.

    ``values`` is replaced as a whole by every good frame (never partially
    updated); a missing signal (not available, error, out of range, or no good
    frame yet) is NaN.
    """

    name: str
    values: dict[str, float]
    valid: bool = False
    """True after ``recovery_frames`` good frames in a row, until a failed check
    or a timeout."""
    timed_out: bool = True
    """No good frame for more than the timeout (True until the first one)."""
    timestamp_s: float | None = None
    """Reception time [s] of the last good frame."""
    good_frames: int = 0
    wrong_dlc: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    """Repeated, jumped (more than max delta) or invalid (15) counters."""
    timeouts: int = 0
    ok_run: int = 0
    """Good frames in a row since the last failure or timeout."""
    last_counter: int | None = None
    """E2E counter of the last authentic frame (CRC good, counter 0..14)."""
    last_authentic_s: float = -math.inf
    """Reception time [s] of the last authentic frame."""

    @property
    def frames(self) -> int:
        """Frames of this message received (good or not)."""
        return self.good_frames + self.wrong_dlc + self.crc_errors + self.counter_errors


@dataclass(frozen=True, slots=True)
class ParserStats:
    """Counters over all frames given to :meth:`FrameParser.update` (a snapshot)."""

    frames: int = 0
    decoded: int = 0
    """Frames that passed every check and updated the values."""
    unknown_id: int = 0
    """Frames of no tracked message (other PGN, other source address, 11-bit)."""
    wrong_dlc: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    timeouts: int = 0
    ignored: int = 0
    """Remote and error frames (python-can messages only)."""

    @property
    def dropped(self) -> int:
        """Frames that did not update any values."""
        return self.frames - self.decoded - self.ignored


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
    crc: Any
    e2e: bool
    max_delta: int
    length: int
    """Expected DLC [bytes]."""
    timeout_s: float
    """No good frame for this long [s] = timed out."""
    reset_gap_s: float
    """No authentic frame for this long [s] = restart the counter sequence."""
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
        ``None`` as a value accepts any source address.
    timeout_cycles:
        A message is stale after this many missed cycles: no good frame for
        ``(timeout_cycles + 0.5) * cycle_time`` [s] (the half cycle absorbs
        jitter of the last expected frame).
    recovery_frames:
        Good frames in a row that make a message valid, at start and after a
        failed check or a timeout.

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
        timeout_cycles: float = 3,
        recovery_frames: int = 3,
    ) -> None:
        if recovery_frames < 1:
            raise ValueError(f"recovery_frames must be >= 1, got {recovery_frames}")
        if timeout_cycles <= 0:
            raise ValueError(f"timeout_cycles must be > 0, got {timeout_cycles}")
        self.database = database
        self.recovery_frames = recovery_frames
        self.timeout_cycles = timeout_cycles
        names = tuple(messages) if messages is not None else database.names
        source_addresses = dict(source_addresses or {})
        unknown = set(source_addresses) - set(names)
        if unknown:
            raise DatabaseError(f"source_addresses for untracked messages: {sorted(unknown)}")
        self._unknown = 0
        self._ignored = 0
        self.health: dict[str, MessageHealth] = {}
        """Message name -> its health and latest values."""
        self._by_pgn: dict[int, _Rx] = {}
        self._by_id: dict[int, _Rx | None] = {}
        self._rx: list[_Rx] = []
        for name in names:
            layout = database.message(name)
            rx = self._compile(layout, source_addresses.get(name, layout.source_address))
            self._rx.append(rx)
            self._by_pgn[layout.pgn] = rx
            self.health[name] = rx.health
        cycles = [rx.layout.cycle_time_s for rx in self._rx if rx.layout.cycle_time_s]
        self._check_period_s = min(cycles) / 2 if cycles else math.inf
        self._next_check_s = -math.inf
        self._log = RateLimitedLog(log)

    def _compile(self, layout: MessageLayout, expected_sa: int | None) -> _Rx:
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
        names = layout.signal_names
        return _Rx(
            layout=layout,
            health=MessageHealth(name=layout.name, values=dict.fromkeys(names, _NAN)),
            expected_sa=expected_sa,
            table=tuple(table),
            general=tuple(general),
            crc=crc_function(layout.e2e.data_id, layout.length) if layout.e2e else None,
            e2e=layout.e2e is not None,
            max_delta=layout.e2e.max_delta if layout.e2e else 0,
            length=layout.length,
            timeout_s=timeout_s,
            reset_gap_s=timeout_s,
            names=names,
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
        hs = [rx.health for rx in self._rx]
        decoded = sum(h.good_frames for h in hs)
        dropped = sum(h.wrong_dlc + h.crc_errors + h.counter_errors for h in hs)
        return ParserStats(
            frames=decoded + dropped + self._unknown + self._ignored,
            decoded=decoded,
            unknown_id=self._unknown,
            wrong_dlc=sum(h.wrong_dlc for h in hs),
            crc_errors=sum(h.crc_errors for h in hs),
            counter_errors=sum(h.counter_errors for h in hs),
            timeouts=sum(h.timeouts for h in hs),
            ignored=self._ignored,
        )

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the tracked messages."""
        return tuple(rx.layout.name for rx in self._rx)

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can / SocketCAN receive filters that pass only tracked frames.

        Each filter matches the PGN (priority masked) and, where one is
        expected, the source address.
        """
        filters: list[dict[str, int | bool]] = []
        for rx in self._rx:
            layout = rx.layout
            pdu1 = ((layout.pgn >> 8) & 0xFF) < j1939.PDU2_MIN_PF
            mask = 0x03FF0000 if pdu1 else 0x03FFFF00
            can_id = layout.frame_id & mask
            if rx.expected_sa is not None:
                mask |= 0xFF
                can_id |= rx.expected_sa
            filters.append({"can_id": can_id, "can_mask": mask, "extended": True})
        return filters

    # ---------------------------------------------------------------- receive

    def _resolve(self, arbitration_id: int) -> _Rx | None:
        rx = self._by_pgn.get(j1939.pgn_of(arbitration_id))
        sa = arbitration_id & 0xFF
        if rx is not None and rx.expected_sa is not None and sa != rx.expected_sa:
            rx = None
        if len(self._by_id) < _ID_CACHE_MAX:
            self._by_id[arbitration_id] = rx
        return rx

    def update(
        self, timestamp_s: float, arbitration_id: int, data: bytes, is_extended: bool = True
    ) -> str | None:
        """Take one received frame; return the message name if it updated values.

        ``timestamp_s`` is the reception time [s] (one monotonic timebase),
        ``arbitration_id`` the 29-bit identifier, ``data`` the payload.
        Frames of untracked messages, with a wrong DLC, a failed CRC or a bad
        counter are counted and dropped (None).
        """
        if timestamp_s >= self._next_check_s:
            self.check_timeouts(timestamp_s)
        rx = self._by_id.get(arbitration_id, _MISS)
        if rx is _MISS:
            rx = self._resolve(arbitration_id)
        if rx is None or not is_extended:
            self._unknown += 1
            return None
        h = rx.health
        if len(data) != rx.length:
            h.wrong_dlc += 1
            self._fail(rx, "wrong DLC %d", len(data))
            return None
        if rx.e2e:
            if rx.crc(data) != data[0]:
                h.crc_errors += 1
                self._fail(rx, "E2E CRC error")
                return None
            counter = data[1] & 0x0F
            if counter >= COUNTER_MODULO:
                h.counter_errors += 1
                self._fail(rx, "E2E counter %d invalid", counter)
                return None
            previous = h.last_counter
            gap = timestamp_s - h.last_authentic_s
            h.last_counter = counter
            h.last_authentic_s = timestamp_s
            if previous is not None and gap <= rx.reset_gap_s:
                delta = (counter - previous) % COUNTER_MODULO
                if delta == 0 or delta > rx.max_delta:
                    h.counter_errors += 1
                    self._fail(rx, "E2E counter %d after %d", counter, previous)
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
        h.values = values
        h.timestamp_s = timestamp_s
        h.good_frames += 1
        if not h.valid:
            h.timed_out = False
            h.ok_run += 1
            if h.ok_run >= self.recovery_frames:
                h.valid = True
                self._log.log(logging.INFO, (h.name, "valid"), "%s valid again", h.name)
        return h.name

    def update_message(self, msg: can.Message) -> str | None:
        """:meth:`update` for a python-can message (remote and error frames ignored)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self._ignored += 1
            return None
        return self.update(msg.timestamp, msg.arbitration_id, msg.data, msg.is_extended_id)

    def _fail(self, rx: _Rx, reason: str, *args: Any) -> None:
        h = rx.health
        h.ok_run = 0
        if h.valid:
            h.valid = False
        self._log.warning((h.name, reason), "%s: " + reason + ", frame dropped", h.name, *args)

    def check_timeouts(self, now_s: float) -> list[str]:
        """Mark messages with no good frame for their timeout as stale and invalid.

        ``now_s`` [s] is on the timebase of the frame timestamps. Returns the
        names that timed out in this call.
        """
        self._next_check_s = now_s + self._check_period_s
        expired = []
        for rx in self._rx:
            h = rx.health
            if h.timed_out or h.timestamp_s is None:
                continue
            if now_s - h.timestamp_s > rx.timeout_s:
                h.timed_out = True
                h.valid = False
                h.ok_run = 0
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

    def reset(self) -> None:
        """Forget all state and counters, as if freshly constructed."""
        self._unknown = 0
        self._ignored = 0
        self._next_check_s = -math.inf
        for rx in self._rx:
            rx.health = MessageHealth(name=rx.layout.name, values=dict.fromkeys(rx.names, _NAN))
            self.health[rx.layout.name] = rx.health
