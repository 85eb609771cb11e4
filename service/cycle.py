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
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from numba import njit

from service.can.parser import TIME_FAR, FrameParser, RateLimitedLog
from service.errors import ConfigError
from service.estimator import MOTION_INPUTS, NOMINAL_CYCLE_S, Measurement
from service.inputs import (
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

FOLLOW_GAIN: Final = 0.1
"""After its step, the estimator's time moves this fraction of the way to the cycle's
opening time [-]: it follows a sender's phase (after a gap, a clock's drift) within a
few cycles, while a flood that opens a cycle with every frame gains it at most 5 %."""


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


_estimator_step = plain(estimator_step)


@dataclass(frozen=True, slots=True)
class Cycle:
    """One closed sensor cycle.

    measurement: read at the cycle's time (``measurement.t`` [s], frame time);
    dt: the estimator's step [s], from the sensor cycle (clock policy);
    closed_by: ``"complete"``, ``"next"`` or ``"deadline"`` (module docstring);
    opened_s: the cycle's opening time, its first frame's stamp but no later than
    it closed [s].
    """

    measurement: Measurement
    dt: float
    closed_by: ClosedBy
    opened_s: float


class CycleAssembler:
    """Groups the frames of a bus into sensor cycles (see the module docstring).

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
        self._heard: set[str] = set()
        self._opened_s: float | None = None
        self._clock_s = math.nan
        """The estimator's time [s] (:func:`estimator_step`; NaN: no cycle yet)."""
        self.closed = {"complete": 0, "next": 0, "deadline": 0}
        """How many cycles closed each way [-] (merged ones too)."""
        self.merged = 0
        """Cycles merged into the next (opened within half a cycle of the estimator's
        time: no step, not returned) [-]."""

    @property
    def parser(self) -> FrameParser:
        """The frame parser (health, values, counters)."""
        return self._parser

    @property
    def opened_s(self) -> float | None:
        """Opening time [s] of the open cycle (None: no cycle open)."""
        return self._opened_s

    def feed(self, t: float, can_id: int, data: bytes, is_extended: bool = True) -> Cycle | None:
        """Take one frame received at t [s] (frame time); return the cycle it closed.
        A cycle closes at its closing frame's :meth:`~service.can.parser.FrameParser.
        frame_time` (at most 20 ms after the latest stamp before it), and opened at its
        first frame's stamp, but no later than it closes (:meth:`_close`)."""
        parser = self._parser
        name = parser.message_of(can_id, is_extended)
        if (
            name not in self.members
            or t - t != 0.0  # t NaN/±inf
            or parser.time_verdict(t) == TIME_FAR
        ):  # not a cycle frame, or one the parser rejects for its time
            parser.update(t, can_id, data, is_extended)
            return None
        now = parser.frame_time(t)
        if self._opened_s is not None and name in self._heard:  # a second frame: close first
            closed = self._close(self._opened_s, now, "next")
            parser.update(t, can_id, data, is_extended)
            self._open(name, t)
            return closed
        parser.update(t, can_id, data, is_extended)
        opened = self._open(name, t)
        if len(self._heard) == len(self.members):
            return self._close(opened, now, "complete")
        return None

    def expire(self, now: float) -> Cycle | None:
        """Close the open cycle if ``now`` [s] (frame time) is past its opening time +
        ``deadline_s``; its measurement is read at opening time + ``deadline_s``."""
        opened = self._opened_s
        if opened is None or not now > opened + self.deadline_s:
            return None
        return self._close(opened, opened + self.deadline_s, "deadline")

    def _open(self, name: str, t: float) -> float:
        """Count ``name`` as heard from in the open cycle (opened at t if none is);
        returns the cycle's opening time [s]."""
        if self._opened_s is None:
            self._opened_s = t
        self._heard.add(name)
        return self._opened_s

    def _close(self, opened: float, t: float, closed_by: ClosedBy) -> Cycle | None:
        """Close the cycle opened at ``opened`` [s], its measurement read at t [s]
        (None: merged, no measurement). Its opening time is no later than t: one first
        frame stamped ahead does not move the cycle (nor the estimator's time)."""
        opened = min(opened, t)
        dt, self._clock_s = _estimator_step(opened, self._clock_s, self.cycle_s)
        self._opened_s = None
        self._heard.clear()
        self.closed[closed_by] += 1
        if dt == 0.0:
            self.merged += 1
            # a sender's burst merges a cycle or two (counted; a flood raises its DTC)
            _log.log(logging.INFO, "merged", "cycles within half a cycle of the last: merged")
            return None
        return Cycle(measurement(self._parser, t, self.needs), dt, closed_by, opened)


def measurement(parser: FrameParser, t: float, needs: Iterable[str] = MOTION_INPUTS) -> Measurement:
    """The measurement of the cycle ending at t [s] (the parser's timebase).

    Timeouts are checked at t first, so a silent bus makes the measurement stale.
    ``fresh`` is True when every message of ``needs`` is valid; ``inputs_fresh``
    holds the validity of each of :data:`INPUT_MESSAGES` (False when untracked).
    """
    parser.check_timeouts(t)
    health = parser.health
    q = np.array([health[msg].values.get(sig, math.nan) * k for msg, sig, k in Q_SIGNALS])
    ay = health[AY_SIGNAL[0]].values.get(AY_SIGNAL[1], math.nan)
    speed_kmh = health[SPEED_SIGNAL[0]].values.get(SPEED_SIGNAL[1], math.nan)
    inputs_fresh = tuple(name in health and health[name].valid for name in INPUT_MESSAGES)
    fresh = all(health[msg].valid for msg in needs)
    return Measurement(t, q, ay, speed_kmh / KMH_PER_MS, fresh, inputs_fresh)


def replay(
    frames: Iterable[tuple[float, int, bytes, bool]], assembler: CycleAssembler
) -> Iterator[Cycle]:
    """The cycles of recorded frames (t [s], identifier, payload, extended), offline.

    Before each frame ``expire`` at its time (its stamp if finite and not far from the
    frame time, :func:`~service.can.parser.time_gate`, as
    :meth:`~service.can.parser.FrameParser.frame_time` gives it), then ``feed``; at the end
    the open cycle, if any, is closed by its deadline. The same cycles as the live
    service gets from the same frames.
    """
    for t, can_id, data, is_extended in frames:
        if t - t == 0.0 and assembler.parser.time_verdict(t) != TIME_FAR:
            cycle = assembler.expire(assembler.parser.frame_time(t))
            if cycle is not None:
                yield cycle
        cycle = assembler.feed(t, can_id, data, is_extended)
        if cycle is not None:
            yield cycle
    cycle = assembler.expire(math.inf)
    if cycle is not None:
        yield cycle
