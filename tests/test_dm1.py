"""DM1 frames and timing, decoded by the independent pretty-j1939 and by the DBC.

pretty-j1939 ships a small digital annex (``J1939db.json``) that names DM1,
TP.CM/TP.DT and the address claim; its DM1 decoding (lamps, SPN, FMI, OC) is
hand-written and needs no SPN entries, and its transport tracker reassembles
BAMs. Every frame the transmitter returns goes through a fresh describer, as
a candump log would.
"""

import itertools
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pretty_j1939.describe import get_describer

from service.can import FrameEncoder, j1939, load_database
from service.can.dm1 import (
    DM1_PGN,
    DM1_PRIORITY,
    TP_CM_PGN,
    TP_DT_PGN,
    Dm1Transmitter,
    bam_frames,
    dm1_payload,
)
from service.can.faults import ActiveDtc, Fault, FaultMonitor, Lamps
from service.errors import CanError, EncodeError

DB = load_database()
AMBER = Lamps(amber_warning=1)
DTC_RE = re.compile(r"SPN (\d+) \(.*\), FMI (\d+), OC (\d+)")


def dtc(fault: Fault, oc: int = 1) -> ActiveDtc:
    return ActiveDtc(fault.spn, fault.fmi, oc, 0.0)


def decode(frames):
    """pretty-j1939's descriptions of the complete DM1s among ``frames`` (in order)."""
    describer = get_describer()
    out = []
    for can_id, data in frames:
        assert len(data) == 8 and 0 <= can_id <= j1939.ID_MASK
        d = describer(data, can_id)
        if d.get("_pgn") == DM1_PGN:
            out.append(d)
    return out


def dtcs_of(description) -> list[tuple[int, int, int]]:
    found = [DTC_RE.fullmatch(v) for k, v in description.items() if k.startswith("DTC ")]
    return [(int(m[1]), int(m[2]), int(m[3])) for m in found if m]


def run(tx, t0, t1, dtcs, lamps=AMBER, step=0.01, **first):
    """Poll every ``step`` s over [t0, t1): [(t, can_id, data)]; ``first`` flags the 1st poll."""
    out = []
    n = round((t1 - t0) / step)
    for k in range(n):
        t = t0 + k * step
        out += [(t, i, d) for i, d in tx.poll(t, dtcs, lamps, **(first if k == 0 else {}))]
    return out


def test_constants_match_the_dbc():
    m = DB.message("DM1")
    assert (m.pgn, m.priority) == (DM1_PGN, DM1_PRIORITY)
    tx = Dm1Transmitter()
    [(can_id, _)] = tx.poll(0.0, [], Lamps())
    assert can_id == m.frame_id == 0x18FECA2A


def test_no_active_dtc_frame():
    [(can_id, data)] = Dm1Transmitter().poll(0.0, [], Lamps())
    assert data == bytes.fromhex("00ff00000000ffff")
    [d] = decode([(can_id, data)])
    assert dtcs_of(d) == []  # SPN 0 / FMI 0 / OC 0 is the "no DTC" filler
    assert d["Amber Warning Lamp Status"] == "Off"
    assert d["Malfunction Indicator Lamp Status"] == "Off"


def test_single_dtc_frame_decoded_by_pretty_j1939_and_the_dbc():
    [(can_id, data)] = Dm1Transmitter().poll(0.0, [dtc(Fault.E2E_FAILURE, 3)], AMBER)
    assert can_id == 0x18FECA2A
    assert data == bytes((0x04, 0xFF, 0x02, 0xF0, 19 | 7 << 5, 3, 0xFF, 0xFF))
    [d] = decode([(can_id, data)])
    assert dtcs_of(d) == [(520194, 19, 3)]
    assert d["Amber Warning Lamp Status"] == "On"
    assert d["Red Stop Lamp Status"] == "Off"
    v = DB.dbc.get_message_by_name("DM1").decode(data, decode_choices=False)
    assert (int(v["SpnHigh"]) << 16) | int(v["SpnLow"]) == 520194  # J1939-73: 19-bit SPN
    assert (v["Fmi"], v["OccurrenceCount"], v["SpnConversionMethod"]) == (19, 3, 0)
    assert v["AmberWarningLampStatus"] == 1 and v["FlashAmberWarningLamp"] == 3


