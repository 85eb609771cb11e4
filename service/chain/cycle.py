"""The service's cycle loop: frames in, one closed sensor cycle (a measurement) out.

The live service, ``eval`` (through :func:`sim.sensed.simulate`) and ``analyze``
all turn frames into estimator cycles here, with the same rules.

**Cycles.** The 10 ms input messages (those whose DBC cycle time is ``cycle_s``:
SuspensionLevelTractor, SuspensionLevelTrailer, BodyMotion, VDC2) make up one
sensor cycle. :class:`CycleAssembler` opens a cycle with the first such frame
after the last close (its timestamp is the cycle's *opening time*) and closes it

* ``"complete"``: when every one of them has delivered a frame since the last
  close (a good frame or one the parser rejected: a rejected frame is a lost
  frame, it still marks its message as heard from in this cycle); the
  measurement is read after that frame was taken, at its time (frame time,
  below);
* ``"next"``: when a message delivers a second frame before the others have
  delivered one: the open cycle is closed first, its measurement read at the
  new frame's time *before* the frame is taken; the frame then opens the next
  cycle;
* ``"deadline"``: by :meth:`CycleAssembler.expire` once ``now`` is past the
  opening time + ``deadline_s``; the measurement is read at exactly opening
  time + ``deadline_s``, whatever ``now`` is.

Frames of other tracked messages (CCVS1, 100 ms) and foreign frames only go to
the parser; frames stamped NaN or ±inf, or far from the frame time
(:func:`service.can.parser.time_gate`), go to the parser (which rejects and counts
them) and take no part in the cycle logic, nor does their time expire a cycle.
Everything depends on the frame sequence and its timestamps only, never on when
the code runs.

**Clock policy.** There are two clocks, never mixed:

* *frame time*: the receive timestamps of the frames, each as
  :meth:`~service.can.parser.FrameParser.frame_time` gives it (at most 20 ms after
  the latest stamp before it: one frame stamped ahead moves no clock alone). The
  parser's timeouts run on it, measurements are stamped with it, and the
  estimator's dt comes from it through the sensor cycle (:func:`estimator_step`):
  the estimator keeps its own time c_k, which moves in whole sensor cycles,
  ``dt = cycle_s × round((o_k − c_{k−1}) / cycle_s)`` with o_k the opening time of
  cycle k (its first frame's stamp, but no later than the cycle closes; the first
  cycle has dt = ``cycle_s``), and then moves a tenth of the way to o_k
  (:data:`FOLLOW_GAIN`: it follows the sensors' phase and the drift of their
  clocks, not their jitter). Jitter below half a cycle gives exactly 0.01 s, a
  lost cycle 0.02 s, a gap its length in whole cycles, and a replay of the same
  frames at another wall time gives identical results. A cycle that opens no more
  than half a cycle after the estimator's time gets no step (dt 0): it is
  *merged*, counted and not returned, its frames' values read by the next cycle.
  So no input, however fast it comes (a babbling sender, a flood of copies, a
  sender's burst after a stall), makes the estimator's time run ahead of the
  frames'. A cycle that opens more than a cycle *before* the estimator's time
  (which no flood or burst does) means the frames' clock went back, by a step of
  any size: the estimator's time starts again there, with one cycle's step.
  Opening times, not closing times, so that a cycle closed by its deadline does
  not look a cycle longer than one closed complete.
* *monotonic time*: the live service's deadlines (``time.monotonic``). The
  service converts a monotonic deadline to frame time (offset of the last
  frame's timestamp against its monotonic arrival) and calls
  :meth:`CycleAssembler.expire` with it; offline, :func:`replay` calls
  ``expire`` at the next frame's time before feeding it. Both give the same
  cycles.

**One definition.** Each rule (opening, closing each way, the estimator's step, the
measurement) is one compiled function over the parser's packed state
(:attr:`~service.can.parser.FrameParser.state`) and the assembler's (``CI_*``,
``CF_*``, the closed cycles' rows ``OUT_*``): :func:`take_frame` and
:func:`expire_cycle` take one frame or one deadline; :class:`CycleAssembler` calls
them and logs from their flags, and the analysis loops call :func:`take_frame` (as
:func:`replay` does) over blocks of frames.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from numba import njit

from service.can.parser import (
    EV_STEP_BACK,
    EV_TAKEN,
    EV_TIMEOUTS,
    MI_VALID,
    SF_VALUE,
    TIME_FAR,
    TIME_STEP_BACK,
    FrameParser,
    RateLimitedLog,
    corroborated,
    expire_inputs,
    parse_frame,
    resolve,
    time_gate,
)
from service.errors import ConfigError
from service.estimation.estimator import MOTION_INPUTS, NOMINAL_CYCLE_S, Measurement
from service.estimation.inputs import (
    AY_SIGNAL,
    INPUT_MESSAGES,
    KMH_PER_MS,
    Q_SIGNALS,
    SPEED_SIGNAL,
)
from service.jit import plain

CYCLE_S: Final = NOMINAL_CYCLE_S
"""The sensor cycle of the level, body-motion and VDC2 frames [s] (CAN.md)."""
DEADLINE_S: Final = 0.008
"""Default time after a cycle's first frame at which it is closed incomplete [s]."""

