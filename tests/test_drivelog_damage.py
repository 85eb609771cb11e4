"""What a damaged, hostile or killed drive log costs: real files read back by the
project's reader (decompression bombs, a flipped bit, a SIGKILL)."""

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk

from service.drivelog import DriveLogReader, DriveLogWriter

REPO = Path(__file__).parent.parent


def _status(i: int) -> dict:
    return {"t": i * 0.1, "state": "Running", "inputs_fresh": True, "counters": {"i": i}}


def _with_bomb(path: Path, compression: str, actual: int, declared: int) -> Path:
    """An unfinished drive log: one good chunk of 10 /status messages, then a chunk of
    ``actual`` bytes (one word repeated) that declares ``declared`` bytes uncompressed."""
    writer = DriveLogWriter(path)
    for i in range(10):
        writer.write("/status", i, _status(i))
    writer.abandon()
    records = (b"rollover" * (actual // 8 + 1))[:actual]
    data = (
        zstandard.ZstdCompressor().compress(records)
        if compression == "zstd"
        else lz4.frame.compress(records)
    )
    builder = RecordBuilder()
    Chunk(
        compression=compression,
        data=data,
        message_start_time=10,
        message_end_time=10,
        uncompressed_crc=0,
        uncompressed_size=declared,
    ).write(builder)
    with open(path, "ab") as f:
        f.write(builder.end())
    return path


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_chunk_above_the_cap_is_skipped_with_a_warning(
    tmp_path: Path, compression: str, caplog: pytest.LogCaptureFixture
) -> None:
    path = _with_bomb(tmp_path / "bomb.mcap", compression, 8 << 20, 8 << 20)
    assert path.stat().st_size < 200_000
    with caplog.at_level(logging.WARNING), DriveLogReader(path, max_chunk_bytes=1 << 20) as r:
        got = [m["counters"]["i"] for _, _, m in r.messages()]
    assert got == list(range(10))
    assert "above the cap" in caplog.text


_PEAK_RSS = """
import sys
import time
from service.drivelog import DriveLogReader
with DriveLogReader(sys.argv[1]) as r:
    n = sum(1 for _ in r.messages())
# VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the forking parent
hwm = next(line for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(n, hwm.split()[1])
"""


def _peak_rss_kb(path: Path) -> tuple[int, int]:
    """(messages read, peak RSS [KiB]) of the project's reader on ``path``, in a process
    of its own."""
    out = subprocess.run(
        [sys.executable, "-c", _PEAK_RSS, str(path)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    ).stdout.split()
    return int(out[0]), int(out[1])


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_chunk_lying_about_its_size_is_never_decompressed_beyond_it(
    tmp_path: Path, compression: str
) -> None:
    """A chunk declaring 1 KiB holds 256 MiB (of one repeated word ; a zstd frame header says so):
    no more than the declared size is decompressed (peak RSS as for a good file)."""
    good = _with_bomb(tmp_path / "good.mcap", compression, 1000, 1000)
    bomb = _with_bomb(tmp_path / "bomb.mcap", compression, 256 << 20, 1024)
    assert bomb.stat().st_size < 2_000_000
    n_good, rss_good = _peak_rss_kb(good)
    n_bomb, rss_bomb = _peak_rss_kb(bomb)
    assert n_good == n_bomb == 10
    assert rss_bomb - rss_good < 64 * 1024, (rss_good, rss_bomb)


# --- one flipped bit in a simulator's log ------------------------------------------


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 20 s simulator log (``rollover sim``'s writer)."""
    from service.vehicle.params import load_vehicle
    from sim.offline import write_drive
    from sim.scenarios import get_scenario

    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    write_drive(get_scenario("lane-change").build(0, 20.0), load_vehicle(), path)
    return path


def _times(path: Path, topic: str) -> np.ndarray:
    """The times [s] of ``topic``'s frames (a raw-frame topic) or messages (a JSON one)
    as the project's reader gives them."""
    with DriveLogReader(path) as r:
        if topic.endswith("_raw"):
            return np.concatenate([b.t for b in r.frame_blocks(topic)])
        return np.array([m["t"] for _, _, m in r.messages([topic])])


@pytest.mark.parametrize("topic", ["/can/tx_raw", "/truth"])
def test_one_flipped_bit_loses_at_most_a_second(sim_log: Path, topic: str, tmp_path: Path) -> None:
    """A bit flipped in the largest chunk of the topic: at most 1 s of it is lost."""
    with open(sim_log, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    channel = next(c.id for c in summary.channels.values() if c.topic == topic)
    largest = max(
        (i for i in summary.chunk_indexes if channel in i.message_index_offsets),
        key=lambda i: i.compressed_size,
    )
    damaged = tmp_path / "flipped.mcap"
    data = bytearray(sim_log.read_bytes())
    data[largest.chunk_start_offset + largest.chunk_length // 2] ^= 0x10
    damaged.write_bytes(data)
    intact, left = _times(sim_log, topic), _times(damaged, topic)
    assert intact[-1] - intact[0] > 19.0
    lost = np.setdiff1d(intact, left)
    assert lost.size > 0 and np.isin(left, intact).all()
    assert lost.max() - lost.min() < 1.0, (lost.min(), lost.max())


# --- a SIGKILL of the live service -------------------------------------------------

_SERVICE_WITH_TRAFFIC = """
import sys, threading, time
import can
from service.cli import main

channel, record = sys.argv[1], sys.argv[2]

def send():
    bus = can.Bus(interface="virtual", channel=channel)
    k = 0
    while True:  # BodyMotion frames (CAN.md), 500 a second, stamped by the virtual bus
        bus.send(can.Message(arbitration_id=0x0CFF122F, data=bytes(8), is_extended_id=True))
        k += 1
        if k % 50 == 0:
            print(time.time(), flush=True)
        time.sleep(0.002)

threading.Thread(target=send, daemon=True).start()
sys.exit(main(["run", "--interface", "virtual", "--channel", channel, "--record", record]))
"""


def _last_on_disk(path: Path) -> tuple[float, float]:
    """The latest frame time [s] on ``/can/rx_raw`` and on ``/can/rx`` in the file as it
    is now (what a SIGKILL now would leave), by the project's reader."""
    with DriveLogReader(path) as r:
        raw = max((b.t.max() for b in r.frame_blocks("/can/rx_raw") if b.t.size), default=0.0)
        json = max((b.t.max() for b in r.frame_blocks("/can/rx") if b.t.size), default=0.0)
    return raw, json


def _kill_recording_service(path: Path) -> tuple[float, float, list[float], np.ndarray]:
    """Run ``rollover run --record path`` with frames on its bus; from its address claim
    on, read the file every 50 ms for 4 s, then SIGKILL it. (claim seen, kill) wall-clock
    times [s], the send times it printed, and per read the age [s] of the latest frame in
    the file on the raw and on the JSON topic: what a SIGKILL at that moment loses."""
    child = subprocess.Popen(
        [sys.executable, "-c", _SERVICE_WITH_TRAFFIC, f"kill-{os.getpid()}", str(path)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None and child.stderr is not None
    ages = []
    try:
        deadline = time.monotonic() + 120
        for line in child.stderr:  # the frames' printout does not block: it is read after
            if "claimed" in line or time.monotonic() > deadline:
                break
        claimed = time.time()
        time.sleep(1.0)  # the first frames are in
        while time.time() < claimed + 5.0:
            now = time.time()  # before the read: the file read is as new or newer
            ages.append([now - t for t in _last_on_disk(path)])
            time.sleep(0.05)
        killed = time.time()
        os.kill(child.pid, signal.SIGKILL)
        out, _ = child.communicate(timeout=30)
    finally:
        child.kill()
    assert child.returncode == -signal.SIGKILL
    return claimed, killed, [float(x) for x in out.split()], np.array(ages)


def test_a_killed_service_loses_at_most_a_second_of_every_topic(tmp_path: Path) -> None:
    """At every moment of a drive the file holds every frame older than 1 s, on the raw
    topic as on the JSON one; after the SIGKILL too, salvaged by the project's reader."""
    path = tmp_path / "killed.mcap"
    claimed, killed, sent, ages = _kill_recording_service(path)
    assert len(ages) > 20
    assert (ages.max(axis=0) <= 1.0).all(), ages.max(axis=0)
    required = max(t for t in sent if claimed < t <= killed - 1.0)
    with DriveLogReader(path) as r:
        assert not r.finished
        status = [m["t"] for _, _, m in r.messages(["/status"])]
    assert min(_last_on_disk(path)) >= required
    assert status  # the service's own topics too
