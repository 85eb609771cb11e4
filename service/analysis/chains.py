"""The service's chain over a recorded drive, block by block: frames in, per-cycle arrays out.

Two implementations of one chain (parser with its E2E, counter and timeout
checks, cycle assembler, estimator, TTR, warning state machine):

* :class:`CompiledChain`, for the estimators on the observer's cycle (``smo``, the
  onboard one, and the ``kf`` baseline): the compiled
  frame stage :class:`~service.analysis.cycle_blocks.BlockCycles` (the service's own
  parser and cycle assembler, their compiled rules in one loop over a block of frames)
  and the pipeline's own block loop (:meth:`service.chain.pipeline.RolloverPipeline.run`):
  the same functions the service calls one frame and one cycle at a time; what
  ``analyze`` runs by default;
* :class:`PythonChain`, any registered estimator: the live service's own objects
  (:class:`service.chain.replay.Replay`), one frame and one cycle at a time.

Both hand out :class:`ChainBlock` s of :data:`BLOCK_CYCLES` cycles (the last one
shorter) with the same columns, so that the reductions downstream do not
know which one ran; ``tests/test_analysis.py`` checks that they give the same
drive summary.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol, TypeVar

import numpy as np

from service.analysis.cycle_blocks import CLOSED_BY, BlockCycles, CycleArrays
from service.analysis.readers import FrameSource
from service.can.parser import ParserStats
from service.chain.cycle import Cycle
from service.chain.pipeline import (
    KIND_RESTART,
    KIND_STEP,
    CycleResult,
    PipelineArrays,
    RolloverPipeline,
)
from service.chain.replay import Replay
from service.estimation.ttr import TtrConfig, warning_horizon_s
from service.estimation.warning import WarningConfig
from service.vehicle.params import Vehicle

BLOCK_CYCLES = 4096
"""Cycles handed out at a time (41 s of drive) [-]."""
T = TypeVar("T", bound=Any)
"""A dataclass of per-cycle arrays (:class:`CycleArrays`, :class:`PipelineArrays`)."""
COMPILED_ESTIMATORS = frozenset({"smo", "kf"})
"""The estimators :class:`CompiledChain` runs."""


@dataclass
class ChainBlock:
    """n consecutive cycles: what the cycle loop read (``cycles``) and what the pipeline
    made of it (``results``)."""

    cycles: CycleArrays
    results: PipelineArrays

    def __len__(self) -> int:
        return len(self.cycles)


class FrameTimes:
    """The finite timestamps of a drive's data frames, in the order read: the first
    one (the series' origin), the earliest and the latest (the drive's span: a log
    whose lines are out of order starts neither at its first frame nor ends at its
    last), and how many frames were stamped earlier than one read before them."""

    def __init__(self) -> None:
        self.first: float | None = None
        """Timestamp of the first data frame with a finite one [s] (None: none yet)."""
        self.earliest = math.inf
        """The earliest finite timestamp [s] (inf: none yet)."""
        self.latest = -math.inf
        """The latest finite timestamp [s] (-inf: none yet)."""
        self.out_of_order = 0
        """Frames stamped earlier than the latest one read before them [-]."""

    @property
    def span_s(self) -> float:
        """Latest minus earliest finite timestamp [s] (0 with none)."""
        return self.latest - self.earliest if self.latest >= self.earliest else 0.0

    def add(self, t: np.ndarray) -> None:
        """The timestamps [s] of the next data frames, in order (NaN and ±inf ignored)."""
        t = t[np.isfinite(t)]
        if not t.size:
            return
        if self.first is None:
            self.first = float(t[0])
        before = np.maximum.accumulate(np.concatenate([[self.latest], t[:-1]]))
        self.out_of_order += int(np.count_nonzero(t < before))
        self.earliest = min(self.earliest, float(t.min()))
        self.latest = max(self.latest, float(t.max()))


class Chain(Protocol):
    """What :func:`service.analysis.drive.analyze_drive` needs of a chain."""

    frames: int
    """Data frames read so far (error and remote frames not counted) [-]."""
    times: FrameTimes
    """Their finite timestamps (the first, the span, the out-of-order ones)."""

    def blocks(self, source: FrameSource) -> Iterator[ChainBlock]:
        """The drive's cycles, in order."""
        ...

    @property
    def stats(self) -> ParserStats:
        """The parser's counters."""
        ...

    @property
    def skipped(self) -> int:
        """Error and remote frames and J1939 management frames left out [-]."""
        ...

    @property
    def cycles(self) -> int:
        """Cycles run [-]."""
        ...

    @property
    def divergences(self) -> int:
        """Cycles whose estimator diverged (and was reset) [-]."""
        ...

    @property
    def merged(self) -> int:
        """Cycles merged into the next (``CycleAssembler.merged``) [-]."""
        ...

    def cost_us(self) -> dict[str, float]:
        """Wall time per cycle of each stage [µs]."""
        ...


