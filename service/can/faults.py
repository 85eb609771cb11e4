"""The service's diagnostic trouble codes (J1939-73) and their bookkeeping.

:class:`Fault` lists the DTCs of the bus contract (``CAN.md``, the DM1
comment of ``dbc/rollover.dbc``; ``tests/test_faults.py`` checks that they
agree): manufacturer SPNs from 520192 up, each with its FMI.

:class:`FaultMonitor` turns the per-cycle fault flags into the active DTC
list of DM1 with J1939-73 occurrence counts and the lamp states::

    monitor = FaultMonitor()
    changed = monitor.update(t, {Fault.LEVEL_SENSOR_TIMEOUT: stale, Fault.E2E_FAILURE: e2e_bad})
    frames = dm1.poll(t, monitor.active_dtcs, monitor.lamps, changed=changed)

Lamp policy (a choice of this service): the amber warning lamp is on while
any DTC is active; the malfunction indicator, red stop and protect lamps stay
off (the service is not emissions-related and none of its faults asks the
driver to stop: the rollover warning itself goes out in ``RolloverWarning``).
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

logger = logging.getLogger(__name__)

OCCURRENCE_MAX = 126
"""Largest occurrence count (J1939-73: the count saturates at 126; 127 = not available)."""

LAMP_OFF = 0
"""J1939-73 2-bit lamp state: off."""
LAMP_ON = 1
"""J1939-73 2-bit lamp state: on."""


class Fault(enum.Enum):
    """One DTC of the service: ``value`` is ``(spn, fmi)``.

    The FMIs are those of J1939-73: 9 abnormal update rate, 19 received
    network data in error, 2 data erratic, intermittent or incorrect, 31
    condition exists.
    """

    LEVEL_SENSOR_TIMEOUT = (520192, 9)
    BODY_MOTION_TIMEOUT = (520193, 9)
    E2E_FAILURE = (520194, 19)
    OBSERVER_DIVERGENCE = (520195, 2)
    IMPLAUSIBLE_INPUT = (520196, 2)
    VDC2_TIMEOUT = (520197, 9)
    """VDC2 (a_y, yaw rate) stale or failing its checks: the estimate is invalid."""
    SPEED_TIMEOUT = (520198, 9)
    """CCVS1 (vehicle speed) stale: TTR's a_y screen and the road roughness degrade."""
    RECORDING_FAILURE = (520199, 31)
    """The drive log cannot be written: the service warns on without it."""
    TWO_SENDERS = (520200, 19)
    """Frames of one input's PGN from a second source address (foreign, dropped)."""

    @property
    def spn(self) -> int:
        """The suspect parameter number (19 bits)."""
        return self.value[0]

    @property
    def fmi(self) -> int:
        """The failure mode identifier (5 bits)."""
        return self.value[1]


@dataclass(frozen=True, slots=True)
class ActiveDtc:
    """One active DTC as DM1 carries it.

    ``occurrences`` is the J1939-73 occurrence count (inactive -> active
    transitions, 1..126, saturating); ``since_s`` the time [s, the caller's
    clock] of the latest activation.
    """

    spn: int
    fmi: int
    occurrences: int
    since_s: float


class Lamps(NamedTuple):
    """The four DM1 lamp states, each a J1939-73 2-bit value (0 off, 1 on, 2 error, 3 n/a)."""

    mil: int = LAMP_OFF
    red_stop: int = LAMP_OFF
    amber_warning: int = LAMP_OFF
    protect: int = LAMP_OFF


class FaultMonitor:
    """Active DTCs and their occurrence counts, from per-cycle fault flags.

    Occurrence counts are kept per DTC across activations for the life of the
    monitor (the service keeps no non-volatile memory, so a restart clears
    them). The DTCs are listed in :class:`Fault` order, so the DM1 content
    changes only when the set of active DTCs does.
    """

    def __init__(self) -> None:
        self._since: dict[Fault, float] = {}
        """Active faults -> time of their latest activation [s]."""
        self._occurrences: dict[Fault, int] = {}

    def update(self, t: float, active: Mapping[Fault, bool]) -> bool:
        """Apply the fault flags of time ``t`` [s]; True when the active set changed.

        Faults missing from ``active`` keep their state. A True result means
        DM1 must be sent at once (``Dm1Transmitter.poll(changed=True)``).
        """
        changed = False
        for fault, is_active in active.items():
            if is_active and fault not in self._since:
                self._since[fault] = t
                count = min(self._occurrences.get(fault, 0) + 1, OCCURRENCE_MAX)
                self._occurrences[fault] = count
                logger.warning(
                    "DTC active: %s (SPN %d FMI %d, OC %d)", fault.name, fault.spn, fault.fmi, count
                )
                changed = True
            elif not is_active and fault in self._since:
                del self._since[fault]
                logger.info("DTC inactive: %s (SPN %d FMI %d)", fault.name, fault.spn, fault.fmi)
                changed = True
        return changed

    def occurrences(self, fault: Fault) -> int:
        """The occurrence count of ``fault`` so far (0 if it was never active)."""
        return self._occurrences.get(fault, 0)

    @property
    def active_faults(self) -> tuple[Fault, ...]:
        """The active faults, in :class:`Fault` order."""
        return tuple(f for f in Fault if f in self._since)

    @property
    def active_dtcs(self) -> tuple[ActiveDtc, ...]:
        """The active DTCs for DM1, in :class:`Fault` order."""
        return tuple(
            ActiveDtc(f.spn, f.fmi, self._occurrences[f], self._since[f])
            for f in self.active_faults
        )

    @property
    def lamps(self) -> Lamps:
        """The DM1 lamp states: amber warning on while any DTC is active, the rest off."""
        return Lamps(amber_warning=LAMP_ON if self._since else LAMP_OFF)
