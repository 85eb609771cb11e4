"""One frame never raises a warning (issue 18, items 1-3): input plausibility, the
source-address check and the warning's entry confirmation, on a real simulated drive
through the service's own chain and the compiled analysis chain."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.analysis.chains import CompiledChain
from service.analysis.readers import FrameSource
from service.can import load_database
from service.can.e2e import p01_crc
from service.can.j1939 import pgn_of
from service.can.plausibility import implausible
from service.chain.replay import Replay
from service.estimation.inputs import INPUT_MESSAGES, MAX_STEPS
from service.onboard.runtime import ServiceConfig
from service.vehicle.params import Vehicle

ROOT = Path(__file__).parent.parent
DB = load_database()
BY_PGN = {m.pgn: m for m in DB.messages}
CDB = cantools.database.load_file(ROOT / "dbc" / "rollover.dbc")
DEADLINE_S = ServiceConfig().deadline_s
EDIT_FROM_S, EDIT_TO_S, DRIVE_S = 1.5, 4.0, 5.0
"""Edits fall in 1.5..4 s of a lane change at 80 km/h (straight until 5 s), and the
chain runs the first 5 s (CAN.md's noise and frame losses on)."""
Frame = tuple[float, int, bytes, bool]


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> list[Frame]:
    log = tmp_path_factory.mktemp("plausibility") / "lane-change.log"
    subprocess.run(
        [sys.executable, "-m", "service.cli", "sim", "--scenario", "lane-change", "--seed", "1",
         "--duration", str(DRIVE_S), "--candump", str(log)],
        check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    return list(FrameSource(log).frames())


def edited(frames: list[Frame], message: str, signal: str, t_at: float, value, n: int = 1):
    """``frames`` with ``signal`` of the first ``n`` frames of ``message`` from ``t_at`` [s]
    set to ``value`` (a callable of the old value, or a raw integer), CRC recomputed."""
    out = list(frames)
    layout = DB.message(message)
    cm = CDB.get_message_by_name(message)
    k = 0
    for j, (t, can_id, data, ext) in enumerate(out):
        if k == n or t < t_at or BY_PGN.get(pgn_of(can_id)) is not layout:
            continue
        if callable(value):
            values = cm.decode(data, decode_choices=False)
            values[signal] = value(values[signal])
            new = bytearray(cm.encode(values, strict=False))
        else:
            raw = cm.decode(data, decode_choices=False, scaling=False)
            raw[signal] = value
            new = bytearray(cm.encode(raw, scaling=False, strict=False))
        if layout.e2e is not None:
            new[0] = p01_crc(new, layout.e2e.data_id)
        out[j] = (t, can_id, bytes(new), ext)
        k += 1
    assert k == n
    return out


def service_levels(frames: list[Frame], vehicle: Vehicle) -> tuple[int, Replay]:
    """The highest warning level of the service's own chain over ``frames``."""
    replay = Replay(vehicle, deadline_s=DEADLINE_S)
    top = max(int(result.warning.level) for _, result in replay.cycles(frames))
    return top, replay


def compiled_levels(frames: list[Frame], vehicle: Vehicle) -> tuple[int, CompiledChain]:
    """The highest warning level of ``analyze``'s compiled chain over ``frames``."""

    class Source(FrameSource):
        def __init__(self) -> None:
            self.skipped = 0

        def blocks(self):
            from service.drivelog.topics import FrameBlock

            t, ids, data, ext = zip(*frames, strict=True)
            yield FrameBlock.from_columns(t, ids, ext, [False] * len(t), data)

    chain = CompiledChain(vehicle, deadline_s=DEADLINE_S)
    top = max(int(b.results.level.max(initial=0)) for b in chain.blocks(Source()))
    return top, chain


def test_the_rule_scales_with_the_time_since_the_last_good_frame():
    assert not implausible(10.9, 0.0, 0.01, 11.0, 0.01)
    assert implausible(11.1, 0.0, 0.01, 11.0, 0.01)
    assert implausible(-11.1, 0.0, 0.005, 11.0, 0.01)  # less than a period: one period
    assert not implausible(21.9, 0.0, 0.02, 11.0, 0.01)  # a lost frame: two periods
    assert not implausible(math.nan, 0.0, 0.01, 1.0, 0.01)  # not available: other rules
    assert not implausible(5.0, math.nan, math.nan, 1.0, 0.01)  # no good frame yet
    assert implausible(5.0, 0.0, -1.0, 1.0, 0.01)  # time going backwards: one period


def test_the_limits_exceed_what_the_plant_makes(frames: list[Frame]):
    """Every signal of the clean drive moves less than its limit between frames."""
    last: dict[str, tuple[float, dict]] = {}
    worst = {}
    for t, can_id, data, _ in frames:
        layout = BY_PGN.get(pgn_of(can_id))
        if layout is None or layout.name not in MAX_STEPS:
            continue
        values = CDB.get_message_by_name(layout.name).decode(data, decode_choices=False)
        if layout.name in last:
            t0, v0 = last[layout.name]
            periods = max(1.0, (t - t0) / layout.cycle_time_s)
            for sig, limit in MAX_STEPS[layout.name].items():
                ratio = abs(values[sig] - v0[sig]) / periods / limit
                worst[sig] = max(worst.get(sig, 0.0), ratio)
        last[layout.name] = (t, values)
    assert len(worst) == sum(len(v) for v in MAX_STEPS.values())
    assert max(worst.values()) < 0.5, worst


@pytest.mark.parametrize(
    ("message", "signal", "change"),
    [
        ("VDC2", "LateralAcceleration", 4.0),  # below the SRT: was Critical for 0.5 s
        ("SuspensionLevelTractor", "LevelFrontLeft", 25.0),  # +20 mm was Caution
        ("SuspensionLevelTractor", "LevelFrontLeft", 15.0),  # within the limit: was Critical
        ("BodyMotion", "RollAngle", 2.0),  # was Warning
        ("BodyMotion", "RollAngle", -0.9),  # within the limit
        ("VDC2", "LateralAcceleration", -1.5),  # within the limit
    ],
)
def test_one_edited_frame_raises_no_level(frames, vehicle, message, signal, change):
    assert service_levels(frames, vehicle)[0] == 0
    bad = edited(frames, message, signal, 3.0, lambda v: v + change)
    top, replay = service_levels(bad, vehicle)
    assert top == 0
    beyond = abs(change) > MAX_STEPS[message][signal]
    assert replay.parser.health[message].implausible == int(beyond)
    top, chain = compiled_levels(bad, vehicle)
    assert top == 0
    assert chain.stats.implausible == int(beyond) == replay.parser.stats.implausible


def test_a_run_of_frames_the_physics_forbids_is_dropped_and_makes_the_input_invalid(
    frames, vehicle
):
    """Three frames of a_y 8 m/s² on a straight drive: a jump the limit allows only after
    four cycles, so each is rejected: after three lost frames VDC2 is stale (the
    estimate invalid) and nothing is raised."""
    bad = edited(frames, "VDC2", "LateralAcceleration", 3.0, lambda v: 8.0, n=3)
    top, replay = service_levels(bad, vehicle)
    assert top == 0
    h = replay.parser.health["VDC2"]
    assert h.implausible == 3 and h.timeouts == 1
    top, chain = compiled_levels(bad, vehicle)
    assert top == 0 and chain.stats.implausible == 3


def test_a_second_sender_is_foreign_and_counted(frames, vehicle):
    """A VDC2 of a_y 4 m/s² from source address 0x99 beside the genuine one (was
    Critical): foreign traffic, counted as the message's other sender."""
    extra = []
    for t, can_id, data, ext in frames:
        extra.append((t, can_id, data, ext))
        if DB.message("VDC2").pgn == pgn_of(can_id) and 3.0 <= t < 3.5:
            forged = edited([(t, can_id, data, ext)], "VDC2", "LateralAcceleration", 0, 4.0 * 2048)
            extra.append((t + 1e-4, (can_id & ~0xFF) | 0x99, forged[0][2], ext))
    top, replay = service_levels(extra, vehicle)
    assert top == 0
    h = replay.parser.health["VDC2"]
    assert h.other_sender == 50 and h.other_sender_sa == 0x99 and h.implausible == 0
    top, chain = compiled_levels(extra, vehicle)
    assert top == 0 and chain.stats.other_sender == 50


@pytest.mark.slow
def test_analyze_gives_no_warning_for_one_edited_frame(frames, tmp_path):
    """The issue's reproduction: a candump with one VDC2 frame at a_y 4 m/s², then
    ``analyze --json``."""
    bad = edited(frames, "VDC2", "LateralAcceleration", 3.0, lambda v: 4.0)
    log = tmp_path / "edited.log"
    log.write_text("".join(f"({t:.6f}) vcan0 {i:08X}#{d.hex().upper()}\n" for t, i, d, _ in bad))
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "analyze", str(log), "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    drive = json.loads(out.stdout)
    drive = drive["drives"][0] if "drives" in drive else drive
    assert drive["warnings"] == []


MESSAGES = st.sampled_from([m for m in INPUT_MESSAGES])


@st.composite
def frame_edits(draw):
    """An input message, one of its signals, a raw value over the signal's whole range,
    a time and a run of 1..3 frames."""
    name = draw(MESSAGES)
    cm = CDB.get_message_by_name(name)
    sig = draw(st.sampled_from([s for s in cm.signals if s.name not in ("Crc", "Counter")]))
    raw = draw(st.integers(0, (1 << sig.length) - 1))
    if sig.is_signed:
        raw -= 1 << (sig.length - 1)
    t = draw(st.floats(EDIT_FROM_S, EDIT_TO_S))
    return name, sig.name, t, raw, draw(st.integers(1, 3))


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(frame_edits())
def test_no_single_frame_edit_raises_a_level(frames, vehicle, edit):
    """Property: one frame (or a run of up to three) of any input, any signal set to any
    raw value, on a straight drive with CAN.md's noise and frame losses: no level."""
    name, signal, t, raw, n = edit
    bad = edited(frames, name, signal, t, raw, n=n)
    assert service_levels(bad, vehicle)[0] == 0


def test_without_the_confirmation_one_frame_raises_a_level(frames, vehicle):
    """The tests above can fail: with neither of the warning's defences (``[warning]
    confirm_s = 0``, and the raw LTR decided on: ``band_hz = 0``, a lift-off counted at
    once) a level frame +15 mm (within the plausibility limit) raises a level again."""
    raw = {"confirm_s": 0.0, "band_hz": 0.0, "liftoff_cycles": 1}
    immediate = replace(
        vehicle, sections={**vehicle.sections, "warning": {**vehicle.sections["warning"], **raw}}
    )
    bad = edited(frames, "SuspensionLevelTractor", "LevelFrontLeft", 3.0, lambda v: v + 15.0)
    assert service_levels(bad, immediate)[0] > 0
    assert compiled_levels(bad, immediate)[0] > 0


# ---------------------------------------------------------------- the live service


def _harness_frames(frames: list[Frame]) -> list[tuple[float, int, bytes]]:
    return [(t, can_id, data) for t, can_id, data, _ in frames]


def _levels_and_dtcs(sent) -> tuple[set[int], set[tuple[int, int]]]:
    from test_dm1 import decode, dtcs_of

    warning = DB.message("RolloverWarning").pgn
    cm = CDB.get_message_by_name("RolloverWarning")
    levels = {
        int(cm.decode(m.data, decode_choices=False)["WarningLevel"])
        for m in sent
        if pgn_of(m.arbitration_id) == warning
    }
    described = decode([(m.arbitration_id, bytes(m.data)) for m in sent if m.dlc == 8])
    dtcs = {tuple(dtc[:2]) for d in described for dtc in dtcs_of(d)}
    return levels, dtcs


def test_the_service_drops_a_forged_frame_and_raises_implausible_input(frames):
    """On the bus: one VDC2 frame at a_y 4 m/s² (was Critical for 0.5 s): every
    RolloverWarning says None, DM1 carries 'implausible input' for a second, and the
    frame counts as dropped in RolloverStatus."""
    from service_harness import Harness

    from service.can.faults import Fault

    bad = edited(frames, "VDC2", "LateralAcceleration", 3.0, lambda v: 4.0)
    h = Harness()
    h.play(_harness_frames([f for f in bad if f[0] < 3.5]))
    assert Fault.IMPLAUSIBLE_INPUT in h.service.faults.active_faults
    h.play(_harness_frames([f for f in bad if f[0] >= 3.5]))
    assert Fault.IMPLAUSIBLE_INPUT not in h.service.faults.active_faults  # 1 s later
    sent = h.received()
    h.close()
    levels, dtcs = _levels_and_dtcs(sent)
    assert levels == {0}
    assert (Fault.IMPLAUSIBLE_INPUT.spn, Fault.IMPLAUSIBLE_INPUT.fmi) in dtcs
    status = CDB.get_message_by_name("RolloverStatus")
    dropped = [
        status.decode(m.data)["FramesDropped"]
        for m in sent
        if pgn_of(m.arbitration_id) == DB.message("RolloverStatus").pgn
    ]
    assert max(dropped) >= 1


def test_the_service_reports_a_second_sender_and_ignores_it(frames, caplog):
    """A VDC2 of a_y 4 m/s² from SA 0x99 beside the genuine one for 0.5 s (was
    Critical): foreign, logged, DTC 'two senders' while it lasts and a second after."""
    from service_harness import Harness

    from service.can.faults import Fault
    from service.onboard.status import ServiceState

    vdc2 = DB.message("VDC2")
    out = []
    for t, can_id, data, _ in frames:
        out.append((t, can_id, data))
        if pgn_of(can_id) == vdc2.pgn and 3.0 <= t < 3.5:
            forged = edited([(t, can_id, data, True)], "VDC2", "LateralAcceleration", 0, 4 * 2048)
            out.append((t + 1e-4, vdc2.arbitration_id(0x99), forged[0][2]))
    h = Harness()
    h.play([f for f in out if f[0] < 3.5])
    assert Fault.TWO_SENDERS in h.service.faults.active_faults
    assert h.service.state is ServiceState.DEGRADED
    h.play([f for f in out if f[0] >= 3.5])
    assert Fault.TWO_SENDERS not in h.service.faults.active_faults
    sent = h.received()
    assert h.service.parser.health["VDC2"].other_sender == 50
    h.close()
    levels, dtcs = _levels_and_dtcs(sent)
    assert levels == {0}
    assert (Fault.TWO_SENDERS.spn, Fault.TWO_SENDERS.fmi) in dtcs
    assert any("source address 0x99, expected 0x0b" in r.getMessage() for r in caplog.records)


def test_an_input_address_by_configuration(frames):
    """``--input-address VDC2=0x99``: VDC2 is taken from 0x99 only; the DBC's 0x0B is
    the other sender."""
    from service_harness import Harness

    from service.cli.options import input_addresses
    from service.onboard.runtime import ServiceConfig

    vdc2 = DB.message("VDC2")
    moved = [
        (t, vdc2.arbitration_id(0x99) if pgn_of(i) == vdc2.pgn else i, d) for t, i, d, _ in frames
    ]
    h = Harness(config=ServiceConfig(input_addresses=input_addresses("VDC2=0x99")))
    h.play(moved[: len(moved) // 2])
    assert h.service.parser.health["VDC2"].good_frames > 100
    assert h.service.parser.health["VDC2"].other_sender == 0
    h.close()
    with pytest.raises(Exception, match="MSG=SA"):
        input_addresses("VDC3=0x99")
    with pytest.raises(Exception, match=r"0\.\.253"):
        input_addresses("VDC2=0x1FF")


def _silenced(frames: list[Frame], a: float, b: float) -> list[Frame]:
    """``frames`` without any frame in [a, b) [s]: the whole bus silent."""
    return [f for f in frames if not a <= f[0] < b]


@pytest.mark.parametrize(
    ("gap_s", "message", "signal", "change"),
    [
        (0.1, "VDC2", "LateralAcceleration", 8.0),
        (0.2, "VDC2", "LateralAcceleration", 10.0),
        (0.2, "SuspensionLevelTractor", "LevelFrontLeft", 100.0),
    ],
)
def test_one_edited_frame_after_a_short_silence_raises_no_level(
    frames, vehicle, gap_s, message, signal, change
):
    """A bus silence shorter than the observer's restart (0.25 s), then one edited frame
    (review: was Critical in both chains): the limit does not grow with the silence,
    and the silence is no credit towards a level."""
    # the message's second frame after the silence (its first may come before the
    # frames that confirm the time gate's new frame time)
    bad = edited(_silenced(frames, 3.0 - gap_s, 3.0), message, signal, 3.012, lambda v: v + change)
    top, replay = service_levels(bad, vehicle)
    assert top == 0 and replay.parser.health[message].implausible == 1
    top, chain = compiled_levels(bad, vehicle)
    assert top == 0 and chain.stats.implausible == 1


def test_a_level_that_really_moved_is_taken_after_three_implausible_frames(frames, vehicle):
    """A level sensor that jumps by 70 mm and stays there (re-zeroed, or it moved while
    its frames were lost): three frames rejected, then the held value is the outlier and
    the new one is taken; meanwhile the message is invalid (three failures in its
    window), valid again once the window heals."""
    layout = DB.message("SuspensionLevelTractor")
    n = sum(1 for f in frames if f[0] >= 3.0 and BY_PGN.get(pgn_of(f[1])) is layout)
    moved = edited(frames, layout.name, "LevelFrontLeft", 3.0, lambda v: v + 70.0, n=n)
    replay = Replay(vehicle, deadline_s=DEADLINE_S)
    valid = [(c.measurement.t, c.measurement.fresh) for c, _ in replay.cycles(moved)]
    h = replay.parser.health[layout.name]
    assert h.implausible == 3 and h.values["LevelFrontLeft"] > 60.0  # 3 periods: 60 mm
    assert not all(ok for t, ok in valid if 3.0 <= t < 3.1)  # invalid for a while
    assert all(ok for t, ok in valid if t > 3.5)  # and valid again
    _, chain = compiled_levels(moved, vehicle)
    assert chain.stats.implausible == 3


@pytest.mark.parametrize("ahead_s", [0.02, 0.5, 0.99])
def test_one_frame_stamped_ahead_times_no_input_out(frames, vehicle, ahead_s):
    """Review finding: one BodyMotion frame stamped +0.5 s (within the time gate's
    second) timed every other input out and closed cycles half a second ahead. The
    clocks take a frame's time at most 20 ms after the latest stamp before it
    (:func:`service.can.parser.corroborated`): no timeout, the cycles and their steps
    as on the clean drive, in the service's chain and the compiled one alike; the
    frame itself is not dropped (a real bus's late bursts must not be)."""
    body = DB.message("BodyMotion")
    k = next(j for j, f in enumerate(frames) if f[0] >= 3.0 and BY_PGN.get(pgn_of(f[1])) is body)
    bad = list(frames)
    t, can_id, data, ext = bad[k]
    bad[k] = (t + ahead_s, can_id, data, ext)
    clean = Replay(vehicle, deadline_s=DEADLINE_S)
    clean_cycles = [c for c, _ in clean.cycles(frames)]
    replay = Replay(vehicle, deadline_s=DEADLINE_S)
    cycles = [c for c, _ in replay.cycles(bad)]
    assert replay.parser.stats.timeouts == clean.parser.stats.timeouts == 0
    assert replay.parser.stats.dropped == clean.parser.stats.dropped
    assert abs(len(cycles) - len(clean_cycles)) <= 1
    assert sum(c.dt for c in cycles) == pytest.approx(sum(c.dt for c in clean_cycles), abs=0.02)
    assert all(c.measurement.fresh for c in cycles if c.measurement.t > 1.0)
    assert replay.pipeline.errors == 0
    _, chain = compiled_levels(bad, vehicle)
    assert chain.stats == replay.parser.stats and chain.cycles == len(cycles)
