"""DM1 (active diagnostic trouble codes, J1939-73) with its J1939-21 transport.

Pure logic: :class:`Dm1Transmitter` returns the frames to send, the live
service puts them on the bus. The layouts (CAN.md, the DBC's ``DM1``):

* payload byte 0: lamps, 2 bits each (bits 7-6 MIL, 5-4 red stop, 3-2 amber
  warning, 1-0 protect); byte 1: lamp flash, sent 0xFF (do not flash);
* then 4 bytes per DTC: SPN low 16 bits (bytes 2-3 of the frame, little
  endian), byte 4 = FMI (bits 4-0) | SPN high 3 bits (bits 7-5), byte 5 =
  occurrence count (bits 6-0) | SPN conversion method 0 (bit 7);
* no active DTC: one DTC slot of SPN 0 / FMI 0 / OC 0; zero or one DTC: one
  8-byte frame (PGN 65226), bytes 6-7 0xFF;
* two DTCs or more: 2 + 4·n bytes over the broadcast announce message (BAM):
  TP.CM (PGN 0xEC00 to global: control byte 32, size LE, packet count, 0xFF,
  the PGN 65226 LE) then n TP.DT (PGN 0xEB00 to global: sequence number 1..,
  7 data bytes, the last padded with 0xFF), ``dt_gap_s`` apart, the first
  one ``dt_gap_s`` after the TP.CM (J1939-21: 50..200 ms).

The single frame equals the DBC's ``DM1`` message encoded by
:class:`~service.can.FrameEncoder` (lamps within the DBC's 0..1, flash "not
available"); ``tests/test_dm1.py`` checks that, and decodes both forms with
the independent decoder pretty-j1939.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Final

from service.can.faults import ActiveDtc
from service.errors import CanError, EncodeError

from . import j1939

logger = logging.getLogger(__name__)

DM1_PGN: Final = 0xFECA
"""PGN 65226, DM1."""
DM1_PRIORITY: Final = 6
"""Default priority of DM1 (J1939-73)."""
TP_CM_PGN: Final = 0xEC00
"""PGN 60416, transport protocol connection management (TP.CM)."""
TP_DT_PGN: Final = 0xEB00
"""PGN 60160, transport protocol data transfer (TP.DT)."""
TP_PRIORITY: Final = 7
"""Default priority of TP.CM and TP.DT (J1939-21)."""
TP_CM_BAM: Final = 32
"""TP.CM control byte of a broadcast announce message."""
TP_MAX_BYTES: Final = 1785
"""Largest transport payload [bytes] (255 packets of 7 bytes)."""
GLOBAL_ADDRESS: Final = 0xFF
"""J1939 destination address 'all'."""
MAX_SOURCE_ADDRESS: Final = 0xFD
"""Largest usable source address (0xFE is the null address, 0xFF global)."""
OC_NOT_AVAILABLE: Final = 127
"""Occurrence count value 'not available' (J1939-73)."""
NO_FLASH: Final = 0xFF
"""Lamp flash byte: every lamp 'do not flash' (2 bits of ones each)."""
DT_GAP_RANGE_S: Final = (0.05, 0.2)
"""Allowed gap between the packets of a BAM [s] (J1939-21)."""


def lamp_byte(lamps: tuple[int, int, int, int]) -> int:
    """Byte 0 of DM1 from ``(mil, red_stop, amber_warning, protect)``, 2-bit states each."""
    if any(not 0 <= s <= 3 for s in lamps):
        raise EncodeError(f"DM1 lamp states {tuple(lamps)} are not 2-bit values 0..3")
    mil, red_stop, amber_warning, protect = lamps
    return (mil << 6) | (red_stop << 4) | (amber_warning << 2) | protect


def encode_dtc(spn: int, fmi: int, occurrences: int) -> bytes:
    """The 4 bytes of one DTC (SPN conversion method 0); EncodeError if a field does not fit."""
    low, high = j1939.split_spn(spn)
    if not 0 <= fmi <= 0x1F:
        raise EncodeError(f"DM1: FMI {fmi} is outside 0..31")
    if not 0 <= occurrences <= OC_NOT_AVAILABLE:
        raise EncodeError(f"DM1: occurrence count {occurrences} is outside 0..127")
    return bytes((low & 0xFF, low >> 8, fmi | (high << 5), occurrences))


def dm1_payload(dtcs: Sequence[ActiveDtc], lamps: tuple[int, int, int, int]) -> bytes:
    """The DM1 payload: 8 bytes for zero or one DTC, else 2 + 4·n bytes.

    Raises :class:`EncodeError` for a field that does not fit or more DTCs
    than one transport session carries.
    """
    head = bytes((lamp_byte(lamps), NO_FLASH))
    if not dtcs:
        return head + encode_dtc(0, 0, 0) + b"\xff\xff"
    body = b"".join(encode_dtc(d.spn, d.fmi, d.occurrences) for d in dtcs)
    if len(dtcs) == 1:
        return head + body + b"\xff\xff"
    if len(head) + len(body) > TP_MAX_BYTES:
        raise EncodeError(f"DM1: {len(dtcs)} DTCs exceed the {TP_MAX_BYTES}-byte transport")
    return head + body


def bam_frames(pgn: int, payload: bytes, source_address: int) -> list[tuple[int, bytes]]:
    """The TP.CM BAM and the TP.DT frames that carry ``payload`` (9..1785 bytes) of ``pgn``."""
    if not 9 <= len(payload) <= TP_MAX_BYTES:
        raise EncodeError(f"a BAM carries 9..{TP_MAX_BYTES} bytes, not {len(payload)}")
    packets = -(-len(payload) // 7)
    size = len(payload)
    cm = bytes((TP_CM_BAM, size & 0xFF, size >> 8, packets, 0xFF)) + pgn.to_bytes(3, "little")
    cm_id = j1939.make_can_id(TP_PRIORITY, TP_CM_PGN, source_address, GLOBAL_ADDRESS)
    dt_id = j1939.make_can_id(TP_PRIORITY, TP_DT_PGN, source_address, GLOBAL_ADDRESS)
    frames = [(cm_id, cm)]
    for seq in range(1, packets + 1):
        chunk = payload[7 * (seq - 1) : 7 * seq]
        frames.append((dt_id, bytes((seq,)) + chunk + b"\xff" * (7 - len(chunk))))
    return frames


class Dm1Transmitter:
    """When to send DM1 and which frames: call :meth:`poll` every cycle.

    Parameters
    ----------
    source_address:
        The address DM1 is sent from (the claimed one); None keeps DM1 silent
        (no address, J1939-81). Settable when the address claim moves.
    period_s:
        DM1 period [s] (1 s, J1939-73).
    dt_gap_s:
        Gap between the frames of a BAM [s], 0.05..0.2 (J1939-21).

    Timing rules (times in seconds of the caller's clock):

    * a DM1 goes out at the first poll, then every ``period_s``, and at once
      when ``changed`` (the active DTC set changed) or ``requested`` (a
      Request for PGN 65226); each DM1 restarts the period;
    * a BAM in progress yields one TP.DT per poll once ``dt_gap_s`` has passed
      since the previous frame, so poll at least every 200 ms − ``dt_gap_s``;
    * a DM1 that falls due during a BAM (change or request) waits until the
      BAM has ended and ``dt_gap_s`` has passed, and then carries the DTCs of
      that poll: one transfer per source at a time (J1939-21), no receiver
      left with a half transfer, at most one BAM's duration of delay;
    * a new source address abandons a BAM in progress (its remaining TP.DT
      would come from an address the receivers hold no session for) and sends
      a DM1 from the new address at the next poll.
    """

    def __init__(
        self, source_address: int | None = 0x2A, *, period_s: float = 1.0, dt_gap_s: float = 0.05
    ) -> None:
        if not period_s > 0:
            raise CanError(f"DM1 period {period_s} s is not positive")
        if not DT_GAP_RANGE_S[0] <= dt_gap_s <= DT_GAP_RANGE_S[1]:
            raise CanError(f"BAM packet gap {dt_gap_s} s is outside J1939-21's 0.05..0.2 s")
        self.period_s = period_s
        self.dt_gap_s = dt_gap_s
        self._source_address = self._checked(source_address)
        self._next_due_s: float | None = None
        """Time of the next periodic DM1 [s]; None: at the next poll."""
        self._pending = False
        """A change or request fell due during a BAM."""
        self._bam: list[tuple[int, bytes]] = []
        """The TP.DT frames of the BAM in progress still to send."""
        self._quiet_until_s = float("-inf")
        """No transport frame before this time [s] (the packet gap)."""

    @staticmethod
    def _checked(address: int | None) -> int | None:
        if address is not None and not 0 <= address <= MAX_SOURCE_ADDRESS:
            raise CanError(f"DM1 source address {address:#x} is outside 0x00..0xFD")
        return address

    @property
    def source_address(self) -> int | None:
        """The source address DM1 goes out from; None while the ECU has none."""
        return self._source_address

    @source_address.setter
    def source_address(self, address: int | None) -> None:
        address = self._checked(address)
        if address == self._source_address:
            return
        if self._bam:
            logger.info("DM1 BAM abandoned: source address %s -> %s", self._source_address, address)
            self._bam.clear()
        self._source_address = address
        self._pending = True

    @property
    def in_transfer(self) -> bool:
        """True while a BAM has TP.DT frames left to send."""
        return bool(self._bam)

    def restart_schedule(self) -> None:
        """Drop a transfer in progress and make the DM1 due at the next :meth:`poll`
        (after the clock went back, the old due times lie in the future)."""
        self._bam = []
        self._quiet_until_s = -math.inf
        self._next_due_s = None

    def poll(
        self,
        now: float,
        dtcs: Sequence[ActiveDtc],
        lamps: tuple[int, int, int, int],
        *,
        changed: bool = False,
        requested: bool = False,
    ) -> list[tuple[int, bytes]]:
        """The ``(29-bit can_id, data)`` frames due at ``now`` [s] (see the class rules).

        ``dtcs`` and ``lamps`` are the current state (``FaultMonitor.active_dtcs``
        and ``.lamps``); they are encoded only when a DM1 starts. Raises
        :class:`EncodeError` for a DTC or lamp value that does not fit.
        """
        if changed or requested:
            self._pending = True
        if self._bam:
            if now < self._quiet_until_s:
                return []
            self._quiet_until_s = now + self.dt_gap_s
            return [self._bam.pop(0)]
        sa = self._source_address
        if sa is None or now < self._quiet_until_s:
            return []
        due = self._pending or self._next_due_s is None or now >= self._next_due_s
        if not due:
            return []
        payload = dm1_payload(dtcs, lamps)
        self._pending = False
        self._next_due_s = now + self.period_s
        if len(payload) == 8:
            return [(j1939.make_can_id(DM1_PRIORITY, DM1_PGN, sa), payload)]
        cm, *self._bam = bam_frames(DM1_PGN, payload, sa)
        self._quiet_until_s = now + self.dt_gap_s
        logger.debug(
            "DM1 BAM: %d DTCs, %d bytes, %d packets", len(dtcs), len(payload), len(self._bam)
        )
        return [cm]
