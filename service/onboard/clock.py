"""The service's clocks: the frames' timebase carried on by the monotonic clock, and
the clock of its output schedules.

Frame timestamps (python-can's wall-clock reception time, kernel timestamps on
SocketCAN) drive the estimator and every time in the outputs; between frames the
service's "now" is the monotonic clock carried on from the latest accepted frame's
timestamp (:meth:`ServiceClock.now`), so a wall clock step neither fires every
deadline at once nor stops them. The output and DM1 schedules run on the monotonic
clock itself (:meth:`ServiceClock.schedule_now`), which no stamp moves. Both are
scaled by the speedup (sensor seconds per wall second).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["ServiceClock"]


@dataclass(slots=True, eq=False)
class ServiceClock:
    """The service's own clock, or a replay's or a test's (``external``).

    speedup: sensor seconds per wall second [-]; offset: the frame timebase minus the
    scaled monotonic clock [s], from the wall clock at start (:meth:`started`), then
    from every frame received (:meth:`follow`); external: a clock on the frames'
    timebase [s] that replaces both (None: the service's own).
    """

    speedup: float
    offset: float
    external: Callable[[], float] | None = None

    @classmethod
    def started(cls, speedup: float, external: Callable[[], float] | None = None) -> ServiceClock:
        """The clock at start: the frame timebase taken from the wall clock."""
        return cls(speedup, (time.time() - time.monotonic()) * speedup, external)

    def now(self) -> float:
        """The frames' timebase now [s]: the monotonic clock carried on from the latest
        accepted frame's timestamp. Deadlines follow the frames, not the wall clock, so
        a wall clock step (the kernel stamps SocketCAN frames with it) neither fires
        every deadline at once nor stops them; a far stamp moves nothing (the parser's
        time gate), a step the gate confirms restarts the schedules."""
        return time.monotonic() * self.speedup + self.offset

    def schedule_now(self) -> float:
        """The output and DM1 schedules' clock [s]: on the service's own clock the
        monotonic clock (sensor seconds), which no stamp moves, so that stamps jittered
        back do not pull the schedules back; the external clock otherwise."""
        external = self.external
        return time.monotonic() * self.speedup if external is None else external()

    def follow(self, frame_now: float) -> None:
        """Carry :meth:`now` on from ``frame_now`` [s], an accepted frame's time."""
        self.offset = frame_now - time.monotonic() * self.speedup