@settings(max_examples=200, deadline=None)
@given(
    spn=st.integers(0, j1939.SPN_MAX),
    fmi=st.integers(0, 31),
    oc=st.integers(0, 126),
    lamps=st.tuples(*[st.integers(0, 1)] * 4),
)
def test_single_frame_equals_the_dbc_encoding(spn, fmi, oc, lamps):
    low, high = j1939.split_spn(spn)
    mil, red, amber, protect = lamps
    expected = FrameEncoder(DB).encode(
        "DM1",
        {
            "MalfunctionIndicatorLampStatus": mil,
            "RedStopLampStatus": red,
            "AmberWarningLampStatus": amber,
            "ProtectLampStatus": protect,
            "SpnLow": low,
            "SpnHigh": high,
            "Fmi": fmi,
            "OccurrenceCount": oc,
            "SpnConversionMethod": 0,
        },
        fill_missing=True,  # the flash signals: "do not flash" (raw 3)
    )
    assert dm1_payload([ActiveDtc(spn, fmi, oc, 0.0)], Lamps(*lamps)) == expected


def test_several_dtcs_go_over_bam():
    m = FaultMonitor()
    m.update(0.0, {Fault.LEVEL_SENSOR_TIMEOUT: True, Fault.E2E_FAILURE: True})
    m.update(0.0, {Fault.E2E_FAILURE: False})
    m.update(0.5, {Fault.E2E_FAILURE: True, Fault.IMPLAUSIBLE_INPUT: True})
    sent = run(Dm1Transmitter(), 0.0, 0.5, m.active_dtcs, m.lamps)
    cm_id, cm = sent[0][1:]
    assert cm_id == 0x1CECFF2A  # priority 7, TP.CM to global, SA 0x2A
    size = 2 + 4 * 3
    assert cm == bytes((32, size, 0, 2, 0xFF, 0xCA, 0xFE, 0x00))
    dts = sent[1:]
    assert [i for _, i, _ in dts] == [0x1CEBFF2A] * 2
    assert [d[0] for _, _, d in dts] == [1, 2]
    payload = b"".join(d[1:] for _, _, d in dts)
    assert payload[size:] == b"\xff" * (7 * 2 - size)  # the last packet padded with 0xFF
    times = [t for t, _, _ in sent]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert all(0.05 - 1e-9 <= g <= 0.2 for g in gaps), gaps
    [d] = decode([(i, data) for _, i, data in sent])
    assert dtcs_of(d) == [(520192, 9, 1), (520194, 19, 2), (520196, 2, 1)]
    assert d["Amber Warning Lamp Status"] == "On"
    # hand-written J1939-21 reassembly agrees, byte for byte
    assert payload[:size] == dm1_payload(m.active_dtcs, m.lamps)
    assert payload[:2] == b"\x04\xff"


