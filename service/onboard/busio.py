"""The service's CAN bus: opened with receive filters, rebuilt when it breaks.

A SocketCAN socket whose interface went down (``ip link set can0 down``, a USB
adapter unplugged) raises :class:`can.CanOperationError` on every call and never
heals by itself: :class:`BusLink` closes it and opens a new one with exponential
backoff, and reports ``up = False`` meanwhile, so that the service can say
Degraded. Receive filters are installed at every open: in the kernel on SocketCAN
(foreign traffic never reaches Python), by python-can in software elsewhere.

The receive path is bounded: frames wait in the kernel socket's buffer (SocketCAN)
or the interface's own queue until the service's loop takes them, one at a time.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import can

from service.errors import BusError

log = logging.getLogger(__name__)

BACKOFF_MIN_S = 0.1
"""First wait before reopening a broken bus [s]."""
BACKOFF_MAX_S = 2.0
"""Longest wait between reopen attempts [s]."""


def bus_factory(
    interface: str,
    channel: str,
    *,
    bitrate: int | None = None,
    filters: Sequence[dict[str, Any]] | None = None,
    **kwargs: Any,
) -> Callable[[], can.BusABC]:
    """A function that opens ``interface``/``channel`` with ``filters`` (python-can
    ``can_filters``); raises :class:`BusError` naming the interface when it cannot."""

    def open_bus() -> can.BusABC:
        extra = dict(kwargs)
        if bitrate is not None:
            extra["bitrate"] = bitrate
        try:
            return can.Bus(
                interface=interface,
                channel=channel,
                can_filters=list(filters) if filters else None,
                **extra,
            )
        except (can.CanError, OSError, ImportError, ValueError, TypeError) as exc:
            raise BusError(f"cannot open CAN bus {interface}:{channel}: {exc}") from exc

    return open_bus


class BusLink:
    """A python-can bus that is rebuilt with backoff after an operation error.

    open_bus: opens the bus (see :func:`bus_factory`); the first open happens in
    the constructor and its :class:`BusError` propagates (a wrong channel is a
    configuration error); later failures are retried.
    """

    def __init__(self, open_bus: Callable[[], can.BusABC]) -> None:
        self._open = open_bus
        self.bus: can.BusABC | None = open_bus()
        self.rebuilds = 0
        """Successful reopens after a failure."""
        self.failures = 0
        """Operation errors seen (receive or send)."""
        self.send_errors = 0
        """Frames that could not be sent."""
        self._retry_at = 0.0
        self._backoff = BACKOFF_MIN_S

    @property
    def up(self) -> bool:
        """The bus is open and has not failed since."""
        return self.bus is not None

    def _broken(self, exc: Exception) -> None:
        self.failures += 1
        if self.bus is not None:
            log.warning("CAN bus failed (%s); rebuilding it", exc)
            try:
                self.bus.shutdown()
            except (can.CanError, OSError) as close_exc:  # a dead socket may fail to close
                log.debug("closing the broken bus: %s", close_exc)
            self.bus = None
            self._backoff = BACKOFF_MIN_S
        self._retry_at = time.monotonic() + self._backoff

    def _reopen(self) -> bool:
        now = time.monotonic()
        if now < self._retry_at:
            return False
        try:
            self.bus = self._open()
        except BusError as exc:
            self._backoff = min(self._backoff * 2, BACKOFF_MAX_S)
            self._retry_at = now + self._backoff
            log.debug("reopen failed: %s (next try in %.1f s)", exc, self._backoff)
            return False
        self.rebuilds += 1
        log.info("CAN bus rebuilt (%d rebuilds so far)", self.rebuilds)
        return True

    def recv(self, timeout_s: float) -> can.Message | None:
        """The next frame, or None after ``timeout_s`` [s] (or while the bus is down)."""
        if self.bus is None and not self._reopen():
            time.sleep(min(timeout_s, max(0.0, self._retry_at - time.monotonic())))
            return None
        assert self.bus is not None
        try:
            return self.bus.recv(timeout_s)
        except (can.CanError, OSError) as exc:  # some interfaces raise plain CanError
            self._broken(exc)
            return None

    def send(self, msg: can.Message) -> bool:
        """Send one frame; False (counted) when the bus is down or the send failed."""
        if self.bus is None:
            self.send_errors += 1
            return False
        try:
            self.bus.send(msg, timeout=0.0)
        except can.CanTimeoutError:  # a full transmit queue (serial, neoVI, ...): not broken
            self.send_errors += 1
            return False
        except can.CanOperationError as exc:
            self.send_errors += 1
            if "buffer" not in str(exc).lower():  # a full TX queue is not a broken bus
                self._broken(exc)
            return False
        except OSError as exc:
            self.send_errors += 1
            self._broken(exc)
            return False
        return True

    def close(self) -> None:
        """Shut the bus down."""
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
