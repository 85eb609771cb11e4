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

Every rule of a frame (the time gate, timeouts and recovery, the identifier's match,
DLC, E2E (:mod:`.e2e`), plausibility, the decoding with its not-available and error
values) is one compiled function over the parser's packed state: a few arrays whose
columns are the index constants below (``MI_*``, ``MF_*`` per message, ``SI_*``,
``SF_*`` per signal, ``GI_*``, ``GF_*`` for the parser). :func:`parse_frame` takes one
frame and returns flags (``EV_*``); :class:`FrameParser` calls it one frame at a time
and logs from the flags, and :class:`MessageHealth` reads its message's row; the
analysis loops call the same function over blocks of frames. The payload goes in as
its little-endian int (``int.from_bytes(data, "little", signed=True)``): one shift, a
mask and a range test per signal.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from numba import njit

from service.errors import ConfigError, DatabaseError, DecodeError

from . import j1939
from .database import CanDatabase, MessageLayout
from .e2e import (
    COUNTER_MASK,
    E2E_COUNTER,
    E2E_F_N,
    E2E_I_N,
    E2E_RX_S,
    W_N,
    E2EStateMachine,
    E2EWindowConfig,
    P01Status,
    check_max_delta,
    data_id_register,
    new_e2e_state,
    p01_check,
    window_error,
    window_ok,
    window_reset,
)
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
"""The gate's state, the first TG_N entries of the parser's float state (``GF_*``): the
latest frame time [s] (-inf: none yet), the first far frame's time [s], how many far
frames in a row agree with it [-]."""


@njit(cache=True)
def time_gate(g: np.ndarray, t: float, commit: bool) -> int:
    """The verdict on a frame stamped t [s] (finite), given the gate's state g (TG_N,);
    with ``commit`` the state follows it (without: a query, g unchanged). The one rule
    of the live parser and the analysis loops (the module docstring, "Time")."""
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
def corroborated(g: np.ndarray, t: float) -> float:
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


# ------------------------------------------------------------------ the packed state

(
    MI_VALID,
    MI_TIMED_OUT,
    MI_GOOD,
    MI_DLC,
    MI_CRC,
    MI_COUNTER,
    MI_TIMESTAMP,
    MI_IMPLAUSIBLE,
    MI_IMPLAUSIBLE_RUN,
    MI_TIMEOUTS,
    MI_OTHER_SENDER,
    MI_OTHER_SA,
    MI_INVALIDATED,
    MI_REVALIDATED,
    MI_PGN,
    MI_SA,
    MI_LENGTH,
    MI_E2E,
    MI_CRC_START,
    MI_MAX_DELTA,
    MI_SIG0,
    MI_SIG1,
) = range(E2E_I_N, E2E_I_N + 22)
MI_N: Final = E2E_I_N + 22
"""A message's int row (MI_N,) int64: its E2E state first (:data:`~.e2e.E2E_I_N`
entries, ``E2E_*``); valid (the window is VALID and no timeout), timed out; the counters
of :class:`MessageHealth` (good frames, wrong DLC, CRC errors, counter errors, bad
timestamps, implausible frames, implausible frames in a row, timeouts, frames from
another sender) and the latest other sender's address (-1: none); how often the window
made it invalid and valid (again); then its table: PGN, expected source address (-1:
any), DLC [bytes], E2E protected, the CRC register after its data ID, largest counter
step, its signals' rows [MI_SIG0, MI_SIG1)."""
MF_GOOD_S, MF_TIMEOUT, MF_PERIOD, MF_OTHER_S, MF_SILENT_S = range(E2E_F_N, E2E_F_N + 5)
MF_N: Final = E2E_F_N + 5
"""A message's float row (MF_N,) float64: its E2E state first (``E2E_RX_S``); the time of
its last good frame [s] (NaN: none yet), its timeout [s], its cycle time [s] (inf:
none), the time of the latest frame of its PGN from another sender [s] (-inf: none),
how long it had had no good frame when it last timed out [s]."""
SI_START, SI_MASK, SI_LO, SI_HI, SI_SIGN = range(5)
SI_N: Final = 5
"""A signal's int row (SI_N,) int64: start bit, mask, valid raw range, sign bit (0:
unsigned)."""
SF_SCALE, SF_OFFSET, SF_STEP, SF_VALUE = range(4)
SF_N: Final = 4
"""A signal's float row (SF_N,) float64: scale, offset, the plausibility limit [DBC unit
per cycle] (inf: none), its latest good value [DBC unit] (NaN: missing)."""
GI_UNKNOWN, GI_BACKWARDS, GI_STEPS, GI_MSG, GI_REASON, GI_DETAIL = range(6)
GI_WINDOW: Final = 6
GI_N: Final = GI_WINDOW + W_N
"""The parser's int state (GI_N,) int64: frames of no tracked message, frames stamped
backwards, confirmed steps of the frame time; of the last frame (for the log): its
message's row (-1: none), why it was rejected (``R_*``) and a detail (the DLC, the
:class:`~.e2e.P01Status`, the signal's row); from GI_WINDOW on the E2E_SM's
configuration (:meth:`~.e2e.E2EWindowConfig.array`)."""
GF_NEXT_CHECK, GF_CHECK_PERIOD, GF_LATEST_BEFORE, GF_OLD, GF_NEW = range(TG_N, TG_N + 5)
GF_N: Final = TG_N + 5
"""The parser's float state (GF_N,) float64: the time gate's first (``TG_*``); the next
timeout check [s], the period of those checks [s]; of the last
frame (for the log): the latest frame time before it [s], the implausible signal's old
and new value [DBC unit]."""

