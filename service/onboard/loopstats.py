"""The service loop's statistics: counters since start and the latency samples.

:class:`LoopStats` counts what the loop did (frames, cycles, overruns, clock steps,
errors, the warnings it raised); :class:`LatencyProbe` stamps the trigger frame and
the ``RolloverWarning`` it led to and keeps the latency samples. Both are written
by :class:`~service.onboard.runtime.RolloverService` only, from its one loop thread;
the service's summary (CLI.md) reads them, ``/status`` and ``RolloverStatus`` carry
the counters.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.can.parser import TIME_GATE_S
from service.estimation.estimator import Estimate
from service.estimation.warning import WarningEvent

__all__ = ["LatencyProbe", "LoopStats"]

WARNINGS_KEPT = 10_000
"""Level changes kept for the summary (the latest) [-]."""
LATENCIES_KEPT = 100_000
"""Latency samples kept for the percentiles (the latest) [-]."""


@dataclass(slots=True, eq=False)
class LoopStats:
    """What the loop did since start; counts [-] unless a unit is given."""

    frames_rx: int = 0
    """Frames taken from the bus (all of them: inputs, management, error frames)."""
    frames_tx: int = 0
    """Frames the bus accepted from the service."""
    first_frame_t: float | None = None
    """Timestamp of the first frame received [s] (frame timebase; None: none yet)."""
    cycles: int = 0
    """Sensor cycles stepped (silent cycles not counted)."""
    closed_by: Counter[str] = field(default_factory=Counter)
    """Cycles by what closed them: complete, next (a frame missing), deadline."""
    overruns: int = 0
    """Cycles that took longer than a sensor cycle of wall time."""
    clock_steps: int = 0
    """Times the frames' timebase stepped back (a step the parser's time gate
    confirmed, :func:`~service.can.parser.time_gate`)."""
    loop_errors: int = 0
    """Unexpected exceptions caught in the loop (logged, the loop carries on)."""
    loop_error_logged_mono: float = -math.inf
    """When the latest of them was logged [s] (monotonic; the log is rate-limited)."""
    max_abs_ltr: float = 0.0
    """Largest |LTR| of any axle group in a valid estimate [-]."""
    warnings: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=WARNINGS_KEPT))
    """Level changes: {"t", "level", "name"} (the demo's JSON; the last 10 000)."""

    def note_estimate(self, est: Estimate) -> None:
        """A valid estimate: its largest |LTR| of an axle group into :attr:`max_abs_ltr`."""
        lmax = float(np.nanmax(np.abs(est.ltr_axles))) if np.isfinite(est.ltr_axles).any() else 0.0
        self.max_abs_ltr = max(self.max_abs_ltr, lmax)

    def note_warning(self, t: float, event: WarningEvent) -> None:
        """A level change at ``t`` [s] into :attr:`warnings`."""
        self.warnings.append({"t": t, "level": int(event.level), "name": event.name})


@dataclass(slots=True, eq=False)
class LatencyProbe:
    """Trigger frame received (its bus timestamp) → ``RolloverWarning`` sent, per
    complete cycle.

    A sample is the frame's age when taken from the bus (wall clock minus its stamp)
    plus the service's share (``perf_counter``). A sample whose age is not within
    [0, TIME_GATE_S] is skipped (:attr:`skipped`): its stamp is not on the wall clock
    (the clock that stamps the frames stepped, or the stamps come from another
    clock), so the difference says nothing about latency.
    """

    rx_perf: float = 0.0
    """``perf_counter`` when the latest frame was taken from the bus [s]."""
    rx_wall: float = 0.0
    """Wall clock (× speedup) when the latest frame was taken from the bus [s]."""
    warning_sent: float | None = None
    """``perf_counter`` when this cycle's ``RolloverWarning`` went out [s] (None: not yet)."""
    latencies_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCIES_KEPT))
    """The latency samples [ms]."""
    processing_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCIES_KEPT))
    """Trigger frame taken from the bus → ``RolloverWarning`` sent: the service's own
    share of the latency [ms]."""
    skipped: int = 0
    """Latency samples skipped for a stamp off the wall clock [-]."""

    def sample(self, frame_t: float, speedup: float) -> None:
        """A complete cycle whose trigger frame is stamped ``frame_t`` [s, frame
        timebase, × ``speedup``]: one sample, when its ``RolloverWarning`` went out."""
        if self.warning_sent is None:
            return
        own_ms = (self.warning_sent - self.rx_perf) * 1e3
        age_s = (self.rx_wall - frame_t) / speedup
        if 0.0 <= age_s <= TIME_GATE_S:
            self.latencies_ms.append(age_s * 1e3 + own_ms)
        else:
            self.skipped += 1
        self.processing_ms.append(own_ms)

    def summary(self) -> dict[str, Any]:
        """The summary's latency figures, in its order: the percentiles [ms] (None before
        the first sample) and the skipped count."""
        return {
            "latency_ms_p50": _percentile(self.latencies_ms, 50),
            "latency_ms_p99": _percentile(self.latencies_ms, 99),
            "latency_skipped": self.skipped,
            "processing_ms_p50": _percentile(self.processing_ms, 50),
            "processing_ms_p99": _percentile(self.processing_ms, 99),
        }


def _percentile(values: Iterable[float], q: float) -> float | None:
    """The ``q`` th percentile of the finite ``values`` (same unit), None when there is none."""
    finite = np.fromiter(values, float)
    finite = finite[np.isfinite(finite)]
    return float(np.percentile(finite, q)) if finite.size else None
