"""What the service's held faults and its Degraded state are judged on, cycle by cycle.

:class:`Anomalies` keeps the signs of trouble that outlast the cycle that showed them:
an observer divergence, implausible input frames, a run of cycles with a measured
signal missing, a run of cycles each after merged ones (an input faster than its
period), and whether the estimate has been valid (an invalid one after that is
Degraded, not Converging). :class:`~service.onboard.runtime.RolloverService` feeds it
after every cycle and turns its flags into DTCs (:class:`~service.can.faults.Fault`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.chain.pipeline import MISSING_CYCLES

__all__ = ["DEGRADED_HOLD_S", "Anomalies"]

DEGRADED_HOLD_S = 1.0
"""An observer divergence keeps the service Degraded (and its DTC active) this long [s]."""


@dataclass(slots=True, eq=False)
class Anomalies:
    """The evidence behind the held faults; times [s] on the frame timebase."""

    ran_valid: bool = False
    """The estimate has been valid at least once."""
    diverged_t: float = -math.inf
    """Frame time of the latest cycle the estimator diverged in [s]."""
    implausible_run: int = 0
    """Stepped cycles in a row with a measured signal missing (NaN: "not available" or
    "error") while the inputs were fresh (the pipeline's count; 0 after a cycle whose
    inputs were not) [-]."""
    implausible: int = 0
    """Implausible input frames counted so far [-]."""
    implausible_t: float = -math.inf
    """Frame time of the cycle that saw the latest implausible frame [s]."""
    merged: int = 0
    """Cycles the assembler had merged at the latest stepped cycle [-]."""
    flood_run: int = 0
    """Stepped cycles in a row each after merged ones (an input faster than its
    period: a babbling sender, a flood) [-]."""

    def stepped(self, missing_run: int, merged: int) -> None:
        """A stepped cycle: ``missing_run``, the pipeline's cycles in a row with a
        measured signal missing (0 when the cycle's inputs were not fresh); ``merged``,
        the cycles the assembler has merged so far [-]."""
        self.implausible_run = missing_run
        self.flood_run = self.flood_run + 1 if merged != self.merged else 0
        self.merged = merged

    def count_implausible(self, t: float, implausible: int) -> None:
        """The parser's count of implausible frames after the cycle at ``t`` [s]."""
        if implausible != self.implausible:
            self.implausible, self.implausible_t = implausible, t

    def diverged_within_hold(self, t: float) -> bool:
        """The estimator diverged less than :data:`DEGRADED_HOLD_S` before ``t`` [s]."""
        return t - self.diverged_t < DEGRADED_HOLD_S

    def implausible_input(self, t: float) -> bool:
        """The implausible-input DTC at ``t`` [s]: a measured signal missing, or cycles
        after merged ones, for :data:`~service.chain.pipeline.MISSING_CYCLES` stepped
        cycles in a row, or an implausible frame less than :data:`DEGRADED_HOLD_S` ago."""
        return (
            self.implausible_run >= MISSING_CYCLES
            or self.flood_run >= MISSING_CYCLES
            or t - self.implausible_t < DEGRADED_HOLD_S
        )

    def clock_stepped_back(self, t: float) -> None:
        """The frames' timebase stepped back to ``t`` [s]: the held signs count from the
        new time on."""
        self.diverged_t = min(self.diverged_t, t)
        self.implausible_t = min(self.implausible_t, t)