EV_TAKEN, EV_REJECTED, EV_INVALID, EV_VALID = 1, 2, 4, 8
EV_BACKWARDS, EV_STEP, EV_STEP_BACK, EV_REANCHORED = 16, 32, 64, 128
EV_TIMEOUTS, EV_UNKNOWN, EV_OTHER_SENDER = 256, 512, 1024
"""Flags of :func:`parse_frame`: the frame updated its message's values; it was rejected
(``GI_REASON``); the message's window made it invalid; valid (again); the frame was
stamped backwards; the frame time stepped (back); the values were taken after
implausible frames (:func:`~.plausibility.reanchored`); a timeout check timed a
message out; a frame of no tracked message; of a tracked PGN from another sender."""
R_TIMESTAMP, R_FAR, R_DLC, R_E2E, R_IMPLAUSIBLE = range(1, 6)
"""Why a frame was rejected (``GI_REASON``): stamped NaN or ±inf, far from the frame
time, wrong DLC, E2E (CRC or counter: detail the status), implausible (detail the
signal's row)."""
_LAST_ACCEPTED: Final = int(P01Status.INITIAL)
_WRONG_CRC: Final = int(P01Status.WRONG_CRC)


@njit(cache=True, inline="always")
def resolve(m_i: np.ndarray, can_id: int) -> int:
    """The row of the tracked message of identifier ``can_id`` (-1: none; -2 - row: a
    frame of that message's PGN from another source address), J1939 style: on the PGN,
    then the expected source address."""
    if not 0 <= can_id <= j1939.ID_MASK:  # wider than 29 bits: no J1939 frame
        return -1
    pgn = j1939.pgn_of(can_id)
    for i in range(m_i.shape[0]):
        if m_i[i, MI_PGN] == pgn:
            if m_i[i, MI_SA] >= 0 and (can_id & 0xFF) != m_i[i, MI_SA]:
                return -2 - i
            return i
    return -1


@njit(cache=True, inline="always")
def decode_signal(raw: int, s_i: np.ndarray, s_f: np.ndarray, s: int) -> float:
    """Signal ``s`` of a payload int ``raw`` [DBC unit]: NaN when its raw value is outside
    its valid range (not available, error, out of range)."""
    sign = s_i[s, SI_SIGN]
    r = (((raw >> s_i[s, SI_START]) & s_i[s, SI_MASK]) ^ sign) - sign
    if s_i[s, SI_LO] <= r <= s_i[s, SI_HI]:
        return r * s_f[s, SF_SCALE] + s_f[s, SF_OFFSET]
    return math.nan


@njit(cache=True, inline="always")
def expire_inputs(m_i: np.ndarray, m_f: np.ndarray, g_f: np.ndarray, now: float) -> int:
    """Time out the messages with no good frame for their timeout at ``now`` [s] (finite):
    stale, invalid, their E2E window restarted (``NODATA``); returns how many [-]."""
    g_f[GF_NEXT_CHECK] = now + g_f[GF_CHECK_PERIOD]
    n = 0
    for i in range(m_i.shape[0]):
        if m_i[i, MI_TIMED_OUT] or math.isnan(m_f[i, MF_GOOD_S]):
            continue
        if now - m_f[i, MF_GOOD_S] > m_f[i, MF_TIMEOUT]:
            m_f[i, MF_SILENT_S] = now - m_f[i, MF_GOOD_S]
            m_i[i, MI_TIMED_OUT] = 1
            m_i[i, MI_VALID] = 0
            window_reset(m_i[i])
            m_i[i, MI_TIMEOUTS] += 1
            n += 1
    return n


