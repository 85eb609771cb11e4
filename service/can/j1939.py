"""SAE J1939 identifier arithmetic and DM1 helpers.

A 29-bit J1939 identifier is ``priority(3) | EDP(1) | DP(1) | PF(8) | PS(8) |
SA(8)``. The parameter group number (PGN) is the 18 bits ``EDP | DP | PF |
PS``, except for PDU1 formats (PF < 240), where PS is a destination address
and not part of the PGN. Matching a frame "with the source address masked"
means comparing PGNs, which also ignores the priority bits.
"""

from __future__ import annotations

from typing import Final

from numba import njit

from service.errors import EncodeError

ID_MASK: Final = 0x1FFFFFFF
"""The 29 bits of an extended CAN identifier."""

PGN_MASK: Final = 0x3FFFF
"""The 18 bits of a PGN (EDP, DP, PF, PS)."""

SPN_MAX: Final = 0x7FFFF
"""The largest 19-bit suspect parameter number."""

PDU2_MIN_PF: Final = 240
"""PDU format values from 240 up are PDU2 (broadcast, PS is a group extension)."""


@njit(cache=True)
def pgn_of(can_id: int) -> int:
    """The PGN of a 29-bit identifier, priority and source address masked.

    For PDU1 identifiers the destination address (PS) is masked as well (compiled: the
    frame parser's identifier match calls it too).
    """
    pgn = (can_id >> 8) & PGN_MASK
    if ((pgn >> 8) & 0xFF) < PDU2_MIN_PF:
        pgn &= 0x3FF00
    return pgn


def source_address_of(can_id: int) -> int:
    """The source address (low 8 bits) of a J1939 identifier."""
    return can_id & 0xFF


def priority_of(can_id: int) -> int:
    """The priority (0 highest .. 7 lowest) of a 29-bit identifier."""
    return (can_id >> 26) & 0x7


def make_can_id(priority: int, pgn: int, source_address: int, destination: int = 0xFF) -> int:
    """Build a 29-bit identifier from its J1939 fields.

    ``destination`` is used only for PDU1 PGNs (PF < 240), where it takes the
    PS byte; 0xFF is the global address. Raises :class:`EncodeError` when a
    field does not fit.
    """
    if not 0 <= priority <= 7:
        raise EncodeError(f"J1939 priority {priority} is outside 0..7")
    if not 0 <= pgn <= PGN_MASK:
        raise EncodeError(f"PGN {pgn:#x} does not fit in 18 bits")
    if not 0 <= source_address <= 0xFF:
        raise EncodeError(f"source address {source_address:#x} does not fit in 8 bits")
    if ((pgn >> 8) & 0xFF) < PDU2_MIN_PF:
        pgn = (pgn & 0x3FF00) | (destination & 0xFF)
    return (priority << 26) | (pgn << 8) | source_address


def split_spn(spn: int) -> tuple[int, int]:
    """Split a 19-bit SPN into the DM1 fields (low 16 bits, high 3 bits).

    Raises :class:`EncodeError` for an SPN outside 0..SPN_MAX.
    """
    if not 0 <= spn <= SPN_MAX:
        raise EncodeError(f"SPN {spn} is outside 0..{SPN_MAX}")
    return spn & 0xFFFF, spn >> 16
