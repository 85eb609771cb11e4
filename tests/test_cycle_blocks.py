"""The frames → cycles stage over blocks (service/analysis/cycle_blocks.py): what the
rules of the parser and the cycle assembler make of every kind of bad traffic edited
into a simulated drive's frames (floods, jitter, steps of the stamps, gaps, E2E and DLC
faults, foreign senders), whatever the block boundaries; its loop equals the service's
own replay (Replay over FrameSource.frames, one frame at a time), and so does the chain
with numba's JIT disabled (plain Python)."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from service_harness import Harness

from service.analysis.cycle_blocks import CLOSED_BY, BlockCycles, CycleArrays
from service.analysis.readers import FrameSource
from service.can import load_database
from service.can.address_claim import ADDRESS_CLAIM_PGN, REQUEST_PGN
from service.can.database import MessageLayout
from service.can.e2e import p01_crc
from service.can.j1939 import make_can_id, pgn_of
from service.chain.cycle import CycleAssembler, replay, take_frame
from service.chain.replay import Replay, service_parser
from service.drivelog import DriveLogReader
from service.drivelog.topics import FrameBlock, record_to_frame
from service.errors import ConfigError
from service.estimation.estimator import MOTION_INPUTS
from service.onboard.runtime import ServiceConfig
from service.vehicle.params import Vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario

DEADLINE_S = ServiceConfig().deadline_s
DB = load_database()
LAYOUTS = {m.pgn: m for m in DB.messages}


@dataclasses.dataclass
class Frames:
    """A drive's frames as editable columns (t [s], id, extended, error, payload)."""

    t: list[float]
    ids: list[int]
    ext: list[bool]
    err: list[bool]
    data: list[bytes]

    def rows(self) -> list[tuple[float, int, bool, bool, bytes]]:
        return list(zip(self.t, self.ids, self.ext, self.err, self.data, strict=True))

    @classmethod
    def of(cls, rows: list[tuple[float, int, bool, bool, bytes]]) -> Frames:
        t, ids, ext, err, data = (list(c) for c in zip(*rows, strict=True))
        return cls(t, ids, ext, err, data)

    def blocks(self, rng: np.random.Generator | None = None, most: int = 4096) -> list[FrameBlock]:
        """The frames as blocks, of random sizes 1..most when ``rng`` is given."""
        n = len(self.t)
        cuts = [0]
        while cuts[-1] < n:
            cuts.append(min(n, cuts[-1] + (int(rng.integers(1, most + 1)) if rng else most)))
        return [
            FrameBlock.from_columns(
                self.t[a:b], self.ids[a:b], self.ext[a:b], self.err[a:b], self.data[a:b]
            )
            for a, b in itertools.pairwise(cuts)
        ]


class BlockSource(FrameSource):
    """FrameSource's own ``frames()`` over blocks made in the test (no file)."""

    def __init__(self, blocks: list[FrameBlock]) -> None:
        self.skipped = 0
        self._blocks = blocks

    def blocks(self) -> Iterator[FrameBlock]:
        yield from self._blocks


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory, vehicle: Vehicle) -> dict[str, Path]:
    """A 20 s lane change, simulated, as MCAP and candump."""
    tmp = tmp_path_factory.mktemp("cycle_blocks")
    run = get_scenario("lane-change").build(5, 20.0)
    write_drive(run, vehicle, tmp / "d.mcap", candump=tmp / "d.log")
    return {"mcap": tmp / "d.mcap", "log": tmp / "d.log"}


@pytest.fixture()
def frames(drive: dict[str, Path]) -> Frames:
    """The drive's frames (a fresh copy for each test to edit)."""
    blocks = list(FrameSource(drive["mcap"]).blocks())
    t, ids, ext, err = (
        np.concatenate([getattr(b, c) for b in blocks]).tolist()
        for c in ("t", "ids", "extended", "error")
    )
    return Frames(t, ids, ext, err, [p for b in blocks for p in b.payloads()])


def _python(source: FrameSource, vehicle: Vehicle) -> tuple[Replay, list, int]:
    chain = Replay(vehicle, "smo", deadline_s=DEADLINE_S)
    cycles = [c for c, _ in chain.cycles(source.frames())]
    return chain, cycles, source.skipped