def make_chain(
    vehicle: Vehicle,
    estimator: str,
    *,
    deadline_s: float,
    compiled: bool,
    input_addresses: Mapping[str, int] | None = None,
) -> Chain:
    """The compiled chain for an estimator it runs (unless ``compiled`` is False), else
    the Python one; input_addresses: the service's ``--input-address``. Raises
    :class:`~service.errors.ConfigError` for an unknown estimator."""
    if compiled and estimator in COMPILED_ESTIMATORS:
        return CompiledChain(
            vehicle, deadline_s=deadline_s, input_addresses=input_addresses, estimator=estimator
        )
    return PythonChain(vehicle, estimator, deadline_s=deadline_s, input_addresses=input_addresses)


def rows(columns: T, a: int, b: int | None = None, *, copy: bool = False) -> T:
    """Rows a..b of a dataclass of per-cycle arrays (CycleArrays, PipelineArrays): views,
    or copies (``copy``: the rest of the arrays may then be freed)."""
    return type(columns)(
        **{
            f.name: getattr(columns, f.name)[a:b].copy() if copy else getattr(columns, f.name)[a:b]
            for f in fields(columns)
        }
    )


def joined(parts: Sequence[T]) -> T:
    """Dataclasses of per-cycle arrays of one kind, one after the other."""
    if len(parts) == 1:
        return parts[0]
    kind = type(parts[0])
    return kind(
        **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(kind)}
    )


def _rows(block: ChainBlock, a: int, b: int) -> ChainBlock:
    """Rows a..b of a block."""
    return ChainBlock(rows(block.cycles, a, b), rows(block.results, a, b))


def _concat(parts: list[ChainBlock]) -> ChainBlock:
    """One block of several (in order)."""
    return ChainBlock(joined([p.cycles for p in parts]), joined([p.results for p in parts]))


def _rebatch(parts: Iterator[ChainBlock]) -> Iterator[ChainBlock]:
    """Blocks of exactly :data:`BLOCK_CYCLES` cycles (the last one: what is left) from
    blocks of any size: both chains cut the drive at the same cycles, so that the
    smoother's windows, hence its figures, are the same."""
    pending: list[ChainBlock] = []
    n = 0
    for part in parts:
        if not len(part):
            continue
        pending.append(part)
        n += len(part)
        if n >= BLOCK_CYCLES:
            whole = _concat(pending)
            k = 0
            while n - k >= BLOCK_CYCLES:
                yield _rows(whole, k, k + BLOCK_CYCLES)
                k += BLOCK_CYCLES
            pending = [_rows(whole, k, n)] if k < n else []
            n -= k
    if pending:
        yield _concat(pending)


class CompiledChain:
    """The compiled stages (module docstring); vehicle: the nominal parameter set;
    deadline_s: the cycle deadline [s]; input_addresses: as :func:`make_chain`'s;
    estimator: one of :data:`COMPILED_ESTIMATORS`."""

    def __init__(
        self,
        vehicle: Vehicle,
        *,
        deadline_s: float,
        input_addresses: Mapping[str, int] | None = None,
        estimator: str = "smo",
    ) -> None:
        self._cycles = BlockCycles(deadline_s=deadline_s, input_addresses=input_addresses)
        horizon = warning_horizon_s(  # analyze reports no TTR
            TtrConfig.from_vehicle(vehicle), WarningConfig.from_vehicle(vehicle)
        )
        self._pipeline = RolloverPipeline(vehicle, estimator, ttr_horizon_s=horizon)
        self.frames = 0
        self.times = FrameTimes()
        self._parse_s = 0.0

    def blocks(self, source: FrameSource) -> Iterator[ChainBlock]:
        """See :class:`Chain`."""
        return _rebatch(self._parts(source))

    def _parts(self, source: FrameSource) -> Iterator[ChainBlock]:
        for block in source.blocks():
            self.frames += len(block) - int(np.count_nonzero(block.error))
            self.times.add(block.t[~block.error])
            t0 = time.perf_counter()
            cycles = self._cycles.feed(block)
            self._parse_s += time.perf_counter() - t0
            yield self._run(cycles)
        yield self._run(self._cycles.finish())

    def _run(self, c: CycleArrays) -> ChainBlock:
        kind = np.where(c.restart, KIND_RESTART, KIND_STEP).astype(np.int8)
        results = self._pipeline.run(c.t, c.q, c.ay_meas, c.valid_speed, c.fresh, c.dt, kind)
        return ChainBlock(c, results)

    @property
    def stats(self) -> ParserStats:
        """See :class:`Chain`."""
        return self._cycles.stats

    @property
    def skipped(self) -> int:
        """See :class:`Chain`."""
        return self._cycles.skipped + self._cycles.management

    @property
    def cycles(self) -> int:
        """See :class:`Chain`."""
        return self._pipeline.cycles

    @property
    def divergences(self) -> int:
        """See :class:`Chain`."""
        return self._pipeline.divergences

    @property
    def merged(self) -> int:
        """See :class:`Chain`."""
        return self._cycles.merged

    def cost_us(self) -> dict[str, float]:
        """See :class:`Chain`: ``parse`` (frames → cycles) and ``pipeline``."""
        n = max(self.cycles, 1)
        pipeline = sum(self._pipeline.cost_us().values())
        return {"parse": self._parse_s / n * 1e6, "pipeline": pipeline}


