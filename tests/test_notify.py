"""service.onboard.notify: sd_notify datagrams on real AF_UNIX sockets (path and abstract), and
from a
real subprocess with the sender credentials that systemd's NotifyAccess=main checks."""

import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.onboard.notify import SystemdNotifier

TIMEOUT_S = 10.0
REPO = Path(__file__).resolve().parent.parent


def _receiver(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.settimeout(TIMEOUT_S)
    sock.bind(address)
    return sock


@pytest.fixture
def path_socket() -> Iterator[tuple[str, socket.socket]]:
    """A datagram socket bound to a path (short: sun_path holds 108 bytes)."""
    with tempfile.TemporaryDirectory(prefix="sdn") as tmp:
        path = os.path.join(tmp, "notify")
        sock = _receiver(path)
        try:
            yield path, sock
        finally:
            sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, socket.socket]]:
    """A datagram socket in the abstract namespace; NOTIFY_SOCKET spells it with '@'."""
    name = f"rollover-test-{os.getpid()}-{uuid.uuid4().hex}"
    sock = _receiver(b"\0" + name.encode())
    try:
        yield "@" + name, sock
    finally:
        sock.close()


def _recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


@pytest.mark.parametrize("which", ["path_socket", "abstract_socket"])
def test_ready_watchdog_stopping_status(which: str, request: pytest.FixtureRequest) -> None:
    address, sock = request.getfixturevalue(which)
    notifier = SystemdNotifier(address)
    assert notifier.enabled
    assert notifier.ready("first good cycle")
    assert _recv(sock) == "READY=1\nSTATUS=first good cycle"
    assert notifier.watchdog()
    assert _recv(sock) == "WATCHDOG=1"
    assert notifier.status("running\n3 inputs fresh")
    assert _recv(sock) == "STATUS=running 3 inputs fresh"  # one line: a newline would end it
    assert notifier.stopping()
    assert _recv(sock) == "STOPPING=1"
    assert notifier.ready()
    assert _recv(sock) == "READY=1"
    assert notifier.send_errors == 0
    notifier.close()
    assert not notifier.enabled
    assert not notifier.watchdog()


def test_default_is_the_environment(
    path_socket: tuple[str, socket.socket], monkeypatch: pytest.MonkeyPatch
) -> None:
    address, sock = path_socket
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    notifier = SystemdNotifier()
    assert notifier.enabled
    notifier.watchdog()
    assert _recv(sock) == "WATCHDOG=1"


def test_disabled_without_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    for notifier in (SystemdNotifier(), SystemdNotifier("")):
        assert not notifier.enabled
        assert not notifier.ready()
        assert not notifier.watchdog()
        assert notifier.send_errors == 0


def test_send_error_is_counted_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    with tempfile.TemporaryDirectory(prefix="sdn") as tmp:
        notifier = SystemdNotifier(os.path.join(tmp, "nobody-listens"))
        with caplog.at_level(logging.WARNING, logger="service.onboard.notify"):
            results = [notifier.watchdog() for _ in range(5)]
    assert results == [False] * 5
    assert notifier.send_errors == 5
    warnings = [r for r in caplog.records if r.name == "service.onboard.notify"]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]


def test_watchdog_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    notifier = SystemdNotifier("")
    assert notifier.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert notifier.watchdog_interval_s() == pytest.approx(2.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert notifier.watchdog_interval_s() == pytest.approx(2.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))  # meant for another process
    assert notifier.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    monkeypatch.setenv("WATCHDOG_USEC", "two seconds")
    assert notifier.watchdog_interval_s() is None
    monkeypatch.setenv("WATCHDOG_USEC", "0")
    assert notifier.watchdog_interval_s() is None


@pytest.mark.parametrize("which", ["path_socket", "abstract_socket"])
def test_subprocess_ready_with_credentials(which: str, request: pytest.FixtureRequest) -> None:
    """A child process sends READY=1; the kernel's credentials name that process as sender.

    systemd accepts a message under NotifyAccess=main only from the main PID, which it
    learns from exactly these credentials (SO_PASSCRED / SCM_CREDENTIALS).
    """
    address, sock = request.getfixturevalue(which)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    code = (
        "from service.onboard.notify import SystemdNotifier\n"
        "n = SystemdNotifier()\n"
        "assert n.enabled\n"
        "assert n.ready('up')\n"
    )
    env = {**os.environ, "NOTIFY_SOCKET": address, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=REPO)
    try:
        data, ancdata, _flags, _addr = sock.recvmsg(4096, socket.CMSG_SPACE(12))
        assert child.wait(timeout=TIMEOUT_S) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=TIMEOUT_S)
    assert data == b"READY=1\nSTATUS=up"
    creds = [
        d
        for level, kind, d in ancdata
        if (level, kind) == (socket.SOL_SOCKET, socket.SCM_CREDENTIALS)
    ]
    assert creds, "no SCM_CREDENTIALS"
    pid, uid, _gid = struct.unpack("3i", creds[0][:12])
    assert pid == child.pid
    assert uid == os.getuid()


