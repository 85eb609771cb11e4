"""Every input whose loss changes an output raises a DTC of its own, read back from the
service's DM1 on the virtual bus by the independent decoder pretty-j1939 (CAN.md).

The inputs of CAN.md and their DTCs: the two level messages -> level sensor timeout,
BodyMotion -> body motion timeout, VDC2 -> VDC2 timeout (stale, or failing its checks:
VDC2 has no E2E, a wrong DLC goes to its window), CCVS1 -> speed timeout.
"""

from __future__ import annotations

import can
import pytest
from service_harness import Harness, scenario_frames
from test_dm1 import decode, dtcs_of

from service.can import load_database
from service.can.faults import Fault

DB = load_database()


def _pgn(can_id: int) -> int:
    return (can_id >> 8) & 0x3FFFF


def _dm1s(msgs: list[can.Message]) -> list[dict]:
    """pretty-j1939's descriptions of the complete DM1s the service sent (in order)."""
    return decode([(m.arbitration_id, bytes(m.data)) for m in msgs if m.dlc == 8])


def _last_warning(msgs: list[can.Message]) -> dict:
    name = "RolloverWarning"
    frames = [m for m in msgs if _pgn(m.arbitration_id) == DB.message(name).pgn]
    return DB.dbc.get_message_by_name(name).decode(frames[-1].data, decode_choices=False)


def test_silent_sensors_from_the_start_raise_every_timeout_dtc() -> None:
    """No sensor frame ever: each input's DTC goes active one timeout after the start
    (never-received inputs count as stale from the start), with the amber lamp."""
    h = Harness()
    start = h.started
    h.advance(2.0)
    sent = h.received()
    h.close()
    expected = {
        Fault.LEVEL_SENSOR_TIMEOUT: "SuspensionLevelTractor",
        Fault.BODY_MOTION_TIMEOUT: "BodyMotion",
        Fault.VDC2_TIMEOUT: "VDC2",
        Fault.SPEED_TIMEOUT: "CCVS1",
    }
    last = _dm1s(sent)[-1]
    assert {d[:2] for d in dtcs_of(last)} == {f.value for f in expected}
    assert last["Amber Warning Lamp Status"] == "On"
    since = {(d.spn, d.fmi): d.since_s for d in h.service.faults.active_dtcs}
    for fault, name in expected.items():
        timeout = h.service.parser.timeout_s(name)
        assert start + timeout - 1e-9 <= since[fault.value] < start + timeout + 0.05, fault


def _drop(name: str):  # type: ignore[no-untyped-def]
    pgn = DB.message(name).pgn
    return lambda t, i, d: None if _pgn(i) == pgn else (t, i, d)


def _short(name: str):  # type: ignore[no-untyped-def]
    pgn = DB.message(name).pgn
    return lambda t, i, d: (t, i, d[:7]) if _pgn(i) == pgn else (t, i, d)


@pytest.mark.parametrize(
    ("fault", "edit", "estimate_valid"),
    [
        (Fault.VDC2_TIMEOUT, _drop("VDC2"), 0),
        (Fault.VDC2_TIMEOUT, _short("VDC2"), 0),  # wrong DLC: every frame rejected
        (Fault.SPEED_TIMEOUT, _drop("CCVS1"), None),
        (Fault.LEVEL_SENSOR_TIMEOUT, _drop("SuspensionLevelTrailer"), 0),
    ],
    ids=["vdc2-stale", "vdc2-wrong-dlc", "ccvs1-stale", "trailer-level-stale"],
)
def test_a_lost_input_raises_its_dtc_and_the_amber_lamp(fault, edit, estimate_valid) -> None:  # type: ignore[no-untyped-def]
    frames = scenario_frames("lane-change", 5.0)
    h = Harness()
    h.play([f for f in frames if f[0] < 2.0])
    assert not h.service.faults.active_faults
    h.received()
    gap = [edit(*f) for f in frames if 2.0 <= f[0] < 3.0]
    h.play([f for f in gap if f is not None])
    during = h.received()
    assert fault in h.service.faults.active_faults
    dm1 = _dm1s(during)
    assert any(fault.value == d[:2] for m in dm1 for d in dtcs_of(m))
    assert dm1[-1]["Amber Warning Lamp Status"] == "On"
    if estimate_valid is not None:
        assert _last_warning(during)["EstimateValid"] == estimate_valid
    h.play([f for f in frames if f[0] >= 3.0])
    after = _dm1s(h.received())
    h.close()
    assert fault not in h.service.faults.active_faults  # recovers by itself
    assert dtcs_of(after[-1]) == [] and after[-1]["Amber Warning Lamp Status"] == "Off"