def _blocks(blocks: Iterator[FrameBlock] | list[FrameBlock]) -> tuple[BlockCycles, CycleArrays]:
    chain = BlockCycles(deadline_s=DEADLINE_S)
    parts = [chain.feed(b) for b in blocks]
    parts.append(chain.finish())
    joined = CycleArrays(
        *(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(parts[0]))
    )
    return chain, joined


def assert_same(
    source: FrameSource, blocks: list[FrameBlock] | Iterator[FrameBlock], vehicle: Vehicle
) -> tuple[Replay, list, CycleArrays]:
    """The block loop over ``blocks`` equals the service's replay over ``source.frames()``
    (the same rules, called from two loops: the glue of each, skipping, payloads, rows)."""
    chain, cycles, skipped = _python(source, vehicle)
    blocked, got = _blocks(blocks)
    m = [c.measurement for c in cycles]
    assert len(got) == len(cycles)
    np.testing.assert_array_equal(got.t, np.array([x.t for x in m], np.float64))
    np.testing.assert_array_equal(got.q, np.array([x.q for x in m], np.float64).reshape(-1, 8))
    np.testing.assert_array_equal(got.ay_meas, np.array([x.ay_meas for x in m], np.float64))
    np.testing.assert_array_equal(got.speed, np.array([x.speed for x in m], np.float64))
    np.testing.assert_array_equal(got.fresh, np.array([x.fresh for x in m], bool))
    np.testing.assert_array_equal(
        got.inputs_fresh, np.array([x.inputs_fresh for x in m], bool).reshape(-1, 5)
    )
    np.testing.assert_array_equal(got.dt, np.array([c.dt for c in cycles], np.float64))
    np.testing.assert_array_equal(got.opened, np.array([c.opened_s for c in cycles], np.float64))
    np.testing.assert_array_equal(
        [CLOSED_BY[b] for b in got.closed_by], [c.closed_by for c in cycles]
    )
    np.testing.assert_array_equal(got.restart, [c.restart for c in cycles])
    assert blocked.stats == chain.parser.stats
    assert blocked.closed == chain.assembler.closed
    assert blocked.merged == chain.assembler.merged
    assert blocked.management == chain.management
    assert blocked.skipped == skipped
    return chain, cycles, got


def check(frames: Frames, seed: int = 0) -> tuple[BlockCycles, CycleArrays]:
    """Edited frames through the chain in blocks of random sizes."""
    return _blocks(frames.blocks(np.random.default_rng(seed), 700))


def _layout(can_id: int) -> MessageLayout:
    return LAYOUTS[pgn_of(can_id)]


def _e2e_rows(frames: Frames) -> list[int]:
    return [k for k, i in enumerate(frames.ids) if _layout(i).e2e is not None]


def _set_raw(frames: Frames, k: int, signal: str, raw: int) -> None:
    """Write the raw value of ``signal`` into frame k, E2E counter kept and CRC redone."""
    layout = _layout(frames.ids[k])
    s = layout.signal(signal)
    value = int.from_bytes(frames.data[k], "little")
    value = (value & ~(s.mask << s.start)) | ((raw & s.mask) << s.start)
    data = bytearray(value.to_bytes(layout.length, "little"))
    if layout.e2e is not None:
        data[0] = p01_crc(data, layout.e2e.data_id)  # counter kept: only the CRC redone
    frames.data[k] = bytes(data)


def _set_counter(frames: Frames, k: int, counter: int) -> None:
    """Frame k with E2E counter ``counter`` (15 allowed) and a good CRC."""
    data_id = _layout(frames.ids[k]).e2e.data_id  # type: ignore[union-attr]
    data = bytearray(frames.data[k])
    data[1] = (data[1] & 0xF0) | counter
    data[0] = p01_crc(data, data_id)
    frames.data[k] = bytes(data)


# --------------------------------------------------------------------------- tests


@pytest.mark.parametrize("fmt", ["mcap", "log"])
def test_real_drive_equals_python_chain(drive: dict[str, Path], vehicle: Vehicle, fmt: str) -> None:
    _, cycles, got = assert_same(FrameSource(drive[fmt]), FrameSource(drive[fmt]).blocks(), vehicle)
    assert len(cycles) > 1900 and np.all(np.isfinite(got.q[-1]))


