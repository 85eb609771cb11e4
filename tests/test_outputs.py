"""OutputScheduler and ServiceStatus against cantools, autosar-e2e and the contract of CAN.md."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import cantools
import e2e.p01
import numpy as np
import pytest

from service.can import load_database
from service.chain.pipeline import CycleResult
from service.drivelog.topics import TOPICS
from service.errors import ConfigError
from service.estimation.estimator import Estimate, Measurement
from service.estimation.warning import WarningLevel, WarningState
from service.onboard.outputs import OUTPUT_PERIODS_S, OutputScheduler
from service.onboard.status import INPUT_NAMES, ServiceState, ServiceStatus

DBC = Path(__file__).parent.parent / "dbc" / "rollover.dbc"
PGN = {
    "RolloverWarning": 0xFF20,
    "AxleLoadTransfer": 0xFF21,
    "WheelLoadsTractor": 0xFF22,
    "WheelLoadsTrailer": 0xFF23,
    "RolloverStatus": 0xFF24,
}
FN = np.array([31_000.0, 29_500.0, 52_000.0, 48_250.0, 40_010.0, 39_990.0])
LTR_AXLES = np.array([-0.123, 0.456, -0.789])


@pytest.fixture(scope="module")
def dbc() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC))


def estimate(valid: bool = True, **over: object) -> Estimate:
    fields: dict[str, object] = {
        "t": 1.0,
        "q": np.zeros(8),
        "qd": np.zeros(8),
        "qdd": np.zeros(8),
        "fn": FN.copy(),
        "ltr_axles": LTR_AXLES.copy(),
        "ltr_vehicle": 0.2345,
        "u": np.zeros(6),
        "valid": valid,
    }
    fields.update(over)
    return Estimate(**fields)  # type: ignore[arg-type]


def result(
    est: Estimate | None = None,
    *,
    ttr: float | None = 1.23,
    level: WarningLevel = WarningLevel.WARNING,
    axle: int = 2,
    ltr_critical: float = -0.789,
    changed: bool = False,
) -> CycleResult:
    est = estimate() if est is None else est
    state = WarningState(
        t=est.t,
        level=level,
        name=level.label,
        ltr_critical=ltr_critical,
        ltr_vehicle=est.ltr_vehicle,
        ttr=ttr,
        axle=axle,
        sensor_fault=not est.valid,
        changed=changed,
    )
    return CycleResult(est, ttr, state)


def status(**over: object) -> ServiceStatus:
    fields: dict[str, object] = {
        "state": ServiceState.RUNNING,
        "observer_converged": True,
        "inputs_fresh": (True, False, True, True, False),
        "e2e_errors": 7,
        "frames_dropped": 12,
        "cycle_overruns": 3,
        "source_address": 0x2A,
        "frames_rx": 41_000,
        "frames_tx": 17_000,
        "active_dtcs": ("520193/9",),
    }
    fields.update(over)
    return ServiceStatus(**fields)  # type: ignore[arg-type]


def by_name(frames: list[tuple[int, bytes]]) -> dict[str, bytes]:
    names = {pgn: name for name, pgn in PGN.items()}
    out = {}
    for can_id, data in frames:
        out[names[(can_id >> 8) & 0xFFFF]] = data
    return out


def raw(dbc: cantools.database.can.Database, name: str, data: bytes) -> dict[str, int]:
    """The raw data-signal values of one frame (E2E Crc and Counter left out)."""
    values = dbc.get_message_by_name(name).decode(data, decode_choices=False, scaling=False)
    return {k: v for k, v in values.items() if k not in ("Crc", "Counter")}


def test_every_frame_decodes_to_the_cycle_values(dbc: cantools.database.can.Database) -> None:
    sched = OutputScheduler(load_database())
    frames = sched.cycle(0.0, result(), status(), 6.78, 0.1234)
    assert [can_id for can_id, _ in frames] == [
        dbc.get_message_by_name(n).frame_id for n in OUTPUT_PERIODS_S
    ]
    decoded = {
        dbc.get_message_by_frame_id(i).name: dbc.decode_message(i, d, decode_choices=False)
        for i, d in frames
    }
    w = decoded["RolloverWarning"]
    assert w["WarningLevel"] == 2 and w["CriticalAxle"] == 2
    assert w["EstimateValid"] == 1 and w["SensorFault"] == 0
    assert w["LtrVehicle"] == pytest.approx(0.2345, abs=0.001)
    assert w["LtrCritical"] == pytest.approx(-0.789, abs=0.001)
    assert w["TimeToRollover"] == pytest.approx(1.23, abs=0.02)
    a = decoded["AxleLoadTransfer"]
    got = [a["LtrSteer"], a["LtrDrive"], a["LtrTrailer"]]
    np.testing.assert_allclose(got, LTR_AXLES, atol=0.001)
    t, tr = decoded["WheelLoadsTractor"], decoded["WheelLoadsTrailer"]
    loads = [
        t["WheelLoadFrontLeft"],
        t["WheelLoadFrontRight"],
        t["WheelLoadRearLeft"],
        t["WheelLoadRearRight"],
        tr["WheelLoadTrailerLeft"],
        tr["WheelLoadTrailerRight"],
    ]
    np.testing.assert_allclose(loads, FN / 1000.0, atol=0.01)
    assert tr["RoadRoughness"] == pytest.approx(6.78, abs=0.1)
    assert tr["DynamicLoadCoefficient"] == pytest.approx(0.1234, abs=0.002)
    s = decoded["RolloverStatus"]
    assert s["ServiceState"] == 2 and s["ObserverConverged"] == 1
    assert s["InputsFresh"] == 0b01101  # bit i: input i of CAN.md's table
    assert (s["E2eErrors"], s["FramesDropped"], s["CycleOverruns"]) == (7, 12, 3)
    assert sched.saturation_count == 0


def test_e2e_crc_and_counters_agree_with_autosar_e2e() -> None:
    sched = OutputScheduler(load_database())
    counters: dict[str, list[int]] = {"RolloverWarning": [], "AxleLoadTransfer": []}
    for k in range(80):
        for name, data in by_name(sched.cycle(k * 0.01, result(), status(), 1.0, 0.1)).items():
            if name in counters:
                assert e2e.p01.e2e_p01_check(bytearray(data), PGN[name]), (k, name)
                assert not e2e.p01.e2e_p01_check(bytearray(data), PGN[name] ^ 1)
                counters[name].append(data[1] & 0x0F)
    for seq in counters.values():
        assert len(seq) == 40
        assert seq == [i % 15 for i in range(40)]  # 0..14, wrapping 14 -> 0


def count_frames(frames: list[tuple[int, bytes]]) -> Counter[str]:
    names = {pgn: name for name, pgn in PGN.items()}
    return Counter(names[(can_id >> 8) & 0xFFFF] for can_id, _ in frames)


@pytest.mark.parametrize("jitter_s", [0.0, 0.003])
def test_one_second_schedule(jitter_s: float) -> None:
    """50 of each 20 ms frame, 10 RolloverStatus, +1 RolloverWarning per level change
    off the 20 ms slots; a change on a slot shares the slot's frame."""
    sched = OutputScheduler(load_database())
    rng = np.random.default_rng(3)
    changes_off_slot = {7, 31, 55}
    change_on_slot = 40
    total: Counter[str] = Counter()
    warning_cycles = []
    for k in range(100):
        t = k * 0.01 + (rng.uniform(-jitter_s, jitter_s) if k else 0.0)
        changed = k in changes_off_slot or k == change_on_slot
        frames = sched.cycle(t, result(changed=changed), status(), 1.0, 0.1)
        c = count_frames(frames)
        assert max(c.values(), default=0) <= 1  # never two of a message in one cycle
        if c["RolloverWarning"]:
            warning_cycles.append(k)
        total += c
    assert total["RolloverWarning"] == 50 + len(changes_off_slot)
    for name in ("AxleLoadTransfer", "WheelLoadsTractor", "WheelLoadsTrailer"):
        assert total[name] == 50
    assert total["RolloverStatus"] == 10
    assert set(changes_off_slot) | {change_on_slot} <= set(warning_cycles)
    assert sched.slots_skipped == 0