_log = RateLimitedLog(logging.getLogger(__name__))

ClosedBy = Literal["complete", "next", "deadline"]
CLOSED_BY: Final[tuple[ClosedBy, ...]] = ("complete", "next", "deadline")
"""``OUT_BY`` code -> ``Cycle.closed_by``."""
CLOSED_COMPLETE, CLOSED_NEXT, CLOSED_DEADLINE = range(3)

FOLLOW_GAIN: Final = 0.1
"""After its step, the estimator's time moves this fraction of the way to the cycle's
opening time [-]: it follows a sender's phase (after a gap, a clock's drift) within a
few cycles, while a flood that opens a cycle with every frame barely moves it
(tests/test_cycle.py holds how little)."""


@njit(cache=True)
def estimator_step(opened_s: float, clock_s: float, cycle_s: float) -> tuple[float, float]:
    """The estimator's (dt [s], new time [s]) for a cycle opened at ``opened_s`` [s],
    given its time ``clock_s`` [s] (NaN: no cycle yet); dt 0: the cycle is merged
    and the time stays. An opening more than a cycle before the estimator's time (the
    frames' clock went back: a flood or a burst opens no cycle that far back) starts
    the time anew there (the module docstring)."""
    if math.isnan(clock_s) or opened_s < clock_s - cycle_s:
        return cycle_s, opened_s
    n = round((opened_s - clock_s) / cycle_s)  # half to even, compiled or not
    if n < 1:
        return 0.0, clock_s
    grid = clock_s + n * cycle_s
    return n * cycle_s, grid + FOLLOW_GAIN * (opened_s - grid)


# ------------------------------------------------------------------ the packed state

N_Q: Final = len(Q_SIGNALS)
N_INPUTS: Final = len(INPUT_MESSAGES)
SLOT_AY, SLOT_SPEED = N_Q, N_Q + 1
N_SLOTS: Final = N_Q + 2
"""The signals a measurement reads: q1..q6, z, θ (:data:`~service.estimation.inputs.Q_SIGNALS`),
then a_y and the speed."""
CI_HEARD, CI_MEMBERS, CI_NEEDS, CI_ROWS, CI_MERGED, CI_RESTART = range(6)
CI_CLOSED: Final = 6
CI_INPUTS: Final = CI_CLOSED + len(CLOSED_BY)
CI_SLOTS: Final = CI_INPUTS + N_INPUTS
CI_N: Final = CI_SLOTS + N_SLOTS
"""The assembler's int state (CI_N,) int64: bits (by message row) of the cycle messages
heard from in the open cycle, of all cycle messages, of the messages the estimator
needs; cycles closed by the latest call (rows ``OUT_*``), cycles merged, 1 when the
frames' clock stepped back since the last closed cycle (the next one restarts the
estimation: :attr:`Cycle.restart`); from CI_CLOSED
on the cycles closed each way (``CLOSED_*``); from CI_INPUTS the message rows of
:data:`~service.estimation.inputs.INPUT_MESSAGES` (-1: untracked); from CI_SLOTS the signal rows of
the measurement's signals (-1: untracked)."""
OUT_T, OUT_DT, OUT_OPENED, OUT_BY, OUT_AY, OUT_SPEED, OUT_FRESH, OUT_RESTART = range(8)
OUT_INPUTS: Final = 8
OUT_Q: Final = OUT_INPUTS + N_INPUTS
OUT_N: Final = OUT_Q + N_Q
"""A closed cycle's row (OUT_N,) float64: measurement time [s], dt [s], opening time
[s], how it closed (``CLOSED_*``), a_y [m/s²], speed [m/s], fresh (1/0), restart (1/0:
:attr:`Cycle.restart`), from OUT_INPUTS
each input message's validity (1/0), from OUT_Q q [m, m, rad] (NaN: missing)."""
CF_OPENED, CF_CLOCK, CF_DEADLINE, CF_CYCLE = range(4)
CF_OUT: Final = 4
MAX_ROWS: Final = 2
CF_N: Final = CF_OUT + MAX_ROWS * OUT_N
"""The assembler's float state (CF_N,) float64: the open cycle's opening time [s] (NaN:
none open), the estimator's time [s] (NaN: no cycle yet), the deadline [s], the sensor
cycle [s], from CF_OUT the rows of the cycles closed by the latest call
(:data:`MAX_ROWS`: a deadline, then a frame)."""
_FACTORS: Final = np.array([k for _, _, k in Q_SIGNALS], np.float64)
"""q's signals: DBC unit -> m, rad."""
CY_CLOSED, CY_MERGED = 1 << 12, 1 << 13
"""Flags of the assembler's functions (besides the parser's ``EV_*``): a cycle closed
(``CI_ROWS`` of them), a cycle merged."""