def test_block_boundaries_do_not_matter(frames: Frames, vehicle: Vehicle) -> None:
    rng = np.random.default_rng(1)
    for k in rng.choice(len(frames.t), 200, replace=False).tolist():  # some faults to carry over
        frames.data[k] = bytes([frames.data[k][0] ^ 0x01]) + frames.data[k][1:]
    del frames.t[3000:3300], frames.ids[3000:3300], frames.ext[3000:3300]
    del frames.err[3000:3300], frames.data[3000:3300]
    _, whole = _blocks(frames.blocks())
    for seed, most in ((2, 1), (3, 7), (4, 300), (5, 5000)):
        _, got = _blocks(frames.blocks(np.random.default_rng(seed), most))
        for f in dataclasses.fields(whole):
            np.testing.assert_array_equal(getattr(got, f.name), getattr(whole, f.name))
    assert_same(BlockSource(frames.blocks()), frames.blocks(np.random.default_rng(6), 700), vehicle)


def test_bad_crc(frames: Frames) -> None:
    rows = _e2e_rows(frames)
    rng = np.random.default_rng(7)
    bad = set(rng.choice(rows, 60, replace=False).tolist())
    burst = [k for k in rows if _layout(frames.ids[k]).name == "BodyMotion"][500:520]
    for k in sorted(bad | set(burst)):
        frames.data[k] = frames.data[k][:5] + bytes([frames.data[k][5] ^ 0x40]) + frames.data[k][6:]
    chain, got = check(frames)
    assert chain.parser.stats.crc_errors == len(bad | set(burst))
    assert not got.fresh.all() and got.fresh[-1]  # the burst made BodyMotion invalid, for a while


def test_counter_jumps_repeats_and_15(frames: Frames) -> None:
    rows = [k for k in _e2e_rows(frames) if _layout(frames.ids[k]).name == "SuspensionLevelTrailer"]
    for k in rows[100:103]:  # repeated: the same counter as the frame before
        _set_counter(frames, k, frames.data[rows[99]][1] & 0x0F)
    for k in rows[300:330:3]:  # jumps of 5
        _set_counter(frames, k, ((frames.data[k][1] & 0x0F) + 5) % 15)
    for k in rows[600:640:4]:  # the invalid counter value
        _set_counter(frames, k, 15)
    for k in rows[900:905]:  # a lost frame (step 2) is fine
        _set_counter(frames, k, ((frames.data[k][1] & 0x0F) + 1) % 15)
    chain, got = check(frames)
    assert chain.parser.stats.counter_errors >= 20
    assert not got.inputs_fresh[:, 1].all()


def test_wrong_dlc(frames: Frames) -> None:
    rows = _e2e_rows(frames)
    for k in rows[200:260:2]:
        frames.data[k] = frames.data[k][:7]
    for k in rows[1000:1040:3]:
        frames.data[k] = frames.data[k] + b"\x00\x01\x02\x03"  # 12 bytes: a CAN FD frame
    vdc2 = [k for k, i in enumerate(frames.ids) if _layout(i).name == "VDC2"]
    for k in vdc2[50:60]:
        frames.data[k] = frames.data[k][:6]
    chain, _ = check(frames)
    assert chain.parser.stats.wrong_dlc == 30 + 14 + 10


def test_sna_and_error_values(frames: Frames) -> None:
    rng = np.random.default_rng(8)
    targets = [
        ("SuspensionLevelTractor", "LevelRearLeft"),
        ("SuspensionLevelTrailer", "LevelTrailerRight"),
        ("BodyMotion", "RollAngle"),
        ("BodyMotion", "Heave"),
        ("VDC2", "LateralAcceleration"),
        ("CCVS1", "WheelBasedVehicleSpeed"),
    ]
    for name, signal in targets:
        s = DB.message(name).signal(signal)
        rows = [k for k, i in enumerate(frames.ids) if _layout(i).name == name]
        for k in rng.choice(rows, 25, replace=False).tolist():
            raw = s.raw_sna if rng.random() < 0.5 else s.raw_err
            _set_raw(frames, k, signal, int(raw if raw is not None else s.raw_max + 1))
        for k in rng.choice(rows, 3, replace=False).tolist():  # the valid range's ends
            _set_raw(frames, k, signal, s.raw_max if rng.random() < 0.5 else s.raw_min)
    _, got = check(frames)
    assert np.isnan(got.q).any() and np.isnan(got.ay_meas).any() and np.isnan(got.speed).any()
    assert got.fresh[3:].all()  # valid after 3 good frames; a missing value is no failure