def test_gap_skips_missed_slots_without_a_burst() -> None:
    sched = OutputScheduler(load_database())
    times = [k * 0.01 for k in range(20)] + [0.5 + k * 0.01 for k in range(50)]
    per_cycle = [count_frames(sched.cycle(t, result(), status(), 1.0, 0.1)) for t in times]
    assert all(max(c.values(), default=0) <= 1 for c in per_cycle)
    assert per_cycle[20]["RolloverWarning"] == 1 and per_cycle[20]["RolloverStatus"] == 1
    after = sum(per_cycle[20:], Counter())
    assert after["RolloverWarning"] == 25 and after["RolloverStatus"] == 5
    # slots stay on the absolute 20 ms grid: the cycles at 0.50, 0.52, ... send
    assert [i for i in range(20, 70) if per_cycle[i]["AxleLoadTransfer"]] == list(range(20, 70, 2))
    # the frame at 0.50 serves the overdue slot; 0.22..0.50 (15 x 4 messages) and
    # 0.3, 0.4, 0.5 of RolloverStatus are skipped
    assert sched.slots_skipped == 15 * 4 + 3


def test_invalid_estimate_sends_not_available(dbc: cantools.database.can.Database) -> None:
    m = Measurement(t=2.0, q=np.zeros(8), ay_meas=0.0)
    res = result(
        Estimate.invalid(m), ttr=None, level=WarningLevel.NONE, axle=3, ltr_critical=math.nan
    )
    sched = OutputScheduler(load_database())
    frames = by_name(sched.cycle(0.0, res, status(), math.nan, math.nan))
    w = raw(dbc, "RolloverWarning", frames["RolloverWarning"])
    assert w["EstimateValid"] == 0 and w["SensorFault"] == 1
    assert w["WarningLevel"] == 0 and w["CriticalAxle"] == 3
    assert w["LtrVehicle"] == w["LtrCritical"] == 0x7FF
    assert w["TimeToRollover"] == 0xFF
    a = raw(dbc, "AxleLoadTransfer", frames["AxleLoadTransfer"])
    assert set(a.values()) == {0x7FF}
    t = raw(dbc, "WheelLoadsTractor", frames["WheelLoadsTractor"])
    assert set(t.values()) == {0xFFFF}
    tr = raw(dbc, "WheelLoadsTrailer", frames["WheelLoadsTrailer"])
    assert tr["WheelLoadTrailerLeft"] == tr["WheelLoadTrailerRight"] == 0xFFFF
    assert tr["RoadRoughness"] == tr["DynamicLoadCoefficient"] == 0xFF
    # finite numbers in an invalid estimate are not sent either
    frames = by_name(sched.cycle(0.02, result(estimate(valid=False)), status(), 1.0, 0.1))
    assert raw(dbc, "RolloverWarning", frames["RolloverWarning"])["LtrVehicle"] == 0x7FF
    assert set(raw(dbc, "WheelLoadsTractor", frames["WheelLoadsTractor"]).values()) == {0xFFFF}
    assert sched.saturation_count == 0