@njit(cache=True, inline="always")
def read_measurement(m_i: np.ndarray, s_f: np.ndarray, c_i: np.ndarray, out: np.ndarray) -> None:
    """The measurement of the parser's state into a closed cycle's row ``out`` (OUT_N,):
    q, a_y, speed, fresh (every needed message valid), each input's validity."""
    for j in range(N_Q):
        s = c_i[CI_SLOTS + j]
        out[OUT_Q + j] = s_f[s, SF_VALUE] * _FACTORS[j] if s >= 0 else math.nan
    s = c_i[CI_SLOTS + SLOT_AY]
    out[OUT_AY] = s_f[s, SF_VALUE] if s >= 0 else math.nan
    s = c_i[CI_SLOTS + SLOT_SPEED]
    out[OUT_SPEED] = s_f[s, SF_VALUE] / KMH_PER_MS if s >= 0 else math.nan
    fresh = True
    for i in range(m_i.shape[0]):
        if (c_i[CI_NEEDS] >> i) & 1 and not m_i[i, MI_VALID]:
            fresh = False
    out[OUT_FRESH] = fresh
    for j in range(N_INPUTS):
        r = c_i[CI_INPUTS + j]
        out[OUT_INPUTS + j] = r >= 0 and m_i[r, MI_VALID] != 0


@njit(cache=True, inline="always")
def _close(
    m_i: np.ndarray,
    m_f: np.ndarray,
    s_f: np.ndarray,
    g_f: np.ndarray,
    c_i: np.ndarray,
    c_f: np.ndarray,
    opened: float,
    t: float,
    closed_by: int,
) -> int:
    """Close the cycle opened at ``opened`` [s], its measurement read at t [s] (timeouts
    checked at t first) into the next row; merged (no row) when the estimator's step is
    0. Its opening time is no later than t: one first frame stamped ahead does not move
    the cycle (nor the estimator's time). Returns the flags."""
    opened = min(opened, t)
    dt, c_f[CF_CLOCK] = estimator_step(opened, c_f[CF_CLOCK], c_f[CF_CYCLE])
    c_f[CF_OPENED] = math.nan
    c_i[CI_HEARD] = 0
    c_i[CI_CLOSED + closed_by] += 1
    if dt == 0.0:
        c_i[CI_MERGED] += 1
        return CY_MERGED
    flags = CY_CLOSED
    if expire_inputs(m_i, m_f, g_f, t):
        flags |= EV_TIMEOUTS
    a = CF_OUT + c_i[CI_ROWS] * OUT_N
    out = c_f[a : a + OUT_N]
    c_i[CI_ROWS] += 1
    read_measurement(m_i, s_f, c_i, out)
    out[OUT_T] = t
    out[OUT_DT] = dt
    out[OUT_OPENED] = opened
    out[OUT_BY] = closed_by
    out[OUT_RESTART] = c_i[CI_RESTART]
    c_i[CI_RESTART] = 0
    return flags


@njit(cache=True)
def expired(now: float, opened: float, deadline_s: float) -> bool:
    """A cycle opened at ``opened`` [s] (NaN: none open) is past its deadline at ``now``
    [s]."""
    return now > opened + deadline_s  # False for NaN


