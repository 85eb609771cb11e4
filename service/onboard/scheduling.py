"""The CPU scheduling of the 10 ms loop: what it runs under, and the policies
``rollover bench`` compares under a CPU-bound load on every core (a gateway also runs
telematics and logging).

The unit runs the service at ``Nice=-10`` (:data:`UNIT_NICE`): the kernel's fair
scheduler then gives its threads about nine times the share of a normal task, so a
busy neighbour delays the loop by a fraction of a slice instead of whole slices, and
no thread of the process can starve the others. SCHED_FIFO, the usual real-time
answer, is measured and not used: the interpreter's lock has no priority
inheritance, so a real-time loop waits for the lock held by one of its own normal
threads (the drive log's writer) or the bus's, while normal tasks preempt that
thread — priority inversion, seconds of latency under load.
"""

from __future__ import annotations

import os

UNIT_NICE = -10
"""The unit's ``Nice=`` (deploy/rollover.service) [-]."""
FIFO_PRIORITY = 20
"""The SCHED_FIFO priority the bench measures [-]: above normal tasks, below the kernel's
interrupt threads (50)."""
POLICIES = ("normal", "nice", "fifo")
"""What :func:`apply` can set: the default policy, :data:`UNIT_NICE`, SCHED_FIFO."""
_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


def policy_name() -> str:
    """The calling thread's policy and priority: ``"SCHED_FIFO 20"``, or
    ``"SCHED_OTHER nice -10"`` for the normal policies."""
    policy = os.sched_getscheduler(0)
    name = _NAMES.get(policy, f"policy {policy}")
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        return f"{name} {os.sched_getparam(0).sched_priority}"
    return f"{name} nice {os.getpriority(os.PRIO_PROCESS, 0)}"


def apply(policy: str) -> str | None:
    """Put the calling thread, and the threads it starts afterwards (they inherit it, as
    every thread of the unit's process gets the unit's setting), under ``policy`` (one
    of :data:`POLICIES`; "normal" undoes the others); None when done, else why not
    (raising the priority needs CAP_SYS_NICE or an RLIMIT_NICE / RLIMIT_RTPRIO)."""
    if policy not in POLICIES:
        raise ValueError(f"unknown scheduling policy {policy!r} (known: {POLICIES})")
    try:
        if policy == "fifo":
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, 0, UNIT_NICE if policy == "nice" else 0)
    except OSError as exc:
        return f"{policy} refused: {exc.strerror}"
    return None