def test_nan_in_a_valid_estimate_and_no_ttr(dbc: cantools.database.can.Database) -> None:
    fn = FN.copy()
    fn[3] = math.nan
    la = LTR_AXLES.copy()
    la[2] = math.nan
    res = result(estimate(fn=fn, ltr_axles=la), ttr=None)
    frames = by_name(OutputScheduler(load_database()).cycle(0.0, res, status(), 2.0, 0.1))
    w = raw(dbc, "RolloverWarning", frames["RolloverWarning"])
    assert w["TimeToRollover"] == 0xFF  # none predicted within the horizon
    assert w["EstimateValid"] == 1
    a = raw(dbc, "AxleLoadTransfer", frames["AxleLoadTransfer"])
    assert a["LtrTrailer"] == 0x7FF and a["LtrSteer"] == round((-0.123 + 1.024) / 0.001)
    t = raw(dbc, "WheelLoadsTractor", frames["WheelLoadsTractor"])
    assert t["WheelLoadRearRight"] == 0xFFFF and t["WheelLoadFrontLeft"] == 3100


def test_out_of_range_values_saturate_and_are_counted(
    dbc: cantools.database.can.Database,
) -> None:
    fn = FN.copy()
    fn[0], fn[5] = -1200.0, 1e7  # a lifted wheel's estimate below 0; an absurd load
    res = result(
        estimate(fn=fn, ltr_axles=np.array([1.5, -3.0, math.inf]), ltr_vehicle=-1.2),
        ttr=9.0,
        ltr_critical=1.5,
        axle=7,
    )
    st = status(e2e_errors=70_000, frames_dropped=0xFFFF, cycle_overruns=2**40, state=9)
    sched = OutputScheduler(load_database())
    frames = by_name(sched.cycle(0.0, res, st, 40.0, 0.9))
    w = raw(dbc, "RolloverWarning", frames["RolloverWarning"])
    assert w["LtrVehicle"] == 0 and w["LtrCritical"] == 2045  # -1.024, 1.021
    assert w["TimeToRollover"] == 253 and w["CriticalAxle"] == 3  # 5.06 s, the field max
    a = raw(dbc, "AxleLoadTransfer", frames["AxleLoadTransfer"])
    assert (a["LtrSteer"], a["LtrDrive"], a["LtrTrailer"]) == (2045, 0, 2045)
    t = raw(dbc, "WheelLoadsTractor", frames["WheelLoadsTractor"])
    tr = raw(dbc, "WheelLoadsTrailer", frames["WheelLoadsTrailer"])
    assert t["WheelLoadFrontLeft"] == 0 and tr["WheelLoadTrailerRight"] == 65533
    assert tr["RoadRoughness"] == 253 and tr["DynamicLoadCoefficient"] == 253
    s = raw(dbc, "RolloverStatus", frames["RolloverStatus"])
    # 0xFFFF / 0xFFFE are "not available" / "error": counters stop at 65533
    assert s["E2eErrors"] == s["FramesDropped"] == s["CycleOverruns"] == 65533
    assert s["ServiceState"] == 4
    assert sched.saturations["E2eErrors"] == 1 and sched.saturations["LtrSteer"] == 1
    assert sched.saturation_count == 15
    before = sched.saturation_count
    sched.cycle(0.02, res, st, 40.0, 0.9)  # 20 ms frames again, no status
    assert sched.saturation_count == before + 11