@njit(cache=True, inline="always")
def expire_cycle(
    m_i: np.ndarray,
    m_f: np.ndarray,
    s_f: np.ndarray,
    g_f: np.ndarray,
    c_i: np.ndarray,
    c_f: np.ndarray,
    now: float,
) -> int:
    """Close the open cycle if ``now`` [s] (frame time) is past its opening time + the
    deadline; its measurement is read at opening time + deadline. Returns the flags;
    the closed cycle, if any, is row 0."""
    c_i[CI_ROWS] = 0
    opened = c_f[CF_OPENED]
    if not expired(now, opened, c_f[CF_DEADLINE]):
        return 0
    return _close(m_i, m_f, s_f, g_f, c_i, c_f, opened, opened + c_f[CF_DEADLINE], CLOSED_DEADLINE)


@njit(cache=True, inline="always")
def take_frame(
    m_i: np.ndarray,
    m_f: np.ndarray,
    s_i: np.ndarray,
    s_f: np.ndarray,
    g_i: np.ndarray,
    g_f: np.ndarray,
    c_i: np.ndarray,
    c_f: np.ndarray,
    t: float,
    can_id: int,
    extended: bool,
    dlc: int,
    raw: int,
    replayed: bool,
) -> int:
    """Take one frame (as :func:`~service.can.parser.parse_frame` does) into the parser's
    and the assembler's state: a cycle frame (of a cycle message, stamped finite and not
    far) opens a cycle or counts as heard from, a second frame of a message closes the
    open cycle first (``next``), the last missing one closes it (``complete``), at its
    :func:`~service.can.parser.corroborated` time. ``replayed``: a recorded frame as
    :func:`replay` takes it, the open cycle expired at that time first
    (:func:`expire_cycle`). Returns the flags; the closed cycles (at most two, the
    expired one first) are rows 0, 1."""
    c_i[CI_ROWS] = 0
    i = resolve(m_i, can_id)
    verdict = time_gate(g_f, t, False) if t - t == 0.0 else TIME_FAR
    timed = verdict != TIME_FAR  # finite, not far
    flags = 0
    if replayed and timed:
        flags = expire_cycle(m_i, m_f, s_f, g_f, c_i, c_f, corroborated(g_f, t))
    if verdict == TIME_STEP_BACK and i >= 0 and extended:
        # the frames' clock stepped back (the parser rebases on this frame): every cycle
        # from this frame on restarts the estimation, whose timers count on frame time
        c_i[CI_RESTART] = 1
    if i < 0 or not extended or not (c_i[CI_MEMBERS] >> i) & 1 or not timed:
        # not a cycle frame, or one the parser rejects for its time
        return flags | parse_frame(m_i, m_f, s_i, s_f, g_i, g_f, t, can_id, extended, dlc, raw)
    now = corroborated(g_f, t)
    bit = 1 << i
    second = not math.isnan(c_f[CF_OPENED]) and c_i[CI_HEARD] & bit
    if second:  # a second frame of a message: close the open cycle first
        flags |= _close(m_i, m_f, s_f, g_f, c_i, c_f, c_f[CF_OPENED], now, CLOSED_NEXT)
    flags |= parse_frame(m_i, m_f, s_i, s_f, g_i, g_f, t, can_id, extended, dlc, raw)
    if math.isnan(c_f[CF_OPENED]):
        c_f[CF_OPENED] = t
    c_i[CI_HEARD] |= bit
    if not second and c_i[CI_HEARD] == c_i[CI_MEMBERS]:
        flags |= _close(m_i, m_f, s_f, g_f, c_i, c_f, c_f[CF_OPENED], now, CLOSED_COMPLETE)
    return flags


def payload_int(data: bytes) -> int:
    """The little-endian, signed int of a payload of up to 8 bytes (0 for a longer one,
    which no tracked message has): what the compiled frame functions take."""
    return int.from_bytes(data, "little", signed=True) if len(data) <= 8 else 0


@dataclass(frozen=True, slots=True)
class Cycle:
    """One closed sensor cycle.

    measurement: read at the cycle's time (``measurement.t`` [s], frame time);
    dt: the estimator's step [s], from the sensor cycle (clock policy);
    closed_by: ``"complete"``, ``"next"`` or ``"deadline"`` (module docstring);
    opened_s: the cycle's opening time, its first frame's stamp but no later than
    it closed [s]; restart: the frames' clock stepped back since the last cycle (a
    frame of a tracked input confirmed the step), so the pipeline starts over before
    this cycle (:meth:`service.chain.pipeline.RolloverPipeline.reset`), live and offline.
    """

    measurement: Measurement
    dt: float
    closed_by: ClosedBy
    opened_s: float
    restart: bool = False