@njit(cache=True, inline="always")
def rebase(m_f: np.ndarray, g_f: np.ndarray, t: float) -> None:
    """The frames' clock went back to t [s] (a wall-clock step): the times kept (latest
    frame, next timeout check, each message's last good, authentic and other sender's
    frame) are brought back to at most t; values, health and counters stay."""
    g_f[TG_LATEST] = min(g_f[TG_LATEST], t)
    g_f[GF_NEXT_CHECK] = min(g_f[GF_NEXT_CHECK], t)
    for i in range(m_f.shape[0]):
        if not math.isnan(m_f[i, MF_GOOD_S]):
            m_f[i, MF_GOOD_S] = min(m_f[i, MF_GOOD_S], t)
        m_f[i, E2E_RX_S] = min(m_f[i, E2E_RX_S], t)
        m_f[i, MF_OTHER_S] = min(m_f[i, MF_OTHER_S], t)


@njit(cache=True, inline="always")
def _reject(m_i: np.ndarray, g_i: np.ndarray, i: int, column: int, reason: int, detail: int) -> int:
    """Message ``i``'s frame rejected: counted in ``column``, one failure in its window;
    returns the flags."""
    m_i[i, column] += 1
    g_i[GI_REASON] = reason
    g_i[GI_DETAIL] = detail
    if not window_error(m_i[i], g_i[GI_WINDOW:]) and m_i[i, MI_VALID]:
        m_i[i, MI_VALID] = 0
        m_i[i, MI_INVALIDATED] += 1
        return EV_REJECTED | EV_INVALID
    return EV_REJECTED


@njit(cache=True, inline="always")
def parse_frame(
    m_i: np.ndarray,
    m_f: np.ndarray,
    s_i: np.ndarray,
    s_f: np.ndarray,
    g_i: np.ndarray,
    g_f: np.ndarray,
    t: float,
    can_id: int,
    extended: bool,
    dlc: int,
    raw: int,
) -> int:
    """Take one frame (stamped t [s], identifier ``can_id``, ``dlc`` bytes, payload int
    ``raw``: little-endian, signed, 0 for more than 8 bytes) into the parser's state;
    returns its flags (``EV_*``; ``GI_MSG``: its message's row). The order of the checks:
    timeouts due at its time, identifier, timestamp (finite, :func:`time_gate`), DLC, E2E
    (:func:`~.e2e.p01_check`), plausibility; a failed check leaves the values alone and
    is one failure in the message's E2E window (the module docstring)."""
    flags = 0
    g_i[GI_MSG] = -1
    finite = t - t == 0.0  # False for NaN and ±inf
    far = finite and time_gate(g_f, t, False) == TIME_FAR
    # the corroborated time is at most the stamp: no check due before it is
    now = corroborated(g_f, t) if finite and not far else math.nan
    if now >= g_f[GF_NEXT_CHECK] and expire_inputs(m_i, m_f, g_f, now):
        flags |= EV_TIMEOUTS
    i = resolve(m_i, can_id)
    if i < 0 or not extended:
        g_i[GI_UNKNOWN] += 1
        if i < -1 and extended:
            r = -2 - i
            m_i[r, MI_OTHER_SENDER] += 1
            m_i[r, MI_OTHER_SA] = can_id & 0xFF
            if finite and not far:  # a far stamp: counted only
                m_f[r, MF_OTHER_S] = max(m_f[r, MF_OTHER_S], t)
            g_i[GI_MSG] = r
            flags |= EV_OTHER_SENDER
        return flags | EV_UNKNOWN
    g_i[GI_MSG] = i
    if not finite:  # no sequence check or timeout could use this time
        return flags | _reject(m_i, g_i, i, MI_TIMESTAMP, R_TIMESTAMP, 0)
    latest = g_f[TG_LATEST]
    g_f[GF_LATEST_BEFORE] = latest
    verdict = time_gate(g_f, t, True)
    if verdict == TIME_FAR:
        return flags | _reject(m_i, g_i, i, MI_TIMESTAMP, R_FAR, 0)
    if verdict == TIME_OK and t < latest:
        g_i[GI_BACKWARDS] += 1
        flags |= EV_BACKWARDS
    elif verdict != TIME_OK:
        g_i[GI_STEPS] += 1
        flags |= EV_STEP
        if verdict == TIME_STEP_BACK:
            rebase(m_f, g_f, t)
            flags |= EV_STEP_BACK
    length = m_i[i, MI_LENGTH]
    if dlc != length:
        return flags | _reject(m_i, g_i, i, MI_DLC, R_DLC, dlc)
    if m_i[i, MI_E2E]:
        status = p01_check(
            m_i[i],
            m_f[i],
            raw,
            length,
            m_i[i, MI_CRC_START],
            m_i[i, MI_MAX_DELTA],
            m_f[i, MF_TIMEOUT],  # the silence after which the sequence restarts
            t,
        )
        if status > _LAST_ACCEPTED:
            column = MI_CRC if status == _WRONG_CRC else MI_COUNTER
            return flags | _reject(m_i, g_i, i, column, R_E2E, status)
    since = t - m_f[i, MF_GOOD_S]  # NaN: no good frame yet
    for s in range(m_i[i, MI_SIG0], m_i[i, MI_SIG1]):
        new = decode_signal(raw, s_i, s_f, s)
        old = s_f[s, SF_VALUE]
        if implausible(new, old, since, s_f[s, SF_STEP], m_f[i, MF_PERIOD]):
            if reanchored(m_i[i, MI_IMPLAUSIBLE_RUN]):  # the held values are the outlier
                flags |= EV_REANCHORED
                break
            m_i[i, MI_IMPLAUSIBLE_RUN] += 1
            g_f[GF_OLD] = old
            g_f[GF_NEW] = new
            return flags | _reject(m_i, g_i, i, MI_IMPLAUSIBLE, R_IMPLAUSIBLE, s)
    m_i[i, MI_IMPLAUSIBLE_RUN] = 0
    for s in range(m_i[i, MI_SIG0], m_i[i, MI_SIG1]):
        s_f[s, SF_VALUE] = decode_signal(raw, s_i, s_f, s)
    m_f[i, MF_GOOD_S] = t
    m_i[i, MI_GOOD] += 1
    m_i[i, MI_TIMED_OUT] = 0
    if window_ok(m_i[i], g_i[GI_WINDOW:]) and not m_i[i, MI_VALID]:
        m_i[i, MI_VALID] = 1
        m_i[i, MI_REVALIDATED] += 1
        flags |= EV_VALID
    return flags | EV_TAKEN