def test_source_address(dbc: cantools.database.can.Database) -> None:
    sched = OutputScheduler(load_database(), source_address=0x2A)
    assert {i & 0xFF for i, _ in sched.cycle(0.0, result(), status(), 1.0, 0.1)} == {0x2A}
    sched.source_address = 0x80  # lost the claim, moved to the self-configurable range
    frames = sched.cycle(0.02, result(), status(), 1.0, 0.1)
    assert frames and {i & 0xFF for i, _ in frames} == {0x80}
    for i, data in frames:
        message = dbc.get_message_by_frame_id((i & ~0xFF) | 0x2A)
        message.decode(data)
    sched.source_address = 0xFE  # cannot claim: J1939 allows no other traffic
    assert sched.source_address is None
    assert sched.cycle(0.04, result(), status(), 1.0, 0.1) == []
    sched.source_address = 0x81
    ids = [i for i, _ in sched.cycle(0.06, result(), status(), 1.0, 0.1)]
    assert len(ids) == 4 and {i & 0xFF for i in ids} == {0x81}  # schedules ran on meanwhile
    with pytest.raises(ConfigError, match="source address"):
        sched.source_address = 0xFF


def test_status_message_fits_the_topic() -> None:
    msg = status().to_message(t=12.5)
    schema = TOPICS["/status"].schema
    assert set(schema["required"]) <= set(msg)
    types = {"number": float, "string": str, "boolean": bool, "object": dict}
    for key, spec in schema["properties"].items():
        assert isinstance(msg[key], types[spec["type"]]), key
    assert msg["state"] == "Running" and msg["state_code"] == 2
    assert msg["source_address"] == 0x2A
    assert msg["inputs_fresh"] is False
    assert msg["inputs"] == dict(zip(INPUT_NAMES, (True, False, True, True, False), strict=True))
    assert msg["counters"] == {
        "frames_rx": 41_000,
        "frames_tx": 17_000,
        "e2e_errors": 7,
        "frames_dropped": 12,
        "cycle_overruns": 3,
    }
    assert msg["active_dtcs"] == ["520193/9"]
    assert status(inputs_fresh=(True,) * 5).to_message()["inputs_fresh"] is True
    assert status(source_address=None).to_message()["source_address"] is None
    assert [s.label for s in ServiceState] == ["Init", "Converging", "Running", "Degraded", "Fault"]
