"""A small ``sd_notify(3)`` writer: readiness, watchdog and status for systemd.

deploy/rollover.service runs the service as ``Type=notify`` with ``WatchdogSec=``:
the service sends ``READY=1`` once its bus is open and its J1939 address claim has
settled (sensor traffic or not), ``STATUS=`` when its state or DTCs change, and
``WATCHDOG=1`` from its loop at least twice per watchdog interval
(:meth:`SystemdNotifier.watchdog_interval_s`).

The protocol is one datagram per message on the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace). Outside
systemd the variable is unset and every call does nothing. A send error never
reaches the caller (the 10 ms loop): it is logged once and counted in
:attr:`SystemdNotifier.send_errors`.
"""

import logging
import os
import socket

log = logging.getLogger(__name__)


class SystemdNotifier:
    """Sends ``sd_notify`` messages to the service manager (or does nothing without one).

    ``socket_path``: the socket to notify (a path, or ``@name`` for the abstract
    namespace); ``None`` (the default) takes ``$NOTIFY_SOCKET``, ``""`` disables.
    """

    def __init__(self, socket_path: str | None = None) -> None:
        path = os.environ.get("NOTIFY_SOCKET") if socket_path is None else socket_path
        self.send_errors = 0
        """Messages that could not be sent (count)."""
        self._address: str | bytes | None = None
        self._sock: socket.socket | None = None
        if path:
            # A leading "@" names a socket in the abstract namespace (leading NUL byte).
            self._address = b"\0" + path[1:].encode() if path.startswith("@") else path
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        """True when there is a notification socket to send to."""
        return self._sock is not None

    def notify(self, message: str) -> bool:
        """Sends one raw message (``KEY=VALUE`` lines); True if it was sent.

        Never raises: failures are logged once and counted in :attr:`send_errors`.
        """
        if self._sock is None or self._address is None:
            return False
        try:
            self._sock.sendto(message.encode(), self._address)
        except OSError as exc:
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning(
                    "sd_notify to %r failed (%s); counting further failures", self._address, exc
                )
            return False
        return True

    def ready(self, status: str = "") -> bool:
        """Start-up is complete (``READY=1``), with an optional status line."""
        return self.notify("READY=1" + (f"\nSTATUS={_one_line(status)}" if status else ""))

    def watchdog(self) -> bool:
        """The keep-alive ping (``WATCHDOG=1``)."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """The service is shutting down (``STOPPING=1``)."""
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        """A one-line status that ``systemctl status`` shows (``STATUS=...``)."""
        return self.notify(f"STATUS={_one_line(text)}")

    @staticmethod
    def watchdog_interval_s() -> float | None:
        """The watchdog timeout [s] that systemd set for this process, or None.

        From ``$WATCHDOG_USEC`` [µs], valid only when ``$WATCHDOG_PID`` is unset or
        this process's PID. Ping at least every half of it.
        """
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        if not usec:
            return None
        try:
            if pid and int(pid) != os.getpid():
                return None
            value = int(usec)
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_USEC=%r / WATCHDOG_PID=%r", usec, pid)
            return None
        return value / 1e6 if value > 0 else None

    def close(self) -> None:
        """Closes the socket; later calls do nothing."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.splitlines())
