"""The service loop's own schedules besides the output frames': the ``/status`` topic,
systemd's READY/STATUS=/WATCHDOG, the road figures sent on the bus, a DM1 change
waiting for an address, and the live view's frame-rate window.

:class:`Housekeeping` holds when each is next due and what was last sent;
:class:`~service.onboard.runtime.RolloverService` asks it once per cycle. The output
frames' own schedules are :class:`~service.onboard.outputs.OutputScheduler`'s.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from service.road.roadstats import RoadStats

__all__ = ["ROAD_STATS_PERIOD_S", "Housekeeping"]

ROAD_STATS_PERIOD_S = 0.1
"""How often the road roughness and DLC sent on the bus are re-read [s] (a read walks
the windows; they are window figures over 100 m and 10 s, slow to change)."""
RATE_WINDOW_CYCLES = 128
"""Cycles the live view's frame rates are averaged over [-]."""


@dataclass(slots=True, eq=False)
class Housekeeping:
    """What is due when; frame-timebase times [s] unless said (see the module docstring)."""

    status_period_s: float
    """Period of the ``/status`` topic [s]."""
    next_status_t: float = -math.inf
    """When the next ``/status`` is due [s] (absolute schedule)."""
    next_watchdog_mono: float = 0.0
    """When the next WATCHDOG=1 is due [s] (monotonic clock)."""
    ready_sent: bool = False
    """READY=1 has been sent."""
    status_sent: str = ""
    """The STATUS= line last sent."""
    dm1_pending: bool = False
    """The active DTCs changed since the last DM1 sent (remembered until there is an
    address to send from)."""
    road: tuple[float, float] = (math.nan, math.nan)
    """The road figures on the bus: roughness (IRI) [m/km] and DLC [-]."""
    road_next_t: float = -math.inf
    """When :attr:`road` is next re-read [s]."""
    rate_window: deque[tuple[float, int, int]] = field(
        default_factory=lambda: deque(maxlen=RATE_WINDOW_CYCLES)
    )
    """(monotonic time [s], frames received, frames sent) of the latest cycles [-]."""

    def status_due(self, t: float) -> bool:
        """``/status`` is due at ``t`` [s]; when it is, its next slot is taken (absolute
        schedule, no burst after a gap)."""
        if t < self.next_status_t:
            return False
        self.next_status_t = max(self.next_status_t + self.status_period_s, t)
        return True

    def road_figures(self, t: float, roadstats: RoadStats) -> tuple[float, float]:
        """:attr:`road` at ``t`` [s], re-read from ``roadstats`` every
        :data:`ROAD_STATS_PERIOD_S` (the window figures change slowly: 10 Hz is plenty)."""
        if t >= self.road_next_t:
            self.road = (roadstats.iri_m_per_km, roadstats.dlc)
            self.road_next_t = t + ROAD_STATS_PERIOD_S
        return self.road

    def watchdog_due(self, now_mono: float, period_s: float) -> bool:
        """WATCHDOG=1 is due at ``now_mono`` [s, monotonic]; when it is, the next is
        ``period_s`` [s] later."""
        if now_mono < self.next_watchdog_mono:
            return False
        self.next_watchdog_mono = now_mono + period_s
        return True

    def rates(self, now_mono: float, frames_rx: int, frames_tx: int) -> tuple[float, float]:
        """Frames received and sent per second [1/s] over the window, with this cycle's
        counts (at ``now_mono`` [s], monotonic) taken in."""
        self.rate_window.append((now_mono, frames_rx, frames_tx))
        t0, rx0, tx0 = self.rate_window[0]
        span = now_mono - t0
        if span > 0:
            return (frames_rx - rx0) / span, (frames_tx - tx0) / span
        return 0.0, 0.0

    def restart(self) -> None:
        """The frames' timebase stepped back: ``/status`` and the road figures are due now."""
        self.next_status_t = self.road_next_t = -math.inf
