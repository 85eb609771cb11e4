"""Live drive-log topics over the Foxglove WebSocket protocol (``rollover run --foxglove``).

The same topics, JSON Schemas and JSON bytes as the drive log
(:mod:`service.drivelog.topics`, :func:`service.drivelog.encode_json`), served by the
``foxglove-sdk`` WebSocket server, so that the Foxglove app can connect to
``ws://HOST:PORT`` and plot a drive as it happens.

The SDK (0.30) negotiates the WebSocket subprotocol ``foxglove.sdk.v1``, the
new name of the Foxglove WebSocket protocol v1 (the messages are those of
``foxglove.websocket.v1``); it rejects a client that offers only the old name
(HTTP 400), such as old Foxglove Studio or Lichtblick releases.

The server runs on the SDK's own (Rust) threads; :meth:`FoxgloveLive.publish`
only encodes the message and hands it over, and does not even encode when no
client is subscribed to the topic. A slow client loses its oldest messages
(the SDK's per-client backlog), never the caller's time. Each instance has its
own ``foxglove.Context``, so it does not mix with other Foxglove sinks in the
process.

Two things the SDK does not do are done here. **Origin**: the SDK accepts a
WebSocket upgrade whatever its ``Origin`` header, so any web page open in a
browser on the machine could read the topics (cross-site WebSocket hijacking).
The SDK therefore listens on a free loopback port only, and a small TCP gate
(:class:`_OriginGate`, an asyncio thread) listens where it was asked: it reads
the upgrade request, answers 403 to an ``Origin`` outside the allow-list, and
otherwise splices the connection to the SDK byte for byte. A request without an
``Origin`` is let through: browsers always send one, and a program can send any.
**Logging**: the SDK logs every connection and every malformed message; its
records are relayed through one :class:`~service.can.parser.RateLimitedLog`.
"""

import asyncio
import contextlib
import logging
import re
import threading
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Self
from urllib.parse import urlsplit

import foxglove

from service.can.parser import RateLimitedLog
from service.drivelog import encode_json
from service.drivelog.topics import MESSAGE_ENCODING, SCHEMA_ENCODING, TOPICS
from service.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol the server speaks (Foxglove WebSocket protocol v1)."""
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
"""The protocol's old name; offered by older clients, refused by this server."""

DEFAULT_ORIGINS = ("localhost", "127.0.0.1", "::1")
"""Hosts whose browser pages may connect (any scheme and port): this machine's."""
LOG_EVERY_S = 10.0
"""The SDK's log records are relayed at most once per logger and level per this [s]."""
HANDSHAKE_S = 5.0
"""Time a client has to send its upgrade request to the gate [s]."""
MAX_REQUEST_BYTES = 16384
"""Largest upgrade request the gate reads [bytes]; a longer one is dropped."""
_LOOPBACK = "127.0.0.1"

_ENDPOINT = re.compile(
    r"^(?:(?:\[(?P<ipv6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:\[\]\s]+)):)?(?P<port>\d+)$"
)


def parse_endpoint(text: str) -> tuple[str, int]:
    """``"[HOST:]PORT"`` -> ``(host, port)``; the host defaults to 127.0.0.1.

    An IPv6 host is written in brackets (``"[::1]:8765"``). Port 0 asks for a
    free port. Raises :class:`ConfigError` naming the value when it is not of
    that form or the port is outside 0..65535.
    """
    match = _ENDPOINT.match(text.strip())
    if match is None:
        raise ConfigError(f"--foxglove: {text!r} is not [HOST:]PORT (e.g. 8765 or 0.0.0.0:8765)")
    port = int(match["port"])
    if port > 65535:
        raise ConfigError(f"--foxglove: port {port} in {text!r} is outside 0..65535")
    return match["ipv6"] or match["host"] or DEFAULT_HOST, port


def parse_origins(text: str) -> tuple[str, ...]:
    """``"HOST_OR_ORIGIN,..."`` (``--foxglove-origin``) -> the allow-list entries, each
    a host (``app.foxglove.dev``: any scheme and port) or an origin
    (``https://app.foxglove.dev``), or ``*`` for any. Raises ConfigError on an empty one."""
    entries = tuple(e.strip().lower().rstrip("/") for e in text.split(","))
    if not all(entries):
        raise ConfigError(f"--foxglove-origin: an empty entry in {text!r}")
    return entries


def origin_allowed(origin: str, allowed: Sequence[str]) -> bool:
    """True when a browser's ``Origin`` header value matches an allow-list entry: the
    origin itself (``scheme://host[:port]``), its host, or ``*``."""
    origin = origin.strip().lower().rstrip("/")
    try:
        host = urlsplit(origin).hostname
    except ValueError:
        return "*" in allowed
    return "*" in allowed or origin in allowed or (host is not None and host in allowed)


class _SdkLogRelay(logging.Handler):
    """Takes the records of the SDK's ``foxglove.*`` loggers (not propagated) and logs
    them on this module's logger, at most one per SDK logger and level per
    :data:`LOG_EVERY_S` (the suppressed ones counted in the next)."""

    def __init__(self) -> None:
        super().__init__()
        self._limited = RateLimitedLog(log, LOG_EVERY_S)

    def emit(self, record: logging.LogRecord) -> None:
        self._limited.log(
            record.levelno,
            (record.name, record.levelno),
            "%s: %s",
            record.name,
            record.getMessage(),
        )

    @classmethod
    def install(cls) -> None:
        """Once per process, before the first server starts."""
        sdk = logging.getLogger("foxglove")
        if not any(isinstance(h, cls) for h in sdk.handlers):
            sdk.addHandler(cls())
            sdk.propagate = False


