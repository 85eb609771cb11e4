"""Recorded frames → closed sensor cycles, compiled: the first stage of ``analyze``.

:class:`FastCycles` is the streaming, compiled equivalent of
:meth:`FrameSource.frames <service.analysis.readers.FrameSource.frames>` →
``Replay._inputs`` → :func:`service.cycle.replay` →
:class:`~service.cycle.CycleAssembler` / :class:`~service.can.parser.FrameParser` /
:func:`service.cycle.measurement` for the service's input parser
(:func:`service.replay.service_parser`) and the SMO's needs
(:data:`service.estimator.MOTION_INPUTS`): the same cycles, measurements and parser
counters, exactly (``tests/test_fast_cycles.py``), block by block
(:class:`~service.topics.FrameBlock`), at well under a microsecond a frame instead
of ~20 us.

The tables come from the live objects (the parser's compiled layouts, its E2E
receivers and window, the assembler's cycle members), the rules are the kernel's
(:mod:`service.analysis.fast_cycles_kernel`). The parser's rate-limited warnings
are not reproduced one by one; :meth:`FastCycles.finish` logs what changed in the
inputs' health (rejected frames, timeouts, invalid windows) as one summary.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np

from service.can.e2e import CRC8_TABLE_NP, data_id_register, sequence_table
from service.can.parser import FrameParser, ParserStats
from service.cycle import CycleAssembler
from service.estimator import MOTION_INPUTS
from service.inputs import (
    AY_SIGNAL,
    INPUT_MESSAGES,
    KMH_PER_MS,
    Q_SIGNALS,
    SPEED_SIGNAL,
    fresh_speed,
)
from service.replay import MANAGEMENT_PGNS, service_parser
from service.topics import FrameBlock

from . import fast_cycles_kernel as k

log = logging.getLogger(__name__)

_FRAME_COUNTERS: Final = (
    k.MS_GOOD,
    k.MS_DLC,
    k.MS_CRC,
    k.MS_SEQUENCE,
    k.MS_TIMESTAMP,
    k.MS_IMPLAUSIBLE,
)
"""The per-message counters whose sum is ``MessageHealth.frames``."""
_HEALTH_COUNTERS: Final = (*_FRAME_COUNTERS, k.MS_TIMEOUTS, k.MS_OTHER_SENDER)
CLOSED_BY: Final = ("complete", "next", "deadline")
"""``CycleArrays.closed_by`` code → ``Cycle.closed_by``."""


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
    """(n,) int8: 0 complete, 1 next, 2 deadline."""

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def valid_speed(self) -> np.ndarray:
        """(n,) the speed [m/s] where CCVS1 is valid, NaN where the parser holds a stale
        one (:func:`service.inputs.fresh_speed`): what the wheelbase previews of the
        observer and the smoother integrate."""
        return fresh_speed(self.speed, self.inputs_fresh)


class _Tables:
    """The kernel's constant tables, from the service parser and cycle assembler."""

    def __init__(self, parser: FrameParser, assembler: CycleAssembler) -> None:
        names = list(parser.names)
        row = {name: r for r, name in enumerate(names)}
        m = len(names)
        self.names = tuple(names)
        self.msg_i = np.zeros((m, k.MI_N), np.int64)
        self.seq = np.full((m, k.COUNTER_MODULO), int(k.INITIAL), np.int64)
        self.timeout = np.array([parser.timeout_s(n) for n in names], np.float64)
        members = sorted(assembler.members)
        for r, name in enumerate(names):
            layout = parser.database.message(name)
            e2e = layout.e2e
            self.msg_i[r] = (
                layout.pgn,
                layout.length,
                e2e is not None,
                0 if e2e is None else data_id_register(e2e.data_id),
                members.index(layout.name) if layout.name in members else -1,
                layout.name in assembler.needs,
                _any_if_none(parser.expected_source_address(name)),
            )
            if e2e is not None:
                self.seq[r] = sequence_table(e2e.max_delta)
        outputs = [(msg, sig) for msg, sig, _ in Q_SIGNALS] + [AY_SIGNAL, SPEED_SIGNAL]
        self.sig_i = np.zeros((len(outputs), k.SI_N), np.int64)
        self.sig_f = np.zeros((len(outputs), k.SF_N), np.float64)
        for s, (msg, sig) in enumerate(outputs):
            layout = parser.database.message(msg).signal(sig)
            sign = 1 << (layout.length - 1) if layout.is_signed else 0
            self.sig_i[s] = (
                row[msg],
                layout.start,
                layout.mask,
                layout.raw_min,
                layout.raw_max,
                sign,
            )
            self.sig_f[s] = (
                layout.scale,
                layout.offset,
                parser.max_step(msg, sig),
                parser.database.message(msg).cycle_time_s or math.inf,
            )
        self.factor = np.array([f for _, _, f in Q_SIGNALS], np.float64)
        self.inputs = np.array([row.get(name, -1) for name in INPUT_MESSAGES], np.int64)
        w = parser.window
        full = (1 << w.window_size) - 1
        self.window = np.array(
            [
                w.window_size,
                full if full < 2**63 else -1,
                w.min_ok_init,
                w.max_error_init,
                w.min_ok_valid,
                w.max_error_valid,
                w.min_ok_invalid,
                w.max_error_invalid,
            ],
            np.int64,
        )
        self.crc_table = np.ascontiguousarray(CRC8_TABLE_NP)
        self.management = np.array(sorted(MANAGEMENT_PGNS), np.int64)
        self.scal = np.array(
            [assembler.deadline_s, assembler.cycle_s, parser.check_period_s, KMH_PER_MS],
            np.float64,
        )
        self.all_members = (1 << len(members)) - 1