def test_dropped_frames_and_missing_cycles(frames: Frames) -> None:
    rng = np.random.default_rng(9)
    keep = rng.random(len(frames.t)) > 0.1
    for a, b in ((4.0, 4.03), (7.0, 7.011), (9.0, 9.05), (12.0, 12.021)):  # whole cycles
        keep &= ~((np.array(frames.t) >= a) & (np.array(frames.t) < b))
    rows = [r for r, k in zip(frames.rows(), keep.tolist(), strict=True) if k]
    late = 0
    for n in range(1, len(rows)):  # the last frame of some cycles exactly at the deadline
        t = rows[n][0]
        if 15.0 < t < 16.0 and rows[n - 1][0] < t and rows[n + 3][0] == t:
            rows[n + 3] = (t + DEADLINE_S, *rows[n + 3][1:])
            late += 1
    _, got = check(Frames.of(rows))
    assert {0, 2} <= set(got.closed_by.tolist()) and got.dt.max() >= 0.05 and late > 20
    assert np.any((got.closed_by == 0) & (got.t == got.opened + DEADLINE_S))  # not expired


def test_gap_timeouts_stale_and_valid_again(frames: Frames) -> None:
    rows = [r for r in frames.rows() if not 5.0 <= r[0] < 6.5]  # 1.5 s of silence
    rows = [r for r in rows if not (_layout(r[1]).name == "VDC2" and 10.0 <= r[0] < 10.06)]
    chain, got = check(Frames.of(rows))
    assert chain.parser.stats.timeouts == 6  # five in the gap, VDC2 alone after it
    stale = np.flatnonzero(~got.fresh)
    assert stale.size and got.fresh[stale[-1] + 1 :].all() and got.fresh[-1]
    assert not got.inputs_fresh[:, 4].all()


def test_timeouts_are_checked_every_half_cycle(frames: Frames) -> None:
    """CCVS1 silent for 0.3505 s (timeout 0.35 s), its frames 3 ms off the cycles' times:
    the silence ends 3.5 ms after a cycle's check, before the next check (5 ms of frame
    time later), so the message is not stale; checked at every frame, it would be."""
    rows = frames.rows()
    speed = [n for n, r in enumerate(rows) if _layout(r[1]).name == "CCVS1"]
    t0 = rows[speed[50]][0] + 0.003
    moved = [(t0, *rows[speed[50]][1:]), (t0 + 0.3505, *rows[speed[51]][1:])]
    rows = [r for n, r in enumerate(rows) if n not in speed[50:55]] + moved
    rows.sort(key=lambda r: r[0])
    chain, _ = check(Frames.of(rows))
    assert chain.parser.health["CCVS1"].timeouts == 0
    assert chain.parser.health["CCVS1"].good_frames == len(speed) - 3


@pytest.mark.parametrize("back_s", [0.3, 1.012, 5.0])
def test_a_step_of_the_stamps_back(frames: Frames, back_s: float) -> None:
    """The stamps step back at 10 s by less than the time gate, just more, and far more
    (confirmed): the estimator keeps stepping (no merged cycles)."""
    rows = [(t - back_s if t >= 10.0 else t, *rest) for t, *rest in frames.rows()]
    chain, got = check(Frames.of(rows))
    assert chain.assembler.merged == 0 and set(got.dt.tolist()) == {0.01}
    # a confirmed step (beyond the gate) restarts the estimation once, at its first cycle
    stepped = np.flatnonzero(np.diff(got.t) < -0.5) + 1
    assert np.flatnonzero(got.restart).tolist() == (stepped.tolist() if back_s > 1.0 else [])