class _OriginGate:
    """The listening socket in front of the SDK's loopback server (module docstring):
    refuses an upgrade whose ``Origin`` is not allowed, splices the others to
    ``127.0.0.1:upstream_port``. Runs an asyncio loop on its own daemon thread; raises
    OSError when it cannot listen."""

    def __init__(self, host: str, port: int, upstream_port: int, origins: Sequence[str]) -> None:
        self._upstream_port = upstream_port
        self._origins = tuple(origins)
        self._refusals = RateLimitedLog(log, LOG_EVERY_S)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="foxglove-origin-gate", daemon=True
        )
        self._thread.start()
        try:
            self._server = asyncio.run_coroutine_threadsafe(
                asyncio.start_server(self._serve, host, port, limit=MAX_REQUEST_BYTES),
                self._loop,
            ).result()
        except BaseException:
            self._stop_loop()
            raise
        self.port = int(self._server.sockets[0].getsockname()[1])
        """The TCP port the gate listens on [-]."""

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        try:
            request = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HANDSHAKE_S)
        except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, OSError):
            writer.close()
            return
        origin = _header(request, b"origin")
        if origin is not None and not origin_allowed(origin, self._origins):
            self._refusals.warning(
                "origin", "Foxglove: refused %s: Origin %r is not allowed", peer, origin
            )
            writer.write(
                b"HTTP/1.1 403 Forbidden\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
            )
            with contextlib.suppress(OSError):
                await writer.drain()
            writer.close()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(_LOOPBACK, self._upstream_port)
        except OSError:
            writer.close()
            return
        up_writer.write(request)
        await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=HANDSHAKE_S)

    def close(self) -> None:
        """Stops listening and drops the spliced connections."""

        async def shutdown() -> None:
            self._server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(timeout=HANDSHAKE_S)
        self._stop_loop()
        self._loop.close()


def _header(request: bytes, name: bytes) -> str | None:
    """The value of header ``name`` (lower case) in an HTTP request head, or None."""
    for line in request.split(b"\r\n")[1:]:
        key, sep, value = line.partition(b":")
        if sep and key.strip().lower() == name:
            return value.strip().decode("latin-1")
    return None


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    """Copies ``reader`` to ``writer`` until either side closes."""
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    except OSError:
        pass
    finally:
        writer.close()


class FoxgloveLive:
    """A Foxglove WebSocket server advertising every drive-log topic of :data:`TOPICS`.

    ``host``/``port``: where to listen; port 0 picks a free port (see :attr:`port`);
    ``origins``: the browser origins allowed to connect (:func:`origin_allowed`).
    Raises :class:`ConfigError` when the server cannot listen there.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        origins: Sequence[str] = DEFAULT_ORIGINS,
    ) -> None:
        _SdkLogRelay.install()
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name="rollover", host=_LOOPBACK, port=0, context=self._context
            )
        except (RuntimeError, OverflowError, ValueError) as exc:
            raise ConfigError(f"--foxglove: cannot start the server ({exc})") from exc
        try:
            self._gate = _OriginGate(host, port, int(self._server.port), origins)
        except (OSError, OverflowError) as exc:
            self._server.stop()
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else "bad port"
            raise ConfigError(f"--foxglove: cannot listen on {host}:{port} ({reason})") from exc
        self._channels = {
            name: foxglove.Channel(
                name,
                schema=foxglove.Schema(
                    name=topic.schema_name,
                    encoding=SCHEMA_ENCODING,
                    data=encode_json(topic.schema),
                ),
                message_encoding=MESSAGE_ENCODING,
                context=self._context,
            )
            for name, topic in TOPICS.items()
        }
        self._port = self._gate.port
        self._closed = False
        self.published = 0
        """Messages handed to the server for at least one subscribed client (count)."""
        self.failures = 0
        """Messages that could not be published: unknown topic, not JSON, closed (count)."""
        log.info("Foxglove WebSocket server on ws://%s:%d", host, self._port)

    @property
    def port(self) -> int:
        """The TCP port the server listens on (the real one when 0 was asked for)."""
        return self._port

    @property
    def topics(self) -> tuple[str, ...]:
        """The advertised topics."""
        return tuple(self._channels)

    def publish(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Sends one message of a drive-log topic to the subscribed clients.

        ``log_time_ns``: the message's log time [ns], as in the drive log.
        Never blocks and never raises: a failure is counted in :attr:`failures`
        (logged at the 1st, 2nd, 4th, 8th … failure, so the journal is not flooded).
        """
        try:
            channel = self._channels[topic]
            if self._closed:
                raise RuntimeError("server closed")
            if not channel.has_sinks():
                return  # nobody subscribed: no need to encode
            channel.log(encode_json(message), log_time=int(log_time_ns))
        except Exception as exc:  # the 10 ms loop must not see any of these
            self.failures += 1
            if self.failures == 1 or self.failures & (self.failures - 1) == 0:
                log.warning(
                    "Foxglove publish on %r failed (%s: %s); %d failures so far",
                    topic,
                    type(exc).__name__,
                    exc,
                    self.failures,
                )
            return
        self.published += 1

    def close(self) -> None:
        """Unadvertises the topics and stops the server; idempotent."""
        if self._closed:
            return
        self._closed = True
        for channel in self._channels.values():
            channel.close()
        self._gate.close()
        self._server.stop()
        log.info(
            "Foxglove server stopped (%d published, %d failures)", self.published, self.failures
        )

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
