"""Recording failures never stop the service: a real ``rollover run`` on python-can's
virtual bus with a full disk (``RLIMIT_FSIZE``: every write past the limit fails, as on
a full file system), a path no directory can be made at, symlinks and directories named
like drives; the size budget during a drive; ``/status`` and DM1 of a failed recording.

Tests run as root, so a chmod'ed directory would not stop the writes: the "read-only"
case is a path under a regular file (ENOTDIR), the "full disk" one the file size limit.
"""

from __future__ import annotations

import contextlib
import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from service_harness import Harness
from test_dm1 import decode, dtcs_of

from service.can.faults import Fault
from service.drivelog import DriveLogReader
from service.onboard.recorder import Recorder

REPO = Path(__file__).parent.parent
DTC_LINE = "DTC active: RECORDING_FAILURE"
ROLLOVER = (sys.executable, "-m", "service.cli")


@pytest.fixture(scope="module", autouse=True)
def _warm_numba_cache() -> None:
    """The numeric kernels compiled and cached first, as ``ExecStartPre=`` does: numba
    writes its cache on a cold start, and a full disk fails that (not the recording)."""
    subprocess.run([*ROLLOVER, "run", "--warm-up"], cwd=REPO, check=True, timeout=600)


def _file_size_limit(limit: int) -> Callable[[], None]:
    """A preexec_fn: writes past ``limit`` bytes of a file fail (EFBIG; SIGXFSZ is
    ignored by Python), as on a disk that is full."""

    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def run_service(
    record: Path, *, until: str, preexec: Callable[[], None] | None = None, extra: tuple = ()
) -> tuple[int, str]:
    """``rollover run --record record`` on a virtual bus until its stderr shows ``until``
    (then 0.3 s more), stopped by SIGTERM; (exit code, stderr)."""
    proc = subprocess.Popen(
        [
            *ROLLOVER,
            "run",
            "--interface",
            "virtual",
            "--channel",
            f"rec-{os.getpid()}-{time.monotonic_ns()}",
            "--record",
            str(record),
            *extra,
        ],
        cwd=REPO,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(REPO)},
        preexec_fn=preexec,
    )
    assert proc.stderr is not None
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True)
    reader.start()
    got = []
    deadline = time.monotonic() + 60  # generous: the line comes within seconds
    try:
        while time.monotonic() < deadline and not any(until in line for line in got[-1:]):
            with contextlib.suppress(queue.Empty):
                got.append(lines.get(timeout=1.0))
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    reader.join(timeout=10)
    while not lines.empty():
        got.append(lines.get())
    return proc.returncode, "".join(got)


def assert_runs_on_without_a_log(rc: int, err: str) -> None:
    assert rc == 0, err
    assert DTC_LINE in err, err
    assert "claimed" in err and "Traceback" not in err, err


def test_a_full_disk_at_start_leaves_no_empty_file_and_the_service_runs(tmp_path: Path) -> None:
    drives = tmp_path / "drives"
    drives.mkdir()
    rc, err = run_service(drives, until=DTC_LINE, preexec=_file_size_limit(0))
    assert_runs_on_without_a_log(rc, err)
    assert list(drives.iterdir()) == []  # no 0-byte drive left on every start


def test_a_disk_that_fills_during_a_drive_raises_the_dtc_and_exits_cleanly(
    tmp_path: Path,
) -> None:
    drives = tmp_path / "drives"
    rc, err = run_service(drives, until=DTC_LINE, preexec=_file_size_limit(3000))
    assert_runs_on_without_a_log(rc, err)
    assert "recording to" in err  # it did start
    (drive,) = drives.iterdir()
    with DriveLogReader(drive) as r:  # unfinished, what was written salvageable
        assert not r.finished
        r.topics()


