"""The service's side of its J1939 address claim: whether the claim went out, when to
try again, and after which bus rebuild.

:class:`~service.can.address_claim.AddressClaimer` runs the claim itself (the 250 ms
wait, contests, "cannot claim" and its backoff); :class:`ClaimRetry` only remembers
what :class:`~service.onboard.runtime.RolloverService` needs to send it again: a claim
that never went out (the bus refused it) is retried every :data:`CLAIM_RETRY_S`, and
every bus rebuild claims again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

__all__ = ["CLAIM_RETRY_S", "ClaimRetry"]

CLAIM_RETRY_S = 1.0
"""How often an address claim that could not be sent is tried again [s]."""


@dataclass(slots=True, eq=False)
class ClaimRetry:
    """When to send the address claim again; times [s] on the monotonic clock."""

    sent: bool = False
    """The latest claim went out (the bus took its frame): outputs may follow once
    the claimer is ready."""
    retry_mono: float = 0.0
    """When a claim that did not go out is tried again [s]."""
    rebuilds_seen: int = 0
    """The bus's rebuild count at the latest claim [-]."""
    ready_logged: bool = False
    """The claimed address has been logged (once, the first time it is claimed)."""

    def due(self, rebuilds: int) -> bool:
        """Claim (again): the bus was rebuilt since (``rebuilds``: its count now), or
        the latest claim did not go out and its retry time has come."""
        return rebuilds != self.rebuilds_seen or (
            not self.sent and time.monotonic() >= self.retry_mono
        )

    def tried(self, sent: bool, rebuilds: int) -> None:
        """A claim was tried now on the bus with ``rebuilds`` rebuilds; ``sent``: it went out."""
        self.sent = sent
        self.retry_mono = time.monotonic() + CLAIM_RETRY_S
        self.rebuilds_seen = rebuilds