def test_bad_and_backwards_timestamps(frames: Frames) -> None:
    rng = np.random.default_rng(10)
    rows = rng.choice(len(frames.t), 40, replace=False).tolist()
    for n, k in enumerate(rows):
        frames.t[k] = (float("nan"), float("inf"), float("-inf"))[n % 3]
    for k in range(4000, 4100, 7):
        frames.t[k] -= 0.003  # earlier than the frame before, within a cycle
    for k in range(6000, 6012):
        frames.t[k] -= 0.5  # a step back by half a second
    chain, _ = check(frames)
    stats = chain.parser.stats
    assert stats.bad_timestamp == 40 and stats.time_backwards > 12


def test_foreign_ids_sources_and_standard_frames(frames: Frames) -> None:
    rows = frames.rows()
    out = []
    for n, (t, can_id, ext, err, data) in enumerate(rows):
        if n % 97 == 0:
            out.append((t, make_can_id(6, 0xFECA, 0x33), True, False, data))  # DM1
        if n % 89 == 0:
            out.append((t, can_id | (1 << 29), True, False, data))  # wider than 29 bits
        if n % 83 == 0:
            out.append((t, can_id & 0x7FF, False, False, data))  # an 11-bit frame
        if n % 71 == 0:
            out.append((t, can_id - (1 << 40), True, False, data))  # negative, same low bits
        if n % 5 == 0:
            can_id = (can_id & ~0xFF) | 0x42  # another source address: another sender
        if n % 131 == 0:
            ext = False  # a tracked identifier as a standard frame: foreign
        out.append((t, can_id, ext, err, data))
    chain, _ = check(Frames.of(out))
    assert chain.parser.stats.unknown_id > 300
    assert chain.parser.stats.other_sender > 1500


def test_error_and_management_frames(frames: Frames) -> None:
    claim = make_can_id(6, ADDRESS_CLAIM_PGN, 0x80, 0xFF)
    request = make_can_id(6, REQUEST_PGN, 0x00, 0x80)
    out = []
    for n, (t, can_id, ext, err, data) in enumerate(frames.rows()):
        if n % 53 == 0:
            out.append((t, claim, True, False, bytes(8)))
        if n % 61 == 0:
            out.append((t, request, True, False, b"\x00\xee\x00"))
        if n % 67 == 0:
            out.append((t, claim, False, False, bytes(8)))  # not J1939: a foreign frame
        if n % 43 == 0:
            out.append((t, 0x20000080, True, True, bytes(8)))  # a bus error frame
        out.append((t, can_id, ext, err or n % 101 == 0, data))  # a tracked one flagged error
    chain, _ = check(Frames.of(out))
    assert chain.management > 200


def test_everything_at_once_in_random_blocks(frames: Frames, vehicle: Vehicle) -> None:
    rng = np.random.default_rng(11)
    rows = frames.rows()
    out = []
    for t, can_id, ext, err, data in rows:
        u = rng.random()
        if u < 0.03:
            continue  # lost
        if u < 0.05:
            data = data[:1] + bytes([data[1] ^ 0x20]) + data[2:]  # CRC (or a foreign byte)
        elif u < 0.06:
            data = data[:7]
        elif u < 0.065:
            t = float("nan")
        elif u < 0.07:
            out.append((t + 0.001, can_id, ext, err, data))  # repeated frame
        elif u < 0.075:
            t -= 0.02
        out.append((t, can_id, ext, err, data))
    edited = Frames.of(out)
    for seed in (12, 13, 14):
        assert_same(
            BlockSource(edited.blocks()), edited.blocks(np.random.default_rng(seed), 700), vehicle
        )


