"""J1939 identifier helpers: round trips and the project's errors."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from service.can import j1939
from service.errors import CanError, EncodeError


@given(
    priority=st.integers(0, 7),
    pgn=st.integers(0, j1939.PGN_MASK),
    sa=st.integers(0, 0xFF),
    da=st.integers(0, 0xFF),
)
def test_can_id_round_trip(priority, pgn, sa, da):
    can_id = j1939.make_can_id(priority, pgn, sa, da)
    assert 0 <= can_id <= j1939.ID_MASK
    assert j1939.priority_of(can_id) == priority
    assert j1939.source_address_of(can_id) == sa
    pdu1 = (pgn >> 8) & 0xFF < j1939.PDU2_MIN_PF
    assert j1939.pgn_of(can_id) == (pgn & 0x3FF00 if pdu1 else pgn)
    if pdu1:
        assert (can_id >> 8) & 0xFF == da


@given(st.integers(0, j1939.SPN_MAX))
def test_spn_round_trip(spn):
    low, high = j1939.split_spn(spn)
    assert (high << 16) | low == spn and 0 <= low < 2**16 and 0 <= high < 8


def test_out_of_range_fields_raise_encode_error():
    with pytest.raises(EncodeError, match="priority 8"):
        j1939.make_can_id(8, 0xFECA, 0x2A)
    with pytest.raises(EncodeError, match="18 bits"):
        j1939.make_can_id(6, 1 << 18, 0x2A)
    with pytest.raises(EncodeError, match="source address"):
        j1939.make_can_id(6, 0xFECA, 0x100)
    with pytest.raises(CanError, match="SPN"):
        j1939.split_spn(-1)