def cycle_table(parser: FrameParser, needs: Iterable[str]) -> np.ndarray:
    """The assembler's int state (CI_N,) for ``parser`` and the estimator's ``needs``:
    which messages make a cycle (DBC cycle time :data:`CYCLE_S`), which are needed,
    where the inputs and the measurement's signals are; nothing heard or closed yet."""
    c_i = np.zeros(CI_N, np.int64)
    for name in needs:
        c_i[CI_NEEDS] |= 1 << parser.row(name)
    for j, name in enumerate(INPUT_MESSAGES):
        c_i[CI_INPUTS + j] = parser.row(name) if name in parser.health else -1
    signals = [(msg, sig) for msg, sig, _ in Q_SIGNALS] + [AY_SIGNAL, SPEED_SIGNAL]
    for j, (msg, sig) in enumerate(signals):
        c_i[CI_SLOTS + j] = parser.signal_row(msg, sig) if msg in parser.health else -1
    return c_i


def cycle_of(row: list[float]) -> Cycle:
    """The :class:`Cycle` of a closed cycle's row (OUT_N,) (``OUT_*``)."""
    m = Measurement(
        row[OUT_T],
        np.array(row[OUT_Q : OUT_Q + N_Q]),
        row[OUT_AY],
        row[OUT_SPEED],
        row[OUT_FRESH] != 0.0,
        tuple(x != 0.0 for x in row[OUT_INPUTS : OUT_INPUTS + N_INPUTS]),
    )
    return Cycle(
        m, row[OUT_DT], CLOSED_BY[int(row[OUT_BY])], row[OUT_OPENED], row[OUT_RESTART] != 0.0
    )


class CycleAssembler:
    """Groups the frames of a bus into sensor cycles (see the module docstring): a thin
    holder of the assembler's state that calls the compiled rules and logs from their
    flags.

    parser: the frame parser (its tracked messages must include ``needs``);
    needs: the input messages the estimator needs (``Estimator.needs``), which
    decide ``Measurement.fresh``; cycle_s: the sensor cycle [s]; deadline_s: how
    long after its first frame an incomplete cycle is closed [s] (0 < deadline_s
    <= cycle_s).
    """

    def __init__(
        self,
        parser: FrameParser,
        *,
        needs: Iterable[str],
        cycle_s: float = CYCLE_S,
        deadline_s: float = DEADLINE_S,
    ) -> None:
        if not (math.isfinite(cycle_s) and cycle_s > 0):
            raise ConfigError(f"cycle_s must be a positive number of seconds, got {cycle_s!r}")
        if not (math.isfinite(deadline_s) and 0 < deadline_s <= cycle_s):
            raise ConfigError(f"deadline_s must be in (0, {cycle_s}] s, got {deadline_s!r}")
        self._parser = parser
        self.needs = frozenset(needs)
        untracked = self.needs - set(parser.names)
        if untracked:
            raise ConfigError(f"the estimator needs untracked messages: {sorted(untracked)}")
        if len(parser.names) > 63:
            raise ConfigError(f"{len(parser.names)} tracked messages: at most 63 make cycles")
        self.cycle_s = cycle_s
        self.deadline_s = deadline_s
        self.members = frozenset(
            name
            for name in parser.names
            if (c := parser.database.message(name).cycle_time_s) is not None
            and abs(c - cycle_s) <= 1e-9
        )
        """The messages that make up one cycle (DBC cycle time = ``cycle_s``)."""
        if not self.members:
            raise ConfigError(f"no tracked message has the cycle time {cycle_s} s")
        self._c_i = cycle_table(parser, self.needs)
        for name in self.members:
            self._c_i[CI_MEMBERS] |= 1 << parser.row(name)
        self._c_f = np.full(CF_N, math.nan)
        self._c_f[CF_DEADLINE] = deadline_s
        self._c_f[CF_CYCLE] = cycle_s
        self._m_i, self._m_f, self._s_i, self._s_f, self._g_i, self._g_f = parser.state
        self.steps_back = 0
        """Confirmed steps back of the frames' clock seen (a tracked frame's, the ones the
        parser rebases on and :attr:`Cycle.restart` follows) [-]."""

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The assembler's packed state (c_i, c_f) (the module docstring)."""
        return self._c_i, self._c_f

    @property
    def parser(self) -> FrameParser:
        """The frame parser (health, values, counters)."""
        return self._parser

    @property
    def opened_s(self) -> float | None:
        """Opening time [s] of the open cycle (None: no cycle open)."""
        opened = float(self._c_f[CF_OPENED])
        return None if math.isnan(opened) else opened

    @property
    def closed(self) -> dict[str, int]:
        """How many cycles closed each way [-] (merged ones too)."""
        return {name: int(self._c_i[CI_CLOSED + k]) for k, name in enumerate(CLOSED_BY)}

    @property
    def merged(self) -> int:
        """Cycles merged into the next (opened within half a cycle of the estimator's
        time: no step, not returned) [-]."""
        return int(self._c_i[CI_MERGED])

    def feed(self, t: float, can_id: int, data: bytes, is_extended: bool = True) -> Cycle | None:
        """Take one frame received at t [s] (frame time); return the cycle it closed
        (:func:`take_frame`)."""
        cycles = self._take(t, can_id, data, is_extended, False)
        return cycles[0] if cycles else None

    def expire(self, now: float) -> Cycle | None:
        """Close the open cycle if ``now`` [s] (frame time) is past its opening time +
        ``deadline_s``; its measurement is read at opening time + ``deadline_s``
        (:func:`expire_cycle`)."""
        if not _expired(now, self._c_f[CF_OPENED], self.deadline_s):
            return None  # the rule's plain body: the same answer without a compiled call
        flags = expire_cycle(
            self._m_i, self._m_f, self._s_f, self._g_f, self._c_i, self._c_f, float(now)
        )
        cycles = self._report(flags, now, b"")
        return cycles[0] if cycles else None

    def take(self, t: float, can_id: int, data: bytes, is_extended: bool = True) -> list[Cycle]:
        """One recorded frame as :func:`replay` takes it (:func:`take_frame`): the cycles
        it closed, by its deadline and by the frame (0, 1 or 2)."""
        return self._take(t, can_id, data, is_extended, True)

    def _take(
        self, t: float, can_id: int, data: bytes, is_extended: bool, replayed: bool
    ) -> list[Cycle]:
        flags = take_frame(
            self._m_i,
            self._m_f,
            self._s_i,
            self._s_f,
            self._g_i,
            self._g_f,
            self._c_i,
            self._c_f,
            float(t),
            can_id,
            bool(is_extended),
            len(data),
            payload_int(data),
            replayed,
        )
        return self._report(flags, t, data) if flags != EV_TAKEN else []

    def _report(self, flags: int, t: float, data: bytes) -> list[Cycle]:
        """Log from ``flags`` (the parser's, and merged cycles), count a step back; the
        closed cycles."""
        self._parser.report(flags, t, data)
        if flags & EV_STEP_BACK:
            self.steps_back += 1
        if flags & CY_MERGED:
            # a sender's burst merges a cycle or two (counted; a flood raises its DTC)
            _log.log(logging.INFO, "merged", "cycles within half a cycle of the last: merged")
        if not flags & CY_CLOSED:
            return []
        rows = self._c_f[CF_OUT:].reshape(MAX_ROWS, OUT_N)
        return [cycle_of(rows[k].tolist()) for k in range(int(self._c_i[CI_ROWS]))]