def test_a_flood_of_copies_and_jitter(frames: Frames) -> None:
    """Copies of the genuine VDC2 frame at 7 600 frames/s for 0.5 s and of BodyMotion at
    2 000 frames/s (their E2E counters repeated), then every frame jittered by up to
    ±4 ms: the cycles each copy opens are merged (:func:`service.chain.cycle.estimator_step`),
    and the steps add up to the frames' time, as in the clean drive."""
    rows = frames.rows()
    out = []
    latest: dict[str, tuple[int, bool, bool, bytes]] = {}
    rates = {"VDC2": (7600.0, 3.0, 3.5), "BodyMotion": (2000.0, 8.0, 8.5)}
    stamps = {n: list(a + np.arange(int(r * (b - a))) / r) for n, (r, a, b) in rates.items()}
    rng = np.random.default_rng(15)
    for t, can_id, ext, err, data in rows:
        for name in rates:
            while name in latest and stamps[name] and stamps[name][0] < t:
                out.append((float(stamps[name].pop(0)), *latest[name]))
        name = _layout(can_id).name
        if name in rates:
            latest[name] = (can_id, ext, err, data)
        jitter = float(rng.uniform(-0.004, 0.004)) if 12.0 <= t < 14.0 else 0.0
        out.append((t + jitter, can_id, ext, err, data))
    out.sort(key=lambda r: r[0])
    chain, got = check(Frames.of(out))
    assert chain.assembler.merged >= 3800 + 1000 - 110
    _, clean = _blocks(frames.blocks())
    assert abs(float(got.dt.sum()) - float(clean.dt.sum())) <= 0.053 * 1.0 + 0.02


def _gap_frames(frames: Frames) -> Frames:
    return Frames.of([r for r in frames.rows() if not 5.0 <= r[0] < 6.5])


@pytest.mark.parametrize(
    ("edit", "level", "needle"),
    [
        (lambda f: f, logging.DEBUG, "cycles: "),
        (_gap_frames, logging.WARNING, "BodyMotion: 0 frames rejected"),
    ],
)
def test_health_summary_is_logged(
    frames: Frames,
    caplog: pytest.LogCaptureFixture,
    edit: Callable[[Frames], Frames],
    level: int,
    needle: str,
) -> None:
    with caplog.at_level(logging.DEBUG, logger="service.analysis.cycle_blocks"):
        _blocks(edit(frames).blocks())
    hits = [r for r in caplog.records if needle in r.getMessage()]
    assert hits and hits[0].levelno == level
    if level == logging.DEBUG:  # a clean drive: nothing for the analyst
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    else:
        assert "1 timeouts" in hits[0].getMessage()


@pytest.mark.parametrize("deadline_s", [0.0, -0.001, 0.02, float("nan")])
def test_bad_deadline_is_refused(deadline_s: float) -> None:
    with pytest.raises(ConfigError, match="deadline_s"):
        BlockCycles(deadline_s=deadline_s)


def both_paths(frames_npz: str, out_npz: str) -> None:
    """The frames of ``frames_npz`` (a FrameBlock's columns) through the live objects'
    replay, one frame at a time, and through the block loop; their cycles' columns and
    counters into ``out_npz``, and whether numba compiled the frame rules."""
    with np.load(frames_npz) as z:
        block = FrameBlock(*(z[c] for c in ("t", "ids", "extended", "error", "dlc", "data")))
    assembler = CycleAssembler(service_parser(), needs=MOTION_INPUTS, deadline_s=DEADLINE_S)
    columns = (block.t.tolist(), block.ids.tolist(), block.payloads(), block.extended.tolist())
    cycles = list(replay(zip(*columns, strict=True), assembler))
    blocked, got = _blocks([block])
    np.savez(
        out_npz,
        compiled=hasattr(take_frame, "py_func"),
        live=np.array([[c.measurement.t, c.dt, c.opened_s, *c.measurement.q] for c in cycles]),
        live_fresh=np.array([(c.measurement.fresh, *c.measurement.inputs_fresh) for c in cycles]),
        blocks=np.column_stack([got.t, got.dt, got.opened, got.q]),
        blocks_fresh=np.column_stack([got.fresh, got.inputs_fresh]),
        stats=np.array([dataclasses.astuple(s) for s in (assembler.parser.stats, blocked.stats)]),
    )