def _any_if_none(sa: int | None) -> int:
    """A source address for the kernel's table: -1 for None (any)."""
    return -1 if sa is None else sa


def _column(a: np.ndarray, dtype: type) -> np.ndarray:
    """``a`` as a C-contiguous, writable array of ``dtype`` (one kernel signature)."""
    out = np.ascontiguousarray(a, dtype=dtype)
    return out if out.flags.writeable else out.copy()


class FastCycles:
    """The compiled frames → cycles stage (see the module docstring).

    deadline_s: the cycle deadline [s] (:class:`service.runtime.ServiceConfig`);
    input_addresses: the service parser's (:func:`service.replay.service_parser`).
    Feed the blocks of a drive in order with :meth:`feed`, then call :meth:`finish`
    once. Raises :class:`~service.errors.ConfigError` for a deadline outside
    (0, cycle] as :class:`~service.cycle.CycleAssembler` does.
    """

    def __init__(
        self, *, deadline_s: float, input_addresses: Mapping[str, int] | None = None
    ) -> None:
        parser = service_parser(input_addresses)
        assembler = CycleAssembler(parser, needs=MOTION_INPUTS, deadline_s=deadline_s)
        self._t = _Tables(parser, assembler)
        m = len(self._t.names)
        self._g_f = np.full(k.GF_N, math.nan, np.float64)  # no cycle open, none before
        self._g_f[[k.GF_LATEST, k.GF_NEXT_CHECK]] = -math.inf
        self._g_f[k.GF_AGREED] = 0.0
        self._g_i = np.zeros(k.GI_N, np.int64)
        self._g_i[k.GI_ALL] = self._t.all_members
        self._m_f = np.full((m, k.MF_N), math.nan, np.float64)
        self._m_f[:, k.MF_RX_S] = -math.inf
        self._m_i = np.zeros((m, k.MS_N), np.int64)
        self._m_i[:, k.MS_TIMED_OUT] = 1
        self._m_i[:, k.MS_COUNTER] = -1
        self._held = np.full(self._t.sig_i.shape[0], math.nan, np.float64)

    def _state(self) -> tuple[np.ndarray, ...]:
        t = self._t
        return (
            t.msg_i,
            t.timeout,
            t.factor,
            t.inputs,
            t.scal,
            self._g_f,
            self._g_i,
            self._m_f,
            self._m_i,
            self._held,
        )

    def feed(self, block: FrameBlock) -> CycleArrays:
        """The cycles closed by this block's frames (state carried across blocks)."""
        out = _outputs(2 * len(block))
        t = self._t
        n = k.run_block(
            _column(block.t, np.float64),
            _column(block.ids, np.int64),
            _column(block.extended, np.bool_),
            _column(block.error, np.bool_),
            _column(block.dlc, np.int64),
            _column(block.data, np.uint8),
            t.msg_i,
            t.seq,
            t.timeout,
            t.sig_i,
            t.sig_f,
            t.factor,
            t.inputs,
            t.window,
            t.crc_table,
            t.management,
            t.scal,
            self._g_f,
            self._g_i,
            self._m_f,
            self._m_i,
            self._held,
            *out,
        )
        return _arrays(out, n)

    def finish(self) -> CycleArrays:
        """The open cycle closed by its deadline (``expire(inf)``), if any; logs the
        summary of the drive's input health."""
        out = _outputs(1)
        n = k.expire(math.inf, 0, *self._state(), *out)
        self._log_summary()
        return _arrays(out, n)

    @property
    def stats(self) -> ParserStats:
        """The parser's counters, equal to ``Replay.parser.stats`` after the same frames."""
        mi = self._m_i
        per = {c: int(mi[:, c].sum()) for c in _HEALTH_COUNTERS}
        unknown = int(self._g_i[k.GI_UNKNOWN])
        return ParserStats(
            frames=sum(per[c] for c in _FRAME_COUNTERS) + unknown,
            decoded=per[k.MS_GOOD],
            unknown_id=unknown,
            wrong_dlc=per[k.MS_DLC],
            crc_errors=per[k.MS_CRC],
            counter_errors=per[k.MS_SEQUENCE],
            bad_timestamp=per[k.MS_TIMESTAMP],
            implausible=per[k.MS_IMPLAUSIBLE],
            other_sender=per[k.MS_OTHER_SENDER],
            time_backwards=int(self._g_i[k.GI_BACKWARDS]),
            time_steps=int(self._g_i[k.GI_STEPS]),
            timeouts=per[k.MS_TIMEOUTS],
        )

    @property
    def management(self) -> int:
        """J1939 management frames skipped (``Replay.management``) [-]."""
        return int(self._g_i[k.GI_MANAGEMENT])

    @property
    def skipped(self) -> int:
        """Error frames skipped (``FrameSource.skipped``) [-]."""
        return int(self._g_i[k.GI_SKIPPED])

    @property
    def closed(self) -> dict[str, int]:
        """How many cycles closed each way (``CycleAssembler.closed``) [-]."""
        return {name: int(self._g_i[k.GI_COMPLETE + c]) for c, name in enumerate(CLOSED_BY)}

    @property
    def merged(self) -> int:
        """Cycles merged into the next (``CycleAssembler.merged``) [-]."""
        return int(self._g_i[k.GI_MERGED])

    def _log_summary(self) -> None:
        s = self.stats
        log.debug(
            "fast cycles: %d cycles %s; %d frames: %d decoded, %d dropped, %d foreign, "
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
            log.warning("fast cycles: frame time went backwards %d times", s.time_backwards)
        if self.merged:
            log.warning(
                "fast cycles: %d cycles opened within half a cycle of the last: merged",
                self.merged,
            )
        for r, name in enumerate(self._t.names):
            mi = self._m_i[r]
            rejected = (
                mi[k.MS_DLC]
                + mi[k.MS_CRC]
                + mi[k.MS_SEQUENCE]
                + mi[k.MS_TIMESTAMP]
                + mi[k.MS_IMPLAUSIBLE]
            )
            if rejected or mi[k.MS_TIMEOUTS] or mi[k.MS_INVALIDATED]:
                log.warning(
                    "%s: %d frames rejected (DLC %d, CRC %d, counter %d, timestamp %d), "
                    "%d timeouts, invalid by its E2E window %d times, valid %d times",
                    name,
                    rejected,
                    mi[k.MS_DLC],
                    mi[k.MS_CRC],
                    mi[k.MS_SEQUENCE],
                    mi[k.MS_TIMESTAMP],
                    mi[k.MS_TIMEOUTS],
                    mi[k.MS_INVALIDATED],
                    mi[k.MS_REVALIDATED],
                )


def _outputs(n: int) -> tuple[np.ndarray, ...]:
    """Room for n cycles: out_f, out_q, out_b, out_fresh, out_by of the kernel."""
    return (
        np.empty((n, k.OF_N), np.float64),
        np.empty((n, k.Q_N), np.float64),
        np.empty((n, k.INPUTS_N), np.bool_),
        np.empty(n, np.bool_),
        np.empty(n, np.int8),
    )


def _arrays(out: tuple[np.ndarray, ...], n: int) -> CycleArrays:
    f, q, b, fresh, by = (a[:n] for a in out)
    return CycleArrays(
        t=f[:, k.OF_T].copy(),
        q=q.copy(),
        ay_meas=f[:, k.OF_AY].copy(),
        speed=f[:, k.OF_SPEED].copy(),
        fresh=fresh.copy(),
        inputs_fresh=b.copy(),
        dt=f[:, k.OF_DT].copy(),
        opened=f[:, k.OF_OPENED].copy(),
        closed_by=by.copy(),
    )