def _messages_until(sock: socket.socket, done, deadline_s: float) -> list[str]:  # type: ignore[no-untyped-def]
    """Datagrams from ``sock`` until ``done(messages)`` is true or ``deadline_s`` passes."""
    got: list[str] = []
    end = time.monotonic() + deadline_s
    while not done(got) and time.monotonic() < end:
        sock.settimeout(max(0.01, end - time.monotonic()))
        try:
            got.append(_recv(sock))
        except TimeoutError:
            break
    return got


@pytest.mark.slow
def test_ready_and_watchdog_with_silent_sensors(path_socket: tuple[str, socket.socket]) -> None:
    """`rollover run` on a virtual bus where no sensor ever sends: READY once the bus is
    open and the address claimed (not after a first sensor cycle that never comes, which
    made systemd restart the unit every TimeoutStartSec=), STATUS says Degraded with the
    timeout DTCs, and WATCHDOG=1 keeps coming while the loop runs without cycles."""
    address, sock = path_socket
    env = {
        **os.environ,
        "NOTIFY_SOCKET": address,
        "WATCHDOG_USEC": "1000000",  # 1 s: a ping at least every 0.5 s
        "PYTHONPATH": str(REPO),
        "PYTHONUNBUFFERED": "1",
    }
    env.pop("WATCHDOG_PID", None)
    channel = f"silent-{uuid.uuid4().hex[:8]}"
    cmd = [sys.executable, "-m", "service.cli", "run", "--interface", "virtual"]
    child = subprocess.Popen(
        [*cmd, "--channel", channel], env=env, cwd=REPO, stderr=subprocess.PIPE, text=True
    )
    assert child.stderr is not None
    try:
        started = time.monotonic()
        ready = _messages_until(sock, lambda m: any(x.startswith("READY=1") for x in m), 180.0)
        ready_s = time.monotonic() - started
        assert ready and ready[-1].startswith("READY=1"), ready
        assert "SA 0x2a" in ready[-1]
        # then the timeout DTCs, one timeout after start, and the pings
        later = _messages_until(
            sock, lambda m: sum(x == "WATCHDOG=1" for x in m) >= 6 and "520198" in str(m), 30.0
        )
        child.send_signal(signal.SIGTERM)
        rc = child.wait(timeout=30)
        err = child.stderr.read()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=TIMEOUT_S)
    assert rc == 0, err[-2000:]
    print(f"READY {ready_s:.2f} s after the start (warm-up included)")
    assert sum(m == "WATCHDOG=1" for m in later) >= 6
    status = [m for m in ready + later if "STATUS=" in m][-1]
    assert "STATUS=Degraded, SA 0x2a" in status
    for dtc in ("520192/9", "520193/9", "520197/9", "520198/9"):
        assert dtc in status, status


def test_the_watchdog_stops_when_the_loop_stalls(path_socket: tuple[str, socket.socket]) -> None:
    """The pings come from the loop itself: while one turn of the loop hangs (here a
    slow live-view hook, as any stuck call would), no WATCHDOG=1 goes out even though
    other threads run; once it returns, the pings resume."""
    from service.onboard.runtime import RolloverService, ServiceConfig, open_link
    from service.vehicle.params import load_vehicle

    address, sock = path_socket
    entered, release, stop = threading.Event(), threading.Event(), threading.Event()
    stall = threading.Event()

    def on_cycle(_view: object) -> None:
        if stall.is_set():
            stall.clear()
            entered.set()
            release.wait(TIMEOUT_S)

    link = open_link("virtual", f"stall-{uuid.uuid4().hex[:8]}", None)
    service = RolloverService(
        link,
        load_vehicle(),
        ServiceConfig(watchdog_s=0.02),
        notifier=SystemdNotifier(address),
        on_cycle=on_cycle,
    )
    loop = threading.Thread(target=service.run, args=(stop,), daemon=True)
    loop.start()
    try:
        before = _messages_until(sock, lambda m: sum(x == "WATCHDOG=1" for x in m) >= 3, 60.0)
        assert before[0].startswith("READY=1") and before.count("WATCHDOG=1") >= 3
        stall.set()
        assert entered.wait(TIMEOUT_S)
        sock.setblocking(False)  # drop what was sent before the stall
        while True:
            try:
                sock.recv(4096)
            except BlockingIOError:
                break
        sock.setblocking(True)
        during = _messages_until(sock, lambda m: False, 0.5)
        release.set()
        after = _messages_until(sock, lambda m: "WATCHDOG=1" in m, TIMEOUT_S)
    finally:
        release.set()
        stop.set()
        loop.join(TIMEOUT_S)
        link.close()
    assert "WATCHDOG=1" not in during, during
    assert "WATCHDOG=1" in after
