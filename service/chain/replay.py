"""Recorded frames through the service's own chain, offline (``analyze``, tests).

The same parser settings, cycle assembler and pipeline as
:class:`service.onboard.runtime.RolloverService`, fed from a list of frames instead of a
bus, with the deadlines on the frames' own clock (:func:`service.chain.cycle.replay`):
the service's recorded ``/estimate`` is reproduced exactly from its recorded
``/can/rx``. :class:`Replay` is the same chain as a stream that also hands out
each cycle (measurement, dt) and keeps the parser's counters (``analyze``, the
smoother).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping

from numba import njit

from service.can import FrameParser, load_database
from service.can.address_claim import ADDRESS_CLAIM_PGN, REQUEST_PGN
from service.can.j1939 import pgn_of
from service.chain.cycle import Cycle, CycleAssembler, replay
from service.chain.pipeline import CycleResult, RolloverPipeline
from service.estimation.inputs import INPUT_MESSAGES, MAX_STEPS
from service.vehicle.params import Vehicle

MANAGEMENT_PGNS = (ADDRESS_CLAIM_PGN, REQUEST_PGN)
"""J1939 network-management PGNs: answered by the service, never sensor input."""


@njit(cache=True)
def is_management(can_id: int, is_extended: bool) -> bool:
    """True for a J1939 address claim or request frame (compiled: the analysis loops
    skip them too)."""
    if not is_extended:
        return False
    pgn = pgn_of(can_id)
    for management in MANAGEMENT_PGNS:  # noqa: SIM110 (numba compiles no generator)
        if pgn == management:
            return True
    return False


def service_parser(source_addresses: Mapping[str, int] | None = None) -> FrameParser:
    """The service's input parser: every input message, each from its source address
    (the DBC's, or ``source_addresses`` by message name), with the plausibility limits
    of :data:`service.estimation.inputs.MAX_STEPS`."""
    return FrameParser(
        load_database(), INPUT_MESSAGES, source_addresses=source_addresses, max_steps=MAX_STEPS
    )


class Replay:
    """The service's chain over recorded frames, keeping what ``analyze`` needs besides the
    results: each cycle (its :class:`~service.chain.cycle.Cycle`: measurement, dt, opening
    time) and the parser (its counters of good and bad frames).

    vehicle: the nominal parameter set; estimator: a registered name;
    deadline_s: the cycle deadline [s] (:class:`service.onboard.runtime.ServiceConfig`);
    input_addresses: the source address of an input by message name, instead of the
    DBC's (the service's ``--input-address``).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        estimator: str = "smo",
        *,
        deadline_s: float,
        input_addresses: Mapping[str, int] | None = None,
    ) -> None:
        self.pipeline = RolloverPipeline(vehicle, estimator)
        self.assembler = CycleAssembler(
            service_parser(input_addresses),
            needs=self.pipeline.estimator.needs,
            deadline_s=deadline_s,
        )
        self.management = 0
        """J1939 management frames skipped [-]."""

    @property
    def parser(self) -> FrameParser:
        """The input parser (``stats``: frames decoded, dropped, foreign)."""
        return self.assembler.parser

    def cycles(
        self, frames: Iterable[tuple[float, int, bytes, bool]]
    ) -> Iterator[tuple[Cycle, CycleResult]]:
        """(cycle, the pipeline's result) of every cycle of ``frames`` ((t [s], id, data,
        is_extended), in reception order; any iterable, consumed lazily), as the live
        service computed them; J1939 management frames are skipped and counted."""
        step = self.pipeline.step
        for cycle in replay(self._inputs(frames), self.assembler):
            yield cycle, step(cycle.measurement, cycle.dt, restart=cycle.restart)

    def _inputs(
        self, frames: Iterable[tuple[float, int, bytes, bool]]
    ) -> Iterator[tuple[float, int, bytes, bool]]:
        for f in frames:
            if is_management(f[1], f[3]):
                self.management += 1
            else:
                yield f


def replay_results(
    frames: Iterable[tuple[float, int, bytes, bool]],
    vehicle: Vehicle,
    estimator: str = "smo",
    *,
    deadline_s: float,
) -> Iterator[CycleResult]:
    """The pipeline's result of every cycle of ``frames`` ((t [s], id, data,
    is_extended), in reception order), as the live service computed them."""
    for _, result in Replay(vehicle, estimator, deadline_s=deadline_s).cycles(frames):
        yield result