_expired = plain(expired)


def measurement(parser: FrameParser, t: float, needs: Iterable[str] = MOTION_INPUTS) -> Measurement:
    """The measurement of the cycle ending at t [s] (the parser's timebase), by
    :func:`read_measurement`.

    Timeouts are checked at t first, so a silent bus makes the measurement stale.
    ``fresh`` is True when every message of ``needs`` is valid; ``inputs_fresh``
    holds the validity of each of :data:`INPUT_MESSAGES` (False when untracked).
    """
    parser.check_timeouts(t)
    out = np.zeros(OUT_N)
    m_i, _, _, s_f, _, _ = parser.state
    read_measurement(m_i, s_f, cycle_table(parser, needs), out)
    out[OUT_T] = t
    return cycle_of(out.tolist()).measurement


def replay(
    frames: Iterable[tuple[float, int, bytes, bool]], assembler: CycleAssembler
) -> Iterator[Cycle]:
    """The cycles of recorded frames (t [s], identifier, payload, extended), offline.

    Before each frame ``expire`` at its time (its stamp if finite and not far from the
    frame time, :func:`~service.can.parser.time_gate`, as
    :meth:`~service.can.parser.FrameParser.frame_time` gives it), then ``feed``
    (:meth:`CycleAssembler.take`); at the end the open cycle, if any, is closed by its
    deadline. The same cycles as the live service gets from the same frames.
    """
    take = assembler.take
    for t, can_id, data, is_extended in frames:
        yield from take(t, can_id, data, is_extended)
    cycle = assembler.expire(math.inf)
    if cycle is not None:
        yield cycle