def test_bam_of_every_fault_and_its_packet_count():
    every = [dtc(f) for f in Fault]
    payload = dm1_payload(every, AMBER)
    assert len(payload) == 2 + 4 * len(Fault)
    packets = -(-len(payload) // 7)
    frames = bam_frames(DM1_PGN, payload, 0x80)
    assert len(frames) == 1 + packets and frames[0][1][3] == packets
    assert all(j1939.source_address_of(i) == 0x80 for i, _ in frames)
    assert j1939.pgn_of(frames[0][0]) == TP_CM_PGN and j1939.pgn_of(frames[1][0]) == TP_DT_PGN
    [d] = decode(frames)
    assert dtcs_of(d) == [(f.spn, f.fmi, 1) for f in Fault]


def test_period_change_and_request():
    tx = Dm1Transmitter()
    one = [dtc(Fault.BODY_MOTION_TIMEOUT)]
    sent = run(tx, 0.0, 3.0, one)
    assert [round(t, 6) for t, _, _ in sent] == [0.0, 1.0, 2.0]
    assert tx.poll(2.5, one, AMBER, requested=True)  # a Request: at once
    assert tx.poll(2.6, [], Lamps(), changed=True)[0][1] == bytes.fromhex("00ff00000000ffff")
    assert tx.poll(3.0, [], Lamps()) == []  # the period restarted at 2.6
    assert len(tx.poll(3.6, [], Lamps())) == 1


def test_a_change_during_a_bam_waits_for_its_end():
    tx = Dm1Transmitter()
    two = [dtc(Fault.LEVEL_SENSOR_TIMEOUT), dtc(Fault.OBSERVER_DIVERGENCE)]
    three = [*two, dtc(Fault.E2E_FAILURE)]
    sent = [(0.0, *f) for f in tx.poll(0.0, two, AMBER)]  # TP.CM
    assert len(sent) == 1 and tx.in_transfer
    assert tx.poll(0.02, three, AMBER, changed=True) == []  # waits: no second session
    sent += run(tx, 0.05, 0.5, three)
    # DT1, DT2 of the old BAM, then the new TP.CM one gap later, and its two packets
    assert [round(t, 6) for t, _, _ in sent] == [0.0, 0.05, 0.1, 0.15, 0.2, 0.25]
    got = decode([(i, d) for _, i, d in sent])
    assert [dtcs_of(d) for d in got] == [
        [(d.spn, d.fmi, 1) for d in two],
        [(d.spn, d.fmi, 1) for d in three],
    ]


def test_a_new_source_address_abandons_the_bam():
    tx = Dm1Transmitter()
    two = [dtc(Fault.LEVEL_SENSOR_TIMEOUT), dtc(Fault.OBSERVER_DIVERGENCE)]
    sent = [(0.0, *f) for f in tx.poll(0.0, two, AMBER)]
    sent += run(tx, 0.01, 0.06, two)  # the first TP.DT at 0.05
    tx.source_address = 0x80  # the claim moved
    assert not tx.in_transfer
    sent += run(tx, 0.06, 0.3, two)
    sources = [j1939.source_address_of(i) for _, i, _ in sent]
    assert sources == [0x2A, 0x2A, 0x80, 0x80, 0x80]
    assert round(sent[2][0], 6) == 0.1  # one packet gap after the last frame
    [d] = decode([(i, data) for _, i, data in sent])  # the half transfer never completes
    assert d["_sa"] == 0x80 and len(dtcs_of(d)) == 2


def test_silent_without_an_address():
    tx = Dm1Transmitter(None)
    assert tx.poll(0.0, [], Lamps(), requested=True) == []
    tx.source_address = 0x81
    [(can_id, _)] = tx.poll(0.1, [], Lamps())
    assert can_id == 0x18FECA81


def test_bad_values_raise_the_project_errors():
    tx = Dm1Transmitter()
    with pytest.raises(EncodeError, match="FMI 32"):
        tx.poll(0.0, [ActiveDtc(520192, 32, 1, 0.0)], AMBER)
    with pytest.raises(EncodeError, match="SPN"):
        tx.poll(0.0, [ActiveDtc(1 << 19, 2, 1, 0.0)], AMBER)
    with pytest.raises(EncodeError, match="occurrence count 128"):
        tx.poll(0.0, [ActiveDtc(520192, 2, 128, 0.0)], AMBER)
    with pytest.raises(EncodeError, match="lamp"):
        tx.poll(0.0, [], (0, 0, 4, 0))
    with pytest.raises(CanError, match="gap"):
        Dm1Transmitter(dt_gap_s=0.01)
    with pytest.raises(CanError, match="source address"):
        tx.source_address = 0xFE
    with pytest.raises(EncodeError, match=r"9\.\.1785"):
        bam_frames(DM1_PGN, b"\x00" * 8, 0x2A)