def test_the_chain_runs_as_plain_python_with_the_same_cycles(
    frames: Frames, tmp_path: Path
) -> None:
    """NUMBA_DISABLE_JIT=1 (for debugging): the same functions run as plain Python, in a
    subprocess, over 3 s of the drive with bad CRCs, a wrong DLC and a gap that times the
    inputs out, and give the same cycles and counters, live and over blocks, as
    compiled here."""
    rows = [r for r in frames.rows() if r[0] < 3.0 and not 1.0 <= r[0] < 1.2]
    edited = Frames.of(rows)
    for k in range(0, len(edited.t), 37):
        edited.data[k] = edited.data[k][:5] + bytes([edited.data[k][5] ^ 0x40]) + edited.data[k][6:]
    edited.data[100] = edited.data[100][:6]
    b = edited.blocks()[0]
    np.savez(tmp_path / "frames.npz", t=b.t, ids=b.ids, extended=b.extended, error=b.error,
             dlc=b.dlc, data=b.data)  # fmt: skip
    code = (
        "import importlib.util, os, sys\n"
        "sys.path.insert(0, os.path.dirname(sys.argv[1]))  # as pytest's rootdir-relative import\n"
        "spec = importlib.util.spec_from_file_location('blocks', sys.argv[1])\n"
        "module = sys.modules['blocks'] = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(module)\n"
        "module.both_paths(sys.argv[2], sys.argv[3])\n"
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    args = [__file__, str(tmp_path / "frames.npz"), str(tmp_path / "plain.npz")]
    done = subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    both_paths(str(tmp_path / "frames.npz"), str(tmp_path / "compiled.npz"))
    with np.load(tmp_path / "plain.npz") as plain, np.load(tmp_path / "compiled.npz") as jit:
        assert not plain["compiled"] and jit["compiled"]
        assert len(jit["live"]) > 250 and not jit["live_fresh"][:, 0].all()  # the gap
        assert jit["stats"][0, 4] > 15  # crc_errors
        for key in ("live", "live_fresh", "blocks", "blocks_fresh", "stats"):
            np.testing.assert_array_equal(plain[key], jit[key], err_msg=key)
        np.testing.assert_array_equal(jit["live"], jit["blocks"])


def test_live_service_cycles_equal_the_block_stage_on_its_recorded_frames(
    frames: Frames, tmp_path: Path
) -> None:
    """The live service (its own loop, deadlines on its clock) over 8 s of the drive with
    bus trouble (bad CRCs, wrong DLCs, lost frames and cycles, a gap that times every
    input out, a stamp far off, stamps jittered back, another sender), recorded: the
    block stage of ``analyze`` on the recorded /can/rx gives a cycle for every /estimate,
    at the same time, and no valid estimate where its measurement was not fresh."""
    rng = np.random.default_rng(16)
    rows = []
    for t, can_id, _ext, _err, data in frames.rows():
        if t >= 8.0 or 3.0 <= t < 3.4 or rng.random() < 0.03:
            continue
        u = rng.random()
        if u < 0.02:
            data = data[:5] + bytes([data[5] ^ 0x40]) + data[6:]
        elif u < 0.03:
            data = data[:6]
        elif u < 0.04:
            t -= 0.003
        elif u < 0.045:
            can_id = (can_id & ~0xFF) | 0x42
        rows.append((t, can_id, data))
    half = len(rows) // 2
    h = Harness(record=tmp_path / "service.mcap")
    h.play(rows[:half])
    t_far, far_id, far_data = rows[half][0] + 1e6, *rows[half][1:]
    h.sender.send(can.Message(timestamp=t_far, arbitration_id=far_id, data=far_data))
    h.drain()  # the harness's clock does not follow this stamp (Harness.send would)
    h.play(rows[half + 1 :])
    h.advance(rows[-1][0] + 0.2)
    h.close()
    with DriveLogReader(tmp_path / "service.mcap") as r:
        live = [m for _, _, m in r.messages(["/estimate"])]
        rx = [record_to_frame(m) for _, _, m in r.messages(["/can/rx"])]
    block = FrameBlock.from_columns(
        [f.timestamp_s for f in rx],
        [f.arbitration_id for f in rx],
        [f.is_extended for f in rx],
        [f.is_error for f in rx],
        [f.data for f in rx],
    )
    blocked, got = _blocks([block])
    stats = blocked.stats
    assert stats.crc_errors > 20 and stats.wrong_dlc > 20 and stats.other_sender > 10
    assert stats.bad_timestamp == 1 and stats.time_backwards > 10 and stats.timeouts >= 5
    assert len(live) > 600 and not got.fresh.all()
    np.testing.assert_array_equal([m["t"] for m in live], got.t)
    assert not any(m["valid"] and not fresh for m, fresh in zip(live, got.fresh, strict=True))
