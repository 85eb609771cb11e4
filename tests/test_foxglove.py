"""service.onboard.foxglove_live against a real Foxglove WebSocket client (``websockets``).

Protocol v1 (subprotocol ``foxglove.sdk.v1``, formerly ``foxglove.websocket.v1``; a
client offers both, as the Foxglove app does): the server sends JSON text messages
``serverInfo`` and ``advertise``; the client sends ``subscribe``; the server
then sends binary Message Data frames: opcode 0x01, subscription id (uint32
LE), log time (uint64 LE, ns), payload.
"""

import asyncio
import json
import logging
import math
import re
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from websockets.asyncio.client import ClientConnection, connect

from service.drivelog.topics import SCHEMA_ENCODING, TOPICS
from service.errors import ConfigError
from service.onboard.foxglove_live import (
    LEGACY_SUBPROTOCOL,
    SUBPROTOCOL,
    FoxgloveLive,
    parse_endpoint,
)

TIMEOUT_S = 10.0
OFFERED = [SUBPROTOCOL, LEGACY_SUBPROTOCOL]


@pytest.fixture
def live() -> Iterator[FoxgloveLive]:
    server = FoxgloveLive(port=0)
    try:
        yield server
    finally:
        server.close()


def _estimate(t: float) -> dict[str, Any]:
    return {
        "t": t,
        "qd": np.linspace(-0.1, 0.1, 8),  # the service hands NumPy arrays over
        "fn": [31000.0, 30500.0, 52000.0, 51000.0, 40000.0, 41000.0],
        "ltr_axles": [0.01, -0.02, math.nan],  # NaN: undefined -> JSON null
        "ltr_vehicle": 0.005,
        "ttr": None,
        "valid": True,
    }


def _expected_json(message: dict[str, Any]) -> dict[str, Any]:
    out = dict(message)
    out["qd"] = [float(x) for x in message["qd"]]
    out["ltr_axles"] = [None if math.isnan(x) else x for x in message["ltr_axles"]]
    return out


async def _next_text(ws: ClientConnection, op: str) -> dict[str, Any]:
    while True:
        raw = await asyncio.wait_for(ws.recv(), TIMEOUT_S)
        if isinstance(raw, str):
            message = json.loads(raw)
            if message.get("op") == op:
                return message


async def _subscribe_and_receive(
    live: FoxgloveLive, topic: str, log_time_ns: int, message: dict[str, Any]
) -> tuple[dict[str, Any], int, int, bytes]:
    """Connects, subscribes to ``topic``, publishes until a Message Data frame arrives."""
    async with connect(
        f"ws://127.0.0.1:{live.port}", subprotocols=OFFERED, open_timeout=TIMEOUT_S
    ) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        advertise = await _next_text(ws, "advertise")
        channels = {c["topic"]: c for c in advertise["channels"]}
        subscription_id = 7
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": subscription_id, "channelId": channels[topic]["id"]}],
                }
            )
        )
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            # the subscription reaches the server's thread asynchronously: publish until seen
            live.publish(topic, log_time_ns, message)
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.05)
            except TimeoutError:
                assert time.monotonic() < deadline, "no message data within the timeout"
                continue
            if isinstance(raw, bytes) and raw[:1] == b"\x01":
                sub_id, log_time = struct.unpack_from("<IQ", raw, 1)
                return advertise, sub_id, log_time, raw[13:]


def test_advertises_every_drive_log_topic_with_its_schema(live: FoxgloveLive) -> None:
    async def main() -> dict[str, Any]:
        async with connect(
            f"ws://127.0.0.1:{live.port}", subprotocols=OFFERED, open_timeout=TIMEOUT_S
        ) as ws:
            return await _next_text(ws, "advertise")

    advertise = asyncio.run(asyncio.wait_for(main(), TIMEOUT_S))
    channels = {c["topic"]: c for c in advertise["channels"]}
    assert set(channels) == set(TOPICS)
    for name, topic in TOPICS.items():
        channel = channels[name]
        assert channel["encoding"] == "json"
        assert channel["schemaName"] == topic.schema_name
        assert channel["schemaEncoding"] == SCHEMA_ENCODING
        assert json.loads(channel["schema"]) == topic.schema


def test_estimate_round_trip(live: FoxgloveLive) -> None:
    message = _estimate(12.34)
    log_time_ns = 12_340_000_000
    _adv, sub_id, log_time, payload = asyncio.run(
        asyncio.wait_for(
            _subscribe_and_receive(live, "/estimate", log_time_ns, message), 2 * TIMEOUT_S
        )
    )
    assert sub_id == 7
    assert log_time == log_time_ns
    assert json.loads(payload) == _expected_json(message)
    assert live.published >= 1
    assert live.failures == 0


def test_no_subscriber_costs_nothing_and_fails_nothing(live: FoxgloveLive) -> None:
    for i in range(100):
        live.publish("/estimate", i * 10_000_000, _estimate(i * 0.01))
    assert live.published == 0  # nobody subscribed: not even encoded
    assert live.failures == 0


def test_publish_never_raises(live: FoxgloveLive) -> None:
    live.publish("/no/such/topic", 0, {"t": 0.0})
    assert live.failures == 1
    live.close()
    live.publish("/estimate", 0, _estimate(0.0))
    assert live.failures == 2
    live.close()  # idempotent