class PythonChain:
    """The live service's objects (module docstring); estimator: a registered name;
    input_addresses: as :func:`make_chain`'s."""

    def __init__(
        self,
        vehicle: Vehicle,
        estimator: str,
        *,
        deadline_s: float,
        input_addresses: Mapping[str, int] | None = None,
    ) -> None:
        self._replay = Replay(
            vehicle, estimator, deadline_s=deadline_s, input_addresses=input_addresses
        )
        self._source: FrameSource | None = None
        self.frames = 0
        self.times = FrameTimes()

    def blocks(self, source: FrameSource) -> Iterator[ChainBlock]:
        """See :class:`Chain`."""
        self._source = source
        rows: list[tuple[Cycle, CycleResult]] = []
        for row in self._replay.cycles(self._counted(source)):
            rows.append(row)
            if len(rows) == BLOCK_CYCLES:
                yield _block(rows)
                rows = []
        if rows:
            yield _block(rows)

    def _counted(self, source: FrameSource) -> Iterator[tuple[float, int, bytes, bool]]:
        stamps: list[float] = []
        for frame in source.frames():
            stamps.append(frame[0])
            if len(stamps) == BLOCK_CYCLES or self.times.first is None:
                self.times.add(np.array(stamps))
                stamps.clear()
            self.frames += 1
            yield frame
        self.times.add(np.array(stamps, np.float64))

    @property
    def stats(self) -> ParserStats:
        """See :class:`Chain`."""
        return self._replay.parser.stats

    @property
    def skipped(self) -> int:
        """See :class:`Chain`."""
        return (self._source.skipped if self._source else 0) + self._replay.management

    @property
    def cycles(self) -> int:
        """See :class:`Chain`."""
        return self._replay.pipeline.cycles

    @property
    def divergences(self) -> int:
        """See :class:`Chain`."""
        return self._replay.pipeline.divergences

    @property
    def merged(self) -> int:
        """See :class:`Chain`."""
        return self._replay.assembler.merged

    def cost_us(self) -> dict[str, float]:
        """See :class:`Chain`: the pipeline's stages (``RolloverPipeline.cost_us``)."""
        return self._replay.pipeline.cost_us()


def _block(rows: list[tuple[Cycle, CycleResult]]) -> ChainBlock:
    """The columns of Python cycles and results."""
    code = {name: i for i, name in enumerate(CLOSED_BY)}
    ms = [c.measurement for c, _ in rows]
    es = [r.estimate for _, r in rows]
    cycles = CycleArrays(
        t=np.array([m.t for m in ms], float),
        q=np.array([m.q for m in ms], float).reshape(-1, 8),
        ay_meas=np.array([m.ay_meas for m in ms], float),
        speed=np.array([m.speed for m in ms], float),
        fresh=np.array([m.fresh for m in ms], bool),
        inputs_fresh=np.array([m.inputs_fresh for m in ms], bool).reshape(-1, 5),
        dt=np.array([c.dt for c, _ in rows], float),
        opened=np.array([c.opened_s for c, _ in rows], float),
        closed_by=np.array([code[c.closed_by] for c, _ in rows], np.int8),
        restart=np.array([c.restart for c, _ in rows], bool),
    )
    results = PipelineArrays(
        q=np.array([e.q for e in es], float).reshape(-1, 8),
        qd=np.array([e.qd for e in es], float).reshape(-1, 8),
        qdd=np.array([e.qdd for e in es], float).reshape(-1, 8),
        fn=np.array([e.fn for e in es], float).reshape(-1, 6),
        ltr_axles=np.array([e.ltr_axles for e in es], float).reshape(-1, 3),
        ltr_vehicle=np.array([e.ltr_vehicle for e in es], float),
        u=np.array([e.u for e in es], float).reshape(-1, 6),
        valid=np.array([e.valid for e in es], bool),
        ttr=np.array([math.nan if r.ttr is None else r.ttr for _, r in rows], float),
        level=np.array([r.warning.level for _, r in rows], np.int8),
        axle=np.array([r.warning.axle for _, r in rows], np.int8),
        diverged=np.array([r.diverged for _, r in rows], bool),
    )
    return ChainBlock(cycles, results)
