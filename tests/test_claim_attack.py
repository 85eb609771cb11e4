"""An address-claim attack on the live service (virtual bus, pretty-j1939 decodes):
lower NAMEs claim 0x2A and every address of 128..247. The service sends "cannot claim"
from the null address, reports Fault where J1939 allows it (the cannot-claim message
itself, the log, /status, the summary: J1939-81 allows nothing else from 0xFE, so no
RolloverStatus and no DM1), retries with backoff, and comes back once the attack ends.
"""

from __future__ import annotations

from pathlib import Path

import can
from pretty_j1939.describe import get_describer
from service_harness import Harness

from service.can import load_database
from service.can.address_claim import ADDRESS_CLAIM_PGN, SELF_CONFIG_RANGE
from service.can.j1939 import pgn_of
from service.drivelog import DriveLogReader
from service.onboard.status import ServiceState

DB = load_database()
NULL = 0xFE


def _claim(sa: int, name: int) -> tuple[int, bytes]:
    return 0x18EEFF00 | sa, name.to_bytes(8, "little")


def _ours(msgs: list[can.Message], name: int) -> list[can.Message]:
    """The service's frames among ``msgs`` (the listener hears the attacker too)."""
    theirs = name.to_bytes(8, "little")
    return [
        m for m in msgs if pgn_of(m.arbitration_id) != ADDRESS_CLAIM_PGN or bytes(m.data) == theirs
    ]


def _our_claims(msgs: list[can.Message]) -> list[int]:
    """Source addresses of the address claims among ``msgs`` (0xFE: cannot claim)."""
    return [m.arbitration_id & 0xFF for m in msgs if pgn_of(m.arbitration_id) == ADDRESS_CLAIM_PGN]


def _contend(h: Harness, t: float, lower: int) -> list[can.Message]:
    """An attacker that answers each of the service's claims at once with a NAME below
    ``lower`` (one per address); returns what the service sent meanwhile."""
    out: list[can.Message] = []
    while got := _ours(h.received(), h.service.claimer.name):
        out += got
        for sa in _our_claims(got):
            if sa != NULL:
                h.send(t, *_claim(sa, lower - sa))
    return out


def test_a_claim_attack_gives_fault_then_retries_with_backoff_and_recovers(
    tmp_path: Path,
) -> None:
    h = Harness(record=tmp_path / "attack.mcap")
    ours = h.service.claimer.name
    lower = ours - 1  # the attacker's NAMEs: lower - sa, one per address
    h.advance(1.0)
    assert h.service.claimer.address == 0x2A and h.service.claimer.ready(h.now)
    h.received()
    # 122 claims with lower NAMEs: every self-configurable address, then 0x2A
    for sa in (*SELF_CONFIG_RANGE, 0x2A):
        h.send(1.0, *_claim(sa, lower - sa))
    sent = _ours(h.received(), ours)
    cannot = [m for m in sent if m.arbitration_id == 0x18EEFFFE]
    assert len(cannot) == 1
    d = get_describer()(bytes(cannot[0].data), cannot[0].arbitration_id)
    assert d["_sa"] == NULL and d["Identity Number"] == h.service.config.identity_number
    h.advance(1.5)
    assert h.service.state is ServiceState.FAULT
    summary = h.service.summary()
    assert (summary["state"], summary["claim"], summary["source_address"]) == (
        "FAULT",
        "cannot_claim",
        None,
    )
    # the attacker keeps contending: one attempt after 1, 2, 4, 8 s
    t_cannot, retries, t = 1.0, [], 1.5
    faulty = _ours(h.received(), ours)
    while t < 17.0:
        t = round(t + 0.005, 6)
        h.advance(t)
        faulty += (got := _contend(h, t, lower))
        claimed = _our_claims(got)
        if claimed:
            assert claimed[0] == 0x2A and claimed[-1] == NULL
            assert len(claimed) == 2 + len(SELF_CONFIG_RANGE)  # the whole range again
            retries.append(round(t - t_cannot, 2))
            t_cannot = t
    assert retries == [1.0, 2.0, 4.0, 8.0]
    assert h.service.state is ServiceState.FAULT
    # without an address only claims went out (J1939-81): no RolloverStatus, no DM1
    assert len(faulty) == 4 * 122 and {pgn_of(m.arbitration_id) for m in faulty} == {
        ADDRESS_CLAIM_PGN
    }
    # the attacker goes quiet: the attempt 16 s later holds, outputs from 0x2A again
    h.advance(t_cannot + 16.5)
    h.close()
    assert h.service.claimer.address == 0x2A and h.service.state is not ServiceState.FAULT
    assert h.service.summary()["claim_retries"] == 5
    status = [
        DB.dbc.get_message_by_name("RolloverStatus").decode(m.data, decode_choices=False)
        for m in h.sent[-200:]
        if pgn_of(m.arbitration_id) == DB.message("RolloverStatus").pgn
    ]
    assert status and status[-1]["ServiceState"] == int(ServiceState.DEGRADED)  # silent sensors
    with DriveLogReader(tmp_path / "attack.mcap") as r:
        states = [(m["state"], m["source_address"]) for _, _, m in r.messages(["/status"])]
    assert ("Fault", None) in states and states[-1] == ("Degraded", 0x2A)