def test_port_in_use_is_a_config_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=str(port)):
            FoxgloveLive(port=port)


def test_two_servers_at_once() -> None:
    with FoxgloveLive(port=0) as a, FoxgloveLive(port=0) as b:
        assert a.port != b.port
        assert a.port > 0 and b.port > 0


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("8765", ("127.0.0.1", 8765)),
        ("0", ("127.0.0.1", 0)),
        ("0.0.0.0:9000", ("0.0.0.0", 9000)),
        ("localhost:8765", ("localhost", 8765)),
        ("[::1]:8765", ("::1", 8765)),
        (" 8765 ", ("127.0.0.1", 8765)),
    ],
)
def test_parse_endpoint(text: str, expected: tuple[str, int]) -> None:
    assert parse_endpoint(text) == expected


@pytest.mark.parametrize(
    "text", ["", "abc", "host:", ":8765", "::1:8765", "65536", "1.2.3.4:-1", "h:80:90", "80x"]
)
def test_parse_endpoint_rejects(text: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(repr(text))):
        parse_endpoint(text)


def test_a_client_with_only_the_old_protocol_name_is_refused(live: FoxgloveLive) -> None:
    """Documents the SDK's behaviour (docs/deviations.md says which clients cannot connect)."""
    from websockets.exceptions import InvalidStatus

    async def main() -> None:
        async with connect(
            f"ws://127.0.0.1:{live.port}",
            subprotocols=[LEGACY_SUBPROTOCOL],
            open_timeout=TIMEOUT_S,
        ):
            pass

    with pytest.raises(InvalidStatus, match="400"):
        asyncio.run(asyncio.wait_for(main(), TIMEOUT_S))


# ---------------------------------------------------------------- hostile clients


class _RootRecords(logging.Handler):
    """What reaches the root logger's handlers (the CLI's stderr, the journal)."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_flood_of_clients_and_malformed_messages_is_logged_rate_limited() -> None:
    """Before: every connection, disconnection and malformed message was a log line
    (365 for these 20 clients, 1 196 in the issue's test); now at most one line per
    SDK logger and level per LOG_EVERY_S, the rest counted in the next line."""
    root, seen = logging.getLogger(), _RootRecords()
    old_level = root.level
    root.setLevel(logging.INFO)
    root.addHandler(seen)
    clients, bad_per_client = 20, 15

    async def one(port: int) -> None:
        async with connect(
            f"ws://127.0.0.1:{port}", subprotocols=OFFERED, open_timeout=TIMEOUT_S
        ) as ws:
            await _next_text(ws, "advertise")
            for _ in range(bad_per_client // 3):
                await ws.send("not json {")
                await ws.send(json.dumps({"op": "bogus"}))
                await ws.send(b"\x99garbage")

    async def flood(port: int) -> None:
        await asyncio.wait_for(asyncio.gather(*(one(port) for _ in range(clients))), TIMEOUT_S)

    try:
        with FoxgloveLive(port=0) as server:
            asyncio.run(flood(server.port))
            time.sleep(0.5)  # the SDK's threads log the last of them
    finally:
        root.removeHandler(seen)
        root.setLevel(old_level)
    records = [r for r in seen.records if r.name.startswith(("foxglove", "service.foxglove"))]
    assert len(records) < 20, [r.getMessage() for r in records]
    assert any("more since last report" in r.getMessage() for r in records) or len(records) < 10


async def _handshake(port: int, origin: str | None) -> str:
    """The server's answer to a WebSocket upgrade with this Origin: 'accepted' or the
    HTTP status of the refusal."""
    from websockets.exceptions import InvalidStatus

    try:
        async with connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=OFFERED,
            origin=origin,  # type: ignore[arg-type]
            open_timeout=TIMEOUT_S,
        ) as ws:
            await _next_text(ws, "serverInfo")
            return "accepted"
    except InvalidStatus as exc:
        return str(exc.response.status_code)


@pytest.mark.parametrize(
    ("origin", "expected"),
    [
        (None, "accepted"),  # not a browser: any program can claim any Origin
        ("http://localhost:8080", "accepted"),
        ("http://127.0.0.1", "accepted"),
        ("http://[::1]:3000", "accepted"),
        ("https://evil.example", "403"),
        ("http://localhost.evil.example", "403"),
        ("null", "403"),
    ],
)
def test_a_browser_origin_is_checked_against_the_allow_list(
    live: FoxgloveLive, origin: str | None, expected: str
) -> None:
    """Before: every Origin was accepted, so any web page open in a browser on the
    machine could read the live topics (cross-site WebSocket hijacking)."""
    assert asyncio.run(asyncio.wait_for(_handshake(live.port, origin), TIMEOUT_S)) == expected


def test_the_allow_list_is_configurable() -> None:
    with FoxgloveLive(port=0, origins=("app.foxglove.dev",)) as server:
        for origin, expected in [
            ("https://app.foxglove.dev", "accepted"),
            ("http://localhost:8080", "403"),
        ]:
            got = asyncio.run(asyncio.wait_for(_handshake(server.port, origin), TIMEOUT_S))
            assert got == expected, origin
