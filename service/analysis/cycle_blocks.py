"""Recorded frames → closed sensor cycles, block by block: the first stage of ``analyze``.

:class:`BlockCycles` holds the service's own input parser
(:func:`service.chain.replay.service_parser`) and cycle assembler, and runs the frames of each
:class:`~service.drivelog.topics.FrameBlock` through them in one compiled loop (:func:`run_block`)
that calls, frame by frame, the same function the live service and its replay call
(:func:`service.chain.cycle.take_frame`); the loop itself only skips error frames and J1939
management frames (:func:`service.chain.replay.is_management`), as
:meth:`FrameSource.frames <service.analysis.readers.FrameSource.frames>` and
``Replay._inputs`` do, and gathers the closed cycles' rows. The same cycles,
measurements and parser counters as :class:`service.chain.replay.Replay` by construction.

The parser's rate-limited warnings are not logged frame by frame;
:meth:`BlockCycles.finish` logs what changed in the inputs' health (rejected frames,
timeouts, invalid windows) as one summary.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numba import njit

from service.can.e2e import payload_of
from service.can.parser import FrameParser, ParserStats
from service.chain.cycle import (
    CF_OUT,
    CI_ROWS,
    CLOSED_BY,
    MAX_ROWS,
    N_INPUTS,
    N_Q,
    OUT_AY,
    OUT_BY,
    OUT_DT,
    OUT_FRESH,
    OUT_INPUTS,
    OUT_N,
    OUT_OPENED,
    OUT_Q,
    OUT_RESTART,
    OUT_SPEED,
    OUT_T,
    CycleAssembler,
    take_frame,
)
from service.chain.replay import is_management, service_parser
from service.drivelog.topics import FrameBlock
from service.estimation.estimator import MOTION_INPUTS
from service.estimation.inputs import fresh_speed

__all__ = ["CLOSED_BY", "BlockCycles", "CycleArrays", "run_block"]

log = logging.getLogger(__name__)

SKIPPED, MANAGEMENT = range(2)
"""``counts`` of :func:`run_block`: error frames, J1939 management frames skipped [-]."""


@dataclass
class CycleArrays:
    """Closed cycles, n of them, in order (one row per cycle)."""

    t: np.ndarray
    """(n,) measurement time [s] (Measurement.t)."""
    q: np.ndarray
    """(n, 8) Measurement.q [m, m, rad], NaN where missing."""
    ay_meas: np.ndarray
    """(n,) [m/s^2]."""
    speed: np.ndarray
    """(n,) [m/s]."""
    fresh: np.ndarray
    """(n,) bool, Measurement.fresh."""
    inputs_fresh: np.ndarray
    """(n, 5) bool, Measurement.inputs_fresh."""
    dt: np.ndarray
    """(n,) Cycle.dt [s]."""
    opened: np.ndarray
    """(n,) Cycle.opened_s [s]."""
    closed_by: np.ndarray
    """(n,) int8: 0 complete, 1 next, 2 deadline (:data:`service.chain.cycle.CLOSED_BY`)."""
    restart: np.ndarray
    """(n,) bool, Cycle.restart: the pipeline starts over before the cycle."""

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def valid_speed(self) -> np.ndarray:
        """(n,) the speed [m/s] where CCVS1 is valid, NaN where the parser holds a stale
        one (:func:`service.estimation.inputs.fresh_speed`): what the wheelbase previews of the
        observer and the smoother integrate."""
        return fresh_speed(self.speed, self.inputs_fresh)


@njit(cache=True)
def run_block(
    t: np.ndarray,
    ids: np.ndarray,
    extended: np.ndarray,
    error: np.ndarray,
    dlc: np.ndarray,
    data: np.ndarray,
    state: tuple[np.ndarray, ...],
    counts: np.ndarray,
    out: np.ndarray,
) -> int:
    """Every frame of one block (the arrays of a ``FrameBlock``) through
    :func:`~service.chain.cycle.take_frame`, in order, over ``state`` (the parser's
    m_i, m_f, s_i, s_f, g_i, g_f and the assembler's c_i, c_f); error frames and J1939
    management frames skipped and counted in ``counts``. Writes the closed cycles' rows
    (``OUT_*``) into ``out`` from row 0 (room for two per frame); returns how many."""
    m_i, m_f, s_i, s_f, g_i, g_f, c_i, c_f = state
    k = 0
    for f in range(t.size):
        if error[f]:
            counts[SKIPPED] += 1
            continue
        if is_management(ids[f], extended[f]):
            counts[MANAGEMENT] += 1
            continue
        n = dlc[f]
        raw = payload_of(data[f], n) if n <= 8 else 0  # as service.chain.cycle.payload_int
        take_frame(m_i, m_f, s_i, s_f, g_i, g_f, c_i, c_f, t[f], ids[f], extended[f], n, raw, True)
        for r in range(c_i[CI_ROWS]):
            out[k] = c_f[CF_OUT + r * OUT_N : CF_OUT + (r + 1) * OUT_N]
            k += 1
    return k


def _column(a: np.ndarray, dtype: type) -> np.ndarray:
    """``a`` as a C-contiguous array of ``dtype`` (one compiled signature)."""
    return np.ascontiguousarray(a, dtype=dtype)


class BlockCycles:
    """The frames → cycles stage over blocks (see the module docstring).

    deadline_s: the cycle deadline [s] (:class:`service.onboard.runtime.ServiceConfig`);
    input_addresses: the service parser's (:func:`service.chain.replay.service_parser`).
    Feed the blocks of a drive in order with :meth:`feed`, then call :meth:`finish`
    once. Raises :class:`~service.errors.ConfigError` for a deadline outside
    (0, cycle] as :class:`~service.chain.cycle.CycleAssembler` does.
    """

    def __init__(
        self, *, deadline_s: float, input_addresses: Mapping[str, int] | None = None
    ) -> None:
        self.parser: FrameParser = service_parser(input_addresses)
        self.assembler = CycleAssembler(self.parser, needs=MOTION_INPUTS, deadline_s=deadline_s)
        self._state = (*self.parser.state, *self.assembler.state)
        self._counts = np.zeros(2, np.int64)

    def feed(self, block: FrameBlock) -> CycleArrays:
        """The cycles closed by this block's frames (state carried across blocks)."""
        out = np.empty((MAX_ROWS * len(block), OUT_N))
        n = run_block(
            _column(block.t, np.float64),
            _column(block.ids, np.int64),
            _column(block.extended, np.bool_),
            _column(block.error, np.bool_),
            _column(block.dlc, np.int64),
            _column(block.data, np.uint8),
            self._state,
            self._counts,
            out,
        )
        return _arrays(out[:n])

    def finish(self) -> CycleArrays:
        """The open cycle closed by its deadline (``expire(inf)``), if any; logs the
        summary of the drive's input health."""
        cycle = self.assembler.expire(math.inf)
        rows = np.empty((0, OUT_N))
        if cycle is not None:
            rows = self.assembler.state[1][CF_OUT : CF_OUT + OUT_N].reshape(1, OUT_N)
        self._log_summary()
        return _arrays(rows)

    @property
    def stats(self) -> ParserStats:
        """The parser's counters."""
        return self.parser.stats

    @property
    def management(self) -> int:
        """J1939 management frames skipped (``Replay.management``) [-]."""
        return int(self._counts[MANAGEMENT])

    @property
    def skipped(self) -> int:
        """Error frames skipped (``FrameSource.skipped``) [-]."""
        return int(self._counts[SKIPPED])

    @property
    def closed(self) -> dict[str, int]:
        """How many cycles closed each way (``CycleAssembler.closed``) [-]."""
        return self.assembler.closed

    @property
    def merged(self) -> int:
        """Cycles merged into the next (``CycleAssembler.merged``) [-]."""
        return self.assembler.merged

    def _log_summary(self) -> None:
        s = self.stats
        log.debug(
            "cycles: %d cycles %s; %d frames: %d decoded, %d dropped, %d foreign, "
            "%d management, %d error frames",
            sum(self.closed.values()),
            self.closed,
            s.frames,
            s.decoded,
            s.dropped,
            s.unknown_id,
            self.management,
            self.skipped,
        )
        if s.time_backwards:
            log.warning("cycles: frame time went backwards %d times", s.time_backwards)
        if self.merged:
            log.warning(
                "cycles: %d cycles opened within half a cycle of the last: merged", self.merged
            )
        for name, h in self.parser.health.items():
            if h.rejected or h.timeouts or h.invalidated:
                log.warning(
                    "%s: %d frames rejected (DLC %d, CRC %d, counter %d, timestamp %d), "
                    "%d timeouts, invalid by its E2E window %d times, valid %d times",
                    name,
                    h.rejected,
                    h.wrong_dlc,
                    h.crc_errors,
                    h.counter_errors,
                    h.bad_timestamp,
                    h.timeouts,
                    h.invalidated,
                    h.revalidated,
                )


def _arrays(rows: np.ndarray) -> CycleArrays:
    """The columns of closed cycles' rows (n, OUT_N)."""
    return CycleArrays(
        t=rows[:, OUT_T].copy(),
        q=rows[:, OUT_Q : OUT_Q + N_Q].copy(),
        ay_meas=rows[:, OUT_AY].copy(),
        speed=rows[:, OUT_SPEED].copy(),
        fresh=rows[:, OUT_FRESH] != 0.0,
        inputs_fresh=rows[:, OUT_INPUTS : OUT_INPUTS + N_INPUTS] != 0.0,
        dt=rows[:, OUT_DT].copy(),
        opened=rows[:, OUT_OPENED].copy(),
        closed_by=rows[:, OUT_BY].astype(np.int8),
        restart=rows[:, OUT_RESTART] != 0.0,
    )
