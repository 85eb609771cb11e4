"""The service's output frames: which are due at a cycle, and what they carry.

:class:`OutputScheduler` is pure logic: the live service calls
:meth:`OutputScheduler.cycle` once per 10 ms cycle with that cycle's
:class:`~service.chain.pipeline.CycleResult`, the :class:`~service.onboard.status.ServiceStatus`
and the road figures of :class:`~service.road.roadstats.RoadStats`, and sends the
``(arbitration_id, data)`` pairs it returns, in that order.

Schedule (CAN.md "Outputs"): ``RolloverWarning``, ``AxleLoadTransfer``,
``WheelLoadsTractor`` and ``WheelLoadsTrailer`` every 20 ms, ``RolloverStatus``
every 100 ms, all first due at the first cycle. Each message keeps an absolute
schedule (the next due time advances by its period, never to ``t + period``),
and a frame goes out in the cycle whose time is nearest its due time (half a
cycle of tolerance, so clock jitter neither drops nor doubles a frame). After
a gap (cycles not run) the missed slots are skipped, not sent in a burst
(:attr:`OutputScheduler.slots_skipped`). ``RolloverWarning`` also goes out at
once on a level change (``result.warning.changed``); when that cycle is also
due, one frame serves both, and the periodic schedule is not shifted.

Signal mapping: the warning state gives ``WarningLevel``, ``CriticalAxle``,
``SensorFault`` and ``LtrCritical``; the estimate gives ``LtrVehicle``,
``EstimateValid``, the axle LTRs and the wheel loads (N → kN);
``TimeToRollover`` is ``result.ttr`` (None: all ones, "none predicted within
the horizon"). When the estimate is invalid, every estimate-derived value
(the LTRs, the TTR, the wheel loads) is sent as "not available" (all ones),
as is any NaN; a value outside its DBC range is clipped to it and counted in
:attr:`OutputScheduler.saturations` (nothing raises in the 10 ms loop).
``RoadRoughness`` and ``DynamicLoadCoefficient`` are statistics over the last
~100 m / 10 s that :class:`~service.road.roadstats.RoadStats` holds through short
invalid stretches, so they are sent whenever finite. E2E CRC and counter come
from :class:`~service.can.encoder.FrameEncoder`; the identifier carries
:attr:`OutputScheduler.source_address`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from service.can.database import CanDatabase
from service.can.encoder import FrameEncoder
from service.chain.pipeline import CycleResult
from service.errors import ConfigError
from service.onboard.status import ServiceStatus

__all__ = ["CANNOT_CLAIM_ADDRESS", "OUTPUT_PERIODS_S", "OutputScheduler"]

log = logging.getLogger(__name__)

CANNOT_CLAIM_ADDRESS: Final = 0xFE
"""J1939 null address: a controller without an address sends no output frames."""

OUTPUT_PERIODS_S: Final[Mapping[str, float]] = {
    "RolloverWarning": 0.020,
    "AxleLoadTransfer": 0.020,
    "WheelLoadsTractor": 0.020,
    "WheelLoadsTrailer": 0.020,
    "RolloverStatus": 0.100,
}
"""Output message → transmission period [s] (CAN.md), in sending order within a cycle."""

_WARNING: Final = "RolloverWarning"
_AXLE_LTR_SIGNALS: Final = (("LtrSteer", 0), ("LtrDrive", 1), ("LtrTrailer", 2))
"""``AxleLoadTransfer`` signal → index in ``Estimate.ltr_axles``."""
_WHEEL_SIGNALS: Final[Mapping[str, Mapping[str, int]]] = {
    "WheelLoadsTractor": {
        "WheelLoadFrontLeft": 0,
        "WheelLoadFrontRight": 1,
        "WheelLoadRearLeft": 2,
        "WheelLoadRearRight": 3,
    },
    "WheelLoadsTrailer": {"WheelLoadTrailerLeft": 4, "WheelLoadTrailerRight": 5},
}
"""Wheel-load signal → wheel index (MODEL.md order) in ``Estimate.fn``."""
_N_TO_KN: Final = 1e-3


@dataclass(slots=True)
class _Slot:
    """The absolute schedule of one message: period and next due time [s]."""

    name: str
    period_s: float
    next_due_s: float = math.nan


class OutputScheduler:
    """The output frames of the service, cycle by cycle (see the module docstring).

    database: the compiled DBC; source_address: the J1939 address to send from
    (settable: the address claim may move it; None or 0xFE: no address, no
    frames); cycle_s: the caller's cycle period [s], half of which is the
    tolerance on due times.
    """

    def __init__(
        self, database: CanDatabase, source_address: int | None = 0x2A, *, cycle_s: float = 0.01
    ) -> None:
        if not (math.isfinite(cycle_s) and cycle_s > 0):
            raise ConfigError(f"output cycle period must be positive, got {cycle_s} s")
        self.database = database
        self.encoder = FrameEncoder(database)
        self._layouts = {name: database.message(name) for name in OUTPUT_PERIODS_S}
        self._limits = {
            s.name: (s.minimum, s.maximum)
            for layout in self._layouts.values()
            for s in layout.signals
        }
        self._slots = tuple(_Slot(name, period) for name, period in OUTPUT_PERIODS_S.items())
        self._tolerance_s = 0.5 * cycle_s
        self._ids: dict[str, int] = {}
        self._source_address: int | None = None
        self.source_address = source_address
        self.saturations: dict[str, int] = {}
        """Signal name → values clipped to the DBC range since start."""
        self.slots_skipped = 0
        """Periodic slots skipped after gaps between cycles (no catch-up bursts)."""
        self.frames_built = 0
        """Frames returned by :meth:`cycle` since start."""
        self.cycles = 0
        self.busy_s = 0.0
        """Wall time spent in :meth:`cycle` since start [s]."""

    @property
    def source_address(self) -> int | None:
        """The J1939 source address in the identifiers; None when there is none."""
        return self._source_address

    @source_address.setter
    def source_address(self, address: int | None) -> None:
        if address is not None and not 0 <= address <= CANNOT_CLAIM_ADDRESS:
            raise ConfigError(f"source address {address:#x} is outside 0x00..0xFE")
        if address == CANNOT_CLAIM_ADDRESS:
            address = None
        if address is not None and address != self._source_address:
            self._ids = {n: m.arbitration_id(address) for n, m in self._layouts.items()}
            log.info("outputs sent from source address %#04x", address)
        self._source_address = address

    @property
    def saturation_count(self) -> int:
        """Values clipped to their DBC range since start, all signals together."""
        return sum(self.saturations.values())

    def cost_us(self) -> float:
        """Mean wall time of one :meth:`cycle` call so far [µs]."""
        return self.busy_s / max(self.cycles, 1) * 1e6

    def cycle(
        self,
        t: float,
        result: CycleResult,
        status: ServiceStatus,
        roughness_m_per_km: float,
        dlc: float,
    ) -> list[tuple[int, bytes]]:
        """The frames due at cycle time ``t`` [s] (monotonic), as ``(arbitration_id, data)``.

        roughness_m_per_km: road roughness (IRI) [m/km], NaN when unknown;
        dlc: dynamic load coefficient [-], NaN when unknown. Schedules advance
        even while there is no source address (then nothing is returned).
        """
        t0 = time.perf_counter()
        due = [slot.name for slot in self._slots if self._advance(slot, t)]
        if result.warning.changed and _WARNING not in due:
            due.insert(0, _WARNING)
        frames: list[tuple[int, bytes]] = []
        if due and self._source_address is not None:
            for name in due:
                values = self._values(name, result, status, roughness_m_per_km, dlc)
                frames.append((self._ids[name], self.encoder.encode(name, values)))
            self.frames_built += len(frames)
        self.cycles += 1
        self.busy_s += time.perf_counter() - t0
        return frames

    def restart_schedules(self) -> None:
        """Forget the due times: every frame is due at the next :meth:`cycle` (after the
        frames' clock went back, the old due times lie in the future)."""
        for slot in self._slots:
            slot.next_due_s = math.nan

    def _advance(self, slot: _Slot, t: float) -> bool:
        """Whether ``slot`` is due at ``t`` [s]; if so, move it to its next slot after t."""
        if math.isnan(slot.next_due_s):
            slot.next_due_s = t
        if t + self._tolerance_s < slot.next_due_s:
            return False
        slot.next_due_s += slot.period_s
        if t + self._tolerance_s >= slot.next_due_s:  # a gap: skip the missed slots
            missed = math.floor((t + self._tolerance_s - slot.next_due_s) / slot.period_s) + 1
            slot.next_due_s += missed * slot.period_s
            self.slots_skipped += missed
        return True

    def _values(
        self,
        name: str,
        result: CycleResult,
        status: ServiceStatus,
        roughness_m_per_km: float,
        dlc: float,
    ) -> dict[str, float | int | None]:
        """The signal values [DBC units] of message ``name`` (None: "not available")."""
        est = result.estimate
        valid = bool(est.valid)
        clip, clip_int = self._clip, self._clip_int
        if name == _WARNING:
            w = result.warning
            return {
                "WarningLevel": clip_int("WarningLevel", int(w.level)),
                "LtrVehicle": clip("LtrVehicle", est.ltr_vehicle) if valid else None,
                "TimeToRollover": (
                    clip("TimeToRollover", result.ttr) if valid and result.ttr is not None else None
                ),
                "CriticalAxle": clip_int("CriticalAxle", w.axle),
                "EstimateValid": int(valid),
                "SensorFault": int(bool(w.sensor_fault)),
                "LtrCritical": clip("LtrCritical", w.ltr_critical) if valid else None,
            }
        if name == "AxleLoadTransfer":
            la = est.ltr_axles
            return {s: clip(s, la[i]) if valid else None for s, i in _AXLE_LTR_SIGNALS}
        if name == "WheelLoadsTractor":
            return self._wheel_loads(name, est.fn, valid)
        if name == "WheelLoadsTrailer":
            values = self._wheel_loads(name, est.fn, valid)
            values["RoadRoughness"] = clip("RoadRoughness", roughness_m_per_km)
            values["DynamicLoadCoefficient"] = clip("DynamicLoadCoefficient", dlc)
            return values
        return {
            "ServiceState": clip_int("ServiceState", int(status.state)),
            "ObserverConverged": int(bool(status.observer_converged)),
            "InputsFresh": status.inputs_fresh_bits,
            "E2eErrors": clip_int("E2eErrors", status.e2e_errors),
            "FramesDropped": clip_int("FramesDropped", status.frames_dropped),
            "CycleOverruns": clip_int("CycleOverruns", status.cycle_overruns),
        }

    def _wheel_loads(
        self, name: str, fn_n: npt.NDArray[np.float64], valid: bool
    ) -> dict[str, float | int | None]:
        """The wheel-load signals of ``name`` [kN] from the wheel loads ``fn_n`` (6,) [N]."""
        if not valid:
            return dict.fromkeys(_WHEEL_SIGNALS[name])
        clip = self._clip
        return {s: clip(s, fn_n[i] * _N_TO_KN) for s, i in _WHEEL_SIGNALS[name].items()}

    def _clip(self, signal: str, value: float) -> float | None:
        """``value`` [DBC unit] within the signal's DBC range; None for NaN.

        A clipped value is counted in :attr:`saturations`; the first one of
        each signal is logged.
        """
        v = float(value)
        if v != v:
            return None
        lo, hi = self._limits[signal]
        if lo <= v <= hi:
            return v
        self._saturated(signal, v, lo, hi)
        return lo if v < lo else hi

    def _clip_int(self, signal: str, value: int) -> int:
        """An integer ``value`` (enumeration, counter) within its DBC range, counted if clipped."""
        v = int(value)
        lo, hi = self._limits[signal]
        if lo <= v <= hi:
            return v
        self._saturated(signal, v, lo, hi)
        return int(lo if v < lo else hi)

    def _saturated(self, signal: str, value: float, lo: float, hi: float) -> None:
        """Count a clipped value of ``signal``; log the first one of each signal."""
        n = self.saturations.get(signal, 0)
        if n == 0:
            log.warning(
                "%s: %r is outside %r .. %r, clipped (further ones only counted)",
                signal,
                value,
                lo,
                hi,
            )
        self.saturations[signal] = n + 1
