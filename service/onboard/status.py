"""The service's health as the ``RolloverStatus`` frame and the ``/status`` topic carry it.

:class:`ServiceStatus` is a snapshot that the live service builds once per
status period (100 ms); :class:`service.onboard.outputs.OutputScheduler` encodes it
into ``RolloverStatus`` (CAN.md "Outputs"), :meth:`ServiceStatus.to_message`
gives the ``/status`` JSON (CLI.md). Counters count events since start;
on the bus they saturate at the largest valid raw value of their 16-bit field
(65533: 0xFFFE and 0xFFFF are J1939's "error" and "not available"), never wrap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Final

__all__ = ["INPUT_NAMES", "ServiceState", "ServiceStatus"]

INPUT_NAMES: Final[tuple[str, ...]] = (
    "SuspensionLevelTractor",
    "SuspensionLevelTrailer",
    "BodyMotion",
    "CCVS1",
    "VDC2",
)
"""The input messages in the order of CAN.md's input table; bit i of
``RolloverStatus.InputsFresh`` is input i."""


class ServiceState(IntEnum):
    """``RolloverStatus.ServiceState`` (CAN.md)."""

    INIT = 0
    CONVERGING = 1
    RUNNING = 2
    DEGRADED = 3
    FAULT = 4

    @property
    def label(self) -> str:
        """The name as the DBC's value table spells it ("Init", "Running", …)."""
        return self.name.capitalize()


@dataclass(slots=True)
class ServiceStatus:
    """What ``RolloverStatus`` carries, plus what ``/status`` logs.

    state: the service state; observer_converged: the estimator has converged;
    inputs_fresh: one flag per input message in :data:`INPUT_NAMES` order (True:
    arrived within its timeout); e2e_errors: received frames rejected by the E2E
    check; frames_dropped: received frames dropped (unknown, wrong DLC, failed
    checks); cycle_overruns: cycles that missed their deadline; source_address:
    the J1939 address in use (None: none claimed yet or cannot claim);
    frames_rx, frames_tx: frames received and sent; active_dtcs: the active
    diagnostic trouble codes as the service names them; recording: the drive log,
    ``"on"``, ``"off"`` (none asked for) or ``"failed"`` (DTC ``RECORDING_FAILURE``).
    Counters since start [-].
    """

    state: ServiceState
    observer_converged: bool
    inputs_fresh: tuple[bool, ...]
    e2e_errors: int
    frames_dropped: int
    cycle_overruns: int
    source_address: int | None
    frames_rx: int
    frames_tx: int
    active_dtcs: tuple[str, ...] = ()
    recording: str = "off"

    @property
    def inputs_fresh_bits(self) -> int:
        """``InputsFresh``: bit i set when input i (:data:`INPUT_NAMES` order) is fresh."""
        bits = 0
        for i, fresh in enumerate(self.inputs_fresh[: len(INPUT_NAMES)]):
            if fresh:
                bits |= 1 << i
        return bits

    @property
    def all_inputs_fresh(self) -> bool:
        """Every one of the five inputs is fresh."""
        return len(self.inputs_fresh) == len(INPUT_NAMES) and all(self.inputs_fresh)

    def to_message(self, t: float = math.nan) -> dict[str, Any]:
        """The ``/status`` JSON message (CLI.md; schema ``rollover.Status`` of
        :mod:`service.drivelog.topics`).

        t: the service time of the snapshot [s] (the topic requires it; NaN,
        the default, is written as null by the drive log). ``state`` is the
        name, ``state_code`` the number; ``inputs_fresh`` is True when every
        input is fresh, ``inputs`` gives each one by message name;
        ``source_address`` is null when none is in use; ``recording`` as the field.
        """
        return {
            "t": t,
            "state": self.state.label,
            "state_code": int(self.state),
            "observer_converged": bool(self.observer_converged),
            "source_address": self.source_address,
            "inputs_fresh": self.all_inputs_fresh,
            "inputs": dict(zip(INPUT_NAMES, map(bool, self.inputs_fresh), strict=False)),
            "counters": {
                "frames_rx": int(self.frames_rx),
                "frames_tx": int(self.frames_tx),
                "e2e_errors": int(self.e2e_errors),
                "frames_dropped": int(self.frames_dropped),
                "cycle_overruns": int(self.cycle_overruns),
            },
            "active_dtcs": list(self.active_dtcs),
            "recording": self.recording,
        }