def test_a_record_path_that_cannot_be_created_raises_the_dtc(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    for record in (blocker / "drives", blocker / "drive.mcap"):
        rc, err = run_service(record, until=DTC_LINE)
        assert_runs_on_without_a_log(rc, err)
    assert blocker.read_text() == "not a directory"


def test_record_never_writes_through_a_symlink(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    link = tmp_path / "drive.MCAP"  # the suffix in any case names a file, not a directory
    link.symlink_to(victim)
    rc, err = run_service(link, until=DTC_LINE)
    assert_runs_on_without_a_log(rc, err)
    assert victim.read_text() == "precious" and link.is_symlink()


def test_odd_entries_named_like_drives_are_left_alone_and_recording_works(
    tmp_path: Path,
) -> None:
    drives = tmp_path / "drives"
    drives.mkdir()
    (drives / "drive-20200101T000000Z.mcap").symlink_to(tmp_path / "gone")  # dangling
    (drives / "drive-20200101T000001Z.mcap").mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (drives / "drive-20200101T000002Z.mcap").symlink_to(victim)
    rc, err = run_service(drives, until="claimed", extra=("--record-budget-mb", "0.001"))
    assert rc == 0 and "Traceback" not in err and DTC_LINE not in err, err
    assert victim.read_text() == "precious"
    assert (drives / "drive-20200101T000001Z.mcap").is_dir()
    new = [p for p in drives.iterdir() if p.is_file() and not p.is_symlink()]
    assert len(new) >= 1
    with DriveLogReader(max(new)) as r:
        assert r.finished and r.topics().get("/status", 0) > 0


def _frames(recorder: Recorder, t0: float, seconds: float, rng: np.random.Generator) -> None:
    """1 000 frames/s of random payloads (they do not compress) for ``seconds``."""
    for k in range(int(seconds * 1000)):
        t = t0 + k * 1e-3
        recorder.put_frame("/can/rx", t, 0x18FF0000 + k % 7, True, False, rng.bytes(8))


def test_the_budget_holds_during_a_drive(tmp_path: Path) -> None:
    """An old drive and one long drive (about 4.4 MB) in a 3 MB budget: the old one goes first, then
    the drive is split and its own oldest part goes; the latest frames are kept."""
    drives = tmp_path / "drives"
    drives.mkdir()
    old = drives / "drive-20200101T000000Z.mcap"
    old.write_bytes(b"\0" * 1_000_000)
    os.utime(old, (1e9, 1e9))
    budget = 3_000_000
    recorder = Recorder(drives, budget_bytes=budget)
    rng = np.random.default_rng(1)
    peak = 0
    for second in range(90):  # about 50 kB a second
        _frames(recorder, 1000.0 + second, 1.0, rng)
        while recorder._queue.qsize() > 1000:
            time.sleep(0.01)
        peak = max(peak, sum(p.stat().st_size for p in drives.iterdir()))
    recorder.close()
    assert not recorder.failed
    sizes = {p.name: p.stat().st_size for p in drives.iterdir()}
    assert old.name not in sizes
    assert peak <= budget + 1_100_000, (peak, sizes)  # + at most one chunk (1 MiB)
    assert sum(sizes.values()) <= budget + 1_100_000, sizes
    assert len(sizes) >= 2  # split into parts
    with DriveLogReader(recorder.path) as r:
        assert r.finished and r.metadata() == {}
        last = max(b.t.max() for b in r.frame_blocks("/can/rx_raw"))
    assert last == 1000.0 + 89.999


class _Sink:
    """A Foxglove-like publisher that keeps what it is given."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, dict[str, Any]]] = []

    def publish(self, topic: str, _t_ns: int, message: dict[str, Any]) -> None:
        self.messages.append((topic, message))


def test_a_failed_recording_is_a_dtc_and_shows_in_status(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    sink = _Sink()
    h = Harness(record=blocker / "x.mcap", publisher=sink)
    h.advance(1.0)
    sent = h.received()
    h.close()
    statuses = [m for topic, m in sink.messages if topic == "/status"]
    assert statuses and statuses[-1]["recording"] == "failed"
    assert (
        f"{Fault.RECORDING_FAILURE.spn}/{Fault.RECORDING_FAILURE.fmi}"
        in (statuses[-1]["active_dtcs"])
    )
    dm1 = decode([(m.arbitration_id, bytes(m.data)) for m in sent])
    assert any(
        (Fault.RECORDING_FAILURE.spn, Fault.RECORDING_FAILURE.fmi) == dtc[:2]
        for d in dm1
        for dtc in dtcs_of(d)
    )