log = logging.getLogger(__name__)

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
_COLUMNS: Final = {
    "good_frames": MI_GOOD,
    "wrong_dlc": MI_DLC,
    "crc_errors": MI_CRC,
    "counter_errors": MI_COUNTER,
    "bad_timestamp": MI_TIMESTAMP,
    "implausible": MI_IMPLAUSIBLE,
    "timeouts": MI_TIMEOUTS,
    "other_sender": MI_OTHER_SENDER,
}
"""The counters of :class:`MessageHealth` and :class:`ParserStats` -> their column."""


class MessageHealth:
    """Health and latest values of one input message: a view of its rows in the parser's
    state (read only; the parser's rules change it).

    ``values`` is replaced as a whole by every good frame (never partially updated); a
    missing signal (not available, error, out of range, or no good frame yet) is NaN.
    """

    __slots__ = ("_f", "_i", "_names", "_s_f", "_sig", "_values", "_values_at", "name", "window")

    def __init__(self, parser: FrameParser, row: int, names: tuple[str, ...]) -> None:
        self.name = parser.names[row]
        self._i = parser._m_i[row]
        self._f = parser._m_f[row]
        self._s_f = parser._s_f
        self._sig = slice(int(self._i[MI_SIG0]), int(self._i[MI_SIG1]))
        self._names = names
        self._values: dict[str, float] = {}
        self._values_at = -1
        self.window = E2EStateMachine(parser.window, self._i[:E2E_I_N])
        """The E2E_SM over this message's frame results (every check, not only E2E)."""

    def forget_values(self) -> None:
        """Drop the cached values (the parser's state was reset)."""
        self._values_at = -1

    @property
    def values(self) -> dict[str, float]:
        """Signal name -> latest good value [DBC unit] (NaN if missing); the same dict
        until the next good frame."""
        good = int(self._i[MI_GOOD])
        if good != self._values_at:
            self._values = dict(
                zip(self._names, self._s_f[self._sig, SF_VALUE].tolist(), strict=True)
            )
            self._values_at = good
        return self._values

    @property
    def valid(self) -> bool:
        """The window is ``VALID`` and the message has not timed out."""
        return bool(self._i[MI_VALID])

    @property
    def timed_out(self) -> bool:
        """No good frame for more than the timeout (True until the first one)."""
        return bool(self._i[MI_TIMED_OUT])

    @property
    def timestamp_s(self) -> float | None:
        """Reception time [s] of the last good frame (None: none yet)."""
        t = float(self._f[MF_GOOD_S])
        return None if math.isnan(t) else t

    @property
    def good_frames(self) -> int:
        """Frames that passed every check [-]."""
        return int(self._i[MI_GOOD])

    @property
    def wrong_dlc(self) -> int:
        """Frames of the wrong length [-]."""
        return int(self._i[MI_DLC])

    @property
    def crc_errors(self) -> int:
        """Frames with a failed E2E CRC [-]."""
        return int(self._i[MI_CRC])

    @property
    def counter_errors(self) -> int:
        """Repeated, jumped (more than max delta) or invalid (15) counters [-]."""
        return int(self._i[MI_COUNTER])

    @property
    def bad_timestamp(self) -> int:
        """Frames stamped NaN or ±inf, or far from the frame time (rejected) [-]."""
        return int(self._i[MI_TIMESTAMP])

    @property
    def implausible(self) -> int:
        """Frames with a signal that moved faster than it can (:mod:`.plausibility`) [-]."""
        return int(self._i[MI_IMPLAUSIBLE])

    @property
    def implausible_run(self) -> int:
        """Implausible frames in a row (:func:`~.plausibility.reanchored`) [-]."""
        return int(self._i[MI_IMPLAUSIBLE_RUN])

    @property
    def timeouts(self) -> int:
        """Times the message timed out [-]."""
        return int(self._i[MI_TIMEOUTS])

    @property
    def other_sender(self) -> int:
        """Frames of this message's PGN from another source address (foreign, dropped)."""
        return int(self._i[MI_OTHER_SENDER])

    @property
    def other_sender_s(self) -> float:
        """Reception time [s] of the latest such frame (-inf: none)."""
        return float(self._f[MF_OTHER_S])

    @property
    def other_sender_sa(self) -> int | None:
        """Source address of the latest such frame (None: none)."""
        sa = int(self._i[MI_OTHER_SA])
        return None if sa < 0 else sa

    @property
    def invalidated(self) -> int:
        """Times its E2E window made it invalid [-]."""
        return int(self._i[MI_INVALIDATED])

    @property
    def revalidated(self) -> int:
        """Times it became valid (again) [-]."""
        return int(self._i[MI_REVALIDATED])

    @property
    def frames(self) -> int:
        """Frames of this message received (good or not)."""
        return self.good_frames + self.rejected

    @property
    def rejected(self) -> int:
        """Frames of this message that failed a check [-]."""
        return sum(int(self._i[_COLUMNS[name]]) for name in REJECTIONS)

    @property
    def last_counter(self) -> int | None:
        """E2E counter of the last authentic frame (CRC good, counter 0..14; None: none
        yet, or no E2E)."""
        counter = int(self._i[E2E_COUNTER])
        return None if counter < 0 else counter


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
    :meth:`check_timeouts` from the service's own cycle too. The state is the arrays
    of the module docstring (:attr:`state`), changed in place only.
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
        layouts = [database.message(name) for name in names]
        self._layouts = tuple(layouts)
        self.names = tuple(layout.name for layout in layouts)
        """Names of the tracked messages (the rows of the message state)."""
        n_sig = sum(len(layout.signals) for layout in layouts)
        self._m_i = np.zeros((len(layouts), MI_N), np.int64)
        self._m_f = np.zeros((len(layouts), MF_N), np.float64)
        self._s_i = np.zeros((n_sig, SI_N), np.int64)
        self._s_f = np.zeros((n_sig, SF_N), np.float64)
        self._g_i = np.zeros(GI_N, np.int64)
        self._g_f = np.zeros(GF_N, np.float64)
        sig = 0
        for row, layout in enumerate(layouts):
            sa = source_addresses.get(layout.name, layout.source_address)
            sig = self._compile(row, sig, layout, sa, max_steps.get(layout.name, {}))
        cycles = [layout.cycle_time_s for layout in layouts if layout.cycle_time_s]
        self._g_f[GF_CHECK_PERIOD] = min(cycles) / 2 if cycles else math.inf
        self._g_i[GI_WINDOW:] = self.window.array()
        self._row = {name: row for row, name in enumerate(self.names)}
        self._signals = {
            (layout.name, s.name): int(self._m_i[row, MI_SIG0]) + k
            for row, layout in enumerate(layouts)
            for k, s in enumerate(layout.signals)
        }
        self._signal_names = [signal for _, signal in self._signals]
        """Each signal row's name."""
        self._by_id: dict[int, int] = {}
        self._log = RateLimitedLog(log)
        self.reset()
        self.health: dict[str, MessageHealth] = {
            name: MessageHealth(self, row, layouts[row].signal_names)
            for row, name in enumerate(self.names)
        }
        """Message name -> its health and latest values."""

    def _compile(
        self,
        row: int,
        sig: int,
        layout: MessageLayout,
        expected_sa: int | None,
        max_steps: Mapping[str, float],
    ) -> int:
        """Message ``row``'s table and its signals' from row ``sig`` on; returns the next
        free signal row."""
        unknown = set(max_steps) - set(layout.signal_names)
        if unknown:
            raise DatabaseError(f"max_steps: {layout.name} has no signals {sorted(unknown)}")
        if not all(step > 0 for step in max_steps.values()):
            raise ConfigError(f"max_steps of {layout.name} must be > 0, got {dict(max_steps)}")
        if max_steps and not layout.cycle_time_s:
            raise DatabaseError(f"max_steps: {layout.name} has no cycle time")
        if layout.length > 8:
            raise DatabaseError(f"{layout.name}: {layout.length} bytes, the parser takes 8")
        e2e = layout.e2e
        if e2e is not None:
            check_max_delta(e2e.max_delta)
        cycle = layout.cycle_time_s
        m_i, m_f = self._m_i[row], self._m_f[row]
        m_i[MI_PGN] = layout.pgn
        m_i[MI_SA] = -1 if expected_sa is None else expected_sa
        m_i[MI_LENGTH] = layout.length
        m_i[MI_E2E] = e2e is not None
        m_i[MI_CRC_START] = 0 if e2e is None else data_id_register(e2e.data_id)
        m_i[MI_MAX_DELTA] = 0 if e2e is None else e2e.max_delta
        m_i[MI_SIG0] = sig
        m_i[MI_SIG1] = sig + len(layout.signals)
        m_f[MF_TIMEOUT] = (self.timeout_cycles + 0.5) * cycle if cycle else math.inf
        m_f[MF_PERIOD] = cycle or math.inf
        for s in layout.signals:
            self._s_i[sig] = (
                s.start,
                s.mask,
                s.raw_min,
                s.raw_max,
                1 << (s.length - 1) if s.is_signed else 0,
            )
            self._s_f[sig, :SF_VALUE] = (s.scale, s.offset, max_steps.get(s.name, math.inf))
            sig += 1
        return sig

    # ------------------------------------------------------------------ status

    @property
    def state(self) -> tuple[np.ndarray, ...]:
        """The packed state (m_i, m_f, s_i, s_f, g_i, g_f) that :func:`parse_frame` takes
        (the module docstring; the analysis loops and the cycle assembler pass it on)."""
        return self._m_i, self._m_f, self._s_i, self._s_f, self._g_i, self._g_f

    def row(self, name: str) -> int:
        """The row of tracked message ``name`` in the message state."""
        try:
            return self._row[name]
        except KeyError:
            raise DatabaseError(f"message {name!r} is not tracked") from None

    def signal_row(self, message: str, signal: str) -> int:
        """The row of ``signal`` of tracked message ``message`` in the signal state."""
        try:
            return self._signals[(message, signal)]
        except KeyError:
            raise DatabaseError(f"signal {message}.{signal} is not tracked") from None

    @property
    def valid(self) -> bool:
        """True when every tracked message is valid (opendbc's ``can_valid``)."""
        return bool(self._m_i[:, MI_VALID].all())

    @property
    def values(self) -> dict[str, dict[str, float]]:
        """Message name -> signal name -> latest good value [DBC unit] (NaN if missing).

        Each message's dict is replaced, never modified, by a good frame.
        """
        return {name: h.values for name, h in self.health.items()}

    @property
    def stats(self) -> ParserStats:
        """Counters over all frames so far."""
        per = {name: int(self._m_i[:, c].sum()) for name, c in _COLUMNS.items()}
        unknown = int(self._g_i[GI_UNKNOWN])
        return ParserStats(
            frames=per["good_frames"] + sum(per[n] for n in REJECTIONS) + unknown + self._ignored,
            decoded=per["good_frames"],
            unknown_id=unknown,
            wrong_dlc=per["wrong_dlc"],
            crc_errors=per["crc_errors"],
            counter_errors=per["counter_errors"],
            bad_timestamp=per["bad_timestamp"],
            implausible=per["implausible"],
            other_sender=per["other_sender"],
            time_backwards=int(self._g_i[GI_BACKWARDS]),
            time_steps=int(self._g_i[GI_STEPS]),
            timeouts=per["timeouts"],
            ignored=self._ignored,
        )

    def frame_time(self, t: float) -> float:
        """The clocks' time [s] of a frame stamped t [s] (finite) arriving now, by
        :func:`corroborated`; a query, nothing changes."""
        return float(corroborated(self._g_f, t))

    def time_verdict(self, t: float) -> int:
        """What :meth:`update` would make of a frame stamped t [s] (finite), by
        :func:`time_gate` (``TIME_*``); a query, nothing changes."""
        return int(time_gate(self._g_f, t, False))

    @property
    def check_period_s(self) -> float:
        """Frame time between the timeout checks made inside :meth:`update` [s]."""
        return float(self._g_f[GF_CHECK_PERIOD])

    def timeout_s(self, name: str) -> float:
        """No good frame of message ``name`` for this long = timed out [s]."""
        return float(self._m_f[self.row(name), MF_TIMEOUT])

    def expected_source_address(self, name: str) -> int | None:
        """The source address a frame of ``name`` must carry (None: any)."""
        sa = int(self._m_i[self.row(name), MI_SA])
        return None if sa < 0 else sa

    def max_step(self, name: str, signal: str) -> float:
        """The largest change of ``signal`` of ``name`` in one cycle [DBC unit] (inf:
        not checked)."""
        return float(self._s_f[self.signal_row(name, signal), SF_STEP])

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can / SocketCAN receive filters that pass only tracked PGNs.

        Each filter matches the PGN with the priority and the source address masked:
        the expected source address is checked in :meth:`update`, so that frames of
        an input's PGN from another sender are seen, counted and reported.
        """
        filters: list[dict[str, int | bool]] = []
        for layout in self._layouts:
            pdu1 = ((layout.pgn >> 8) & 0xFF) < j1939.PDU2_MIN_PF
            mask = 0x03FF0000 if pdu1 else 0x03FFFF00
            filters.append({"can_id": layout.frame_id & mask, "can_mask": mask, "extended": True})
        return filters

    # ---------------------------------------------------------------- receive

    def message_of(self, arbitration_id: int, is_extended: bool = True) -> str | None:
        """The tracked message a frame with this identifier belongs to (None: foreign)."""
        row = self._by_id.get(arbitration_id)
        if row is None:
            row = int(resolve(self._m_i, arbitration_id))
            if len(self._by_id) < _ID_CACHE_MAX:
                self._by_id[arbitration_id] = row
        return self.names[row] if row >= 0 and is_extended else None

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
        By :func:`parse_frame`, compiled; this logs from its flags.
        """
        n = len(data)
        flags = parse_frame(
            self._m_i,
            self._m_f,
            self._s_i,
            self._s_f,
            self._g_i,
            self._g_f,
            float(timestamp_s),
            arbitration_id,
            bool(is_extended),
            n,
            int.from_bytes(data, "little", signed=True) if n <= 8 else 0,
        )
        if flags == EV_TAKEN:
            return self.names[self._g_i[GI_MSG]]
        return self.report(flags, timestamp_s, data)

    def report(self, flags: int, t: float, data: bytes) -> str | None:
        """Log what :func:`parse_frame` flagged for a frame stamped t [s] with payload
        ``data`` (rate limited); returns its message's name if it updated values."""
        if flags & EV_TIMEOUTS:
            self._report_timeouts()
        row = int(self._g_i[GI_MSG])
        if flags & EV_OTHER_SENDER:
            h = self.health[self.names[row]]
            self._log.warning(
                (h.name, "other sender", h.other_sender_sa),
                "%s: frames from source address %#04x, expected %#04x: foreign, dropped",
                h.name,
                h.other_sender_sa,
                self._m_i[row, MI_SA],
            )
        if row < 0 or flags & EV_UNKNOWN:
            return None
        name = self.names[row]
        latest = float(self._g_f[GF_LATEST_BEFORE])
        if flags & EV_BACKWARDS:
            self._log.warning("backwards", "frame time went backwards by %.6f s", latest - t)
        if flags & EV_STEP:
            log.warning("frame time stepped %+.3f s", t - latest)
        if flags & EV_REANCHORED:
            self._log.warning((name, "reanchored"), "%s: taken after implausible frames", name)
        if flags & EV_VALID:
            self._log.log(logging.INFO, (name, "valid"), "%s valid again", name)
        if flags & EV_REJECTED:
            self._report_rejected(flags, name, t, data)
            return None
        return name

    def _report_rejected(self, flags: int, name: str, t: float, data: bytes) -> None:
        h = self.health[name]
        if flags & EV_INVALID:
            self._log.warning(
                (name, "invalid"),
                "%s: %d of the last %d frames failed its checks: invalid",
                name,
                h.window.error_count,
                self.window.window_size,
            )
        reason, detail = int(self._g_i[GI_REASON]), int(self._g_i[GI_DETAIL])
        args: tuple[Any, ...]
        if reason == R_TIMESTAMP:
            why, args = "timestamp %r", (t,)
        elif reason == R_FAR:
            why, args = "stamped %+.3f s from the frame time", (t - self._g_f[GF_LATEST_BEFORE],)
        elif reason == R_DLC:
            why, args = "wrong DLC %d", (detail,)
        elif reason == R_E2E and detail == _WRONG_CRC:
            why, args = "E2E CRC error", ()
        elif reason == R_E2E:
            why, args = "E2E counter %s (%d)", (P01Status(detail).name, data[1] & COUNTER_MASK)
        else:
            why = "implausible %s %.6g -> %.6g"
            args = (self._signal_names[detail], self._g_f[GF_OLD], self._g_f[GF_NEW])
        self._log.warning((name, why), "%s: " + why + ", frame dropped", name, *args)

    def _report_timeouts(self) -> list[str]:
        """Log the messages a timeout check timed out since the last report; their names."""
        expired = []
        for row, name in enumerate(self.names):
            n = int(self._m_i[row, MI_TIMEOUTS])
            if n != self._timeouts[row]:
                self._timeouts[row] = n
                expired.append(name)
                self._log.warning(
                    (name, "timeout"),
                    "%s: no good frame for %.3f s (timeout %.3f s)",
                    name,
                    self._m_f[row, MF_SILENT_S],
                    self._m_f[row, MF_TIMEOUT],
                )
        return expired

    def update_message(self, msg: can.Message) -> str | None:
        """:meth:`update` for a python-can message (remote and error frames ignored)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self._ignored += 1
            return None
        return self.update(msg.timestamp, msg.arbitration_id, msg.data, msg.is_extended_id)

    def check_timeouts(self, now_s: float) -> list[str]:
        """Mark messages with no good frame for their timeout as stale and invalid
        (:func:`expire_inputs`).

        ``now_s`` [s] is on the timebase of the frame timestamps (finite).
        Returns the names that timed out since the last report (in this call); a
        timed-out message's E2E window restarts (``NODATA``).
        """
        if now_s - now_s != 0.0:
            raise DecodeError(f"check_timeouts: time must be finite, got {now_s!r}")
        if expire_inputs(self._m_i, self._m_f, self._g_f, float(now_s)):
            return self._report_timeouts()
        return []

    def rebase(self, t: float) -> None:
        """The frames' clock went back to ``t`` [s] (a wall-clock step), by
        :func:`rebase`: timeouts keep working; values, health and counters stay."""
        rebase(self._m_f, self._g_f, float(t))

    def reset(self) -> None:
        """Forget all state and counters, as if freshly constructed (in place: the
        health views stay)."""
        self._ignored = 0
        self._m_i[:, :MI_PGN] = 0
        e_i, e_f = new_e2e_state(len(self.names))
        self._m_i[:, :E2E_I_N] = e_i
        self._m_i[:, MI_TIMED_OUT] = 1
        self._m_i[:, MI_OTHER_SA] = -1
        self._m_f[:, :E2E_F_N] = e_f
        self._m_f[:, MF_GOOD_S] = math.nan
        self._m_f[:, MF_OTHER_S] = -math.inf
        self._m_f[:, MF_SILENT_S] = math.nan
        self._s_f[:, SF_VALUE] = math.nan
        self._g_i[:GI_WINDOW] = 0
        self._g_i[GI_MSG] = -1
        period = self._g_f[GF_CHECK_PERIOD]
        self._g_f[:] = math.nan
        self._g_f[TG_LATEST] = self._g_f[GF_NEXT_CHECK] = -math.inf
        self._g_f[TG_AGREED] = 0.0
        self._g_f[GF_CHECK_PERIOD] = period
        self._timeouts = [0] * len(self.names)
        """Each message's timeouts when last reported [-]."""
        for health in getattr(self, "health", {}).values():  # none yet while constructing
            health.forget_values()
