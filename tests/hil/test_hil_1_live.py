"""The simulator and the service as separate processes over real SocketCAN (vcan0)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from hil_support import (
    IFACE,
    IN_GUEST,
    SLOW,
    SPEEDUP,
    Spawner,
    cantools_cli_decode,
    decode,
    from_service,
)
from rig import WARNING_PGN, clean_run, health, start_rig, summary_json

from service.drivelog import DriveLogReader

EXEC = "exec" if not IN_GUEST else None
"""How the two processes start: exec'd natively; in the guest the default (forked from
the warm test process): an exec'd process there takes about 50 s to start, and an
exec'd service loads its numba kernels only at its first cycle (measured: a 10 s stall,
a second of the drive at 0.1x, and then no warning at all); the guest's speed:
docs/deployment.md."""
SCENARIO = os.environ.get("ROLLOVER_HIL_SCENARIO", "j-turn" if SPEEDUP < 0.5 else "ramp-turn")
"""The drive to rollover: ramp-turn (a_y rising until lift-off at 29 s, Warning ~9 s ahead;
45 s) at real time; the j-turn (Critical 0.3 s before its lift-off at 2.6 s, rollover at
3.4 s) where the drive is slowed down (the guest: 34 s of wall time at 0.1)."""
LEVELS = (1, 2, 3) if SCENARIO == "ramp-turn" else (2, 3)
"""The levels the drive reaches, in order: the ramp turn climbs Caution, Warning,
Critical; the j-turn's step steer goes from none to Warning to Critical within 20 ms
(offline too: Warning at 2.225 s, Critical at 2.245 s), no Caution."""


def test_service_warns_before_liftoff_sim_and_service_as_two_processes(
    spawn: Spawner, tmp_path: Path
) -> None:
    """``rollover sim --live`` and ``rollover run --record`` (natively both the console
    script, exec'd; in the guest forked from the warm test process, see EXEC) on vcan0:
    the service's RolloverWarning frames, captured by ``candump -L`` and decoded by the
    ``cantools decode`` CLI, climb to Critical before the lift-off, and the simulator's
    own JSON summary has the lead time."""
    rig = start_rig(spawn, tmp_path, mode=EXEC)
    sim_mcap = tmp_path / "sim.mcap"
    sim = spawn.rollover(
        "sim",
        [
            "sim", "--live", "--interface", "socketcan", "--channel", IFACE,
            "--scenario", SCENARIO, "--speedup", str(SPEEDUP), "--out", str(sim_mcap), "--json",
        ],
        mode=EXEC,
    )  # fmt: skip
    drive_s = 50.0 if SCENARIO == "ramp-turn" else 8.0  # the j-turn stops at its rollover
    assert sim.wait(60.0 + 6.0 * SLOW + drive_s / SPEEDUP) == 0, sim.describe()
    assert rig.stop_service() == 0, rig.service.describe()
    rig.stop_dump()

    s = summary_json(sim)
    assert s["rolled_over"] and s["t_liftoff"] is not None, s
    assert s["frames_tx"] > 1000 and s["tx_errors"] == 0, s
    assert s["rx_e2e_errors"] == 0, s
    lead = s["lead_time_by_level"]
    assert lead["Critical"] is not None and lead["Critical"] > 0.0, s
    assert lead["Warning"] is not None and lead["Warning"] >= lead["Critical"], s
    assert s["lead_time_s"] == lead["Critical"]

    svc = summary_json(rig.service)
    print(health(svc))
    print(f"simulator: max lateness {s['max_lateness_ms']:.1f} ms, late frames {s['late_frames']}")
    crit_s, warn_s = lead["Critical"], lead["Warning"]
    print(f"lead before the lift-off: Critical {crit_s:.3f} s, Warning {warn_s:.3f} s")
    clean_run(rig.frames())
    assert svc["e2e_errors"] == 0 and svc["cycles"] > 100 * s["played_s"] * 0.9, svc
    assert {w["level"] for w in svc["warnings"]} >= set(LEVELS), svc["warnings"]

    # candump's own log, decoded by the cantools CLI as a user would
    rows = cantools_cli_decode(rig.dump_log, timeout_s=60.0 + 2.0 * SLOW)
    levels = [int(v["WarningLevel"]) for ident, v in rows if ident == 0x08FF202A]
    assert levels, "no RolloverWarning decoded from the candump log"
    seen = [lv for k, lv in enumerate(levels) if k == 0 or lv != levels[k - 1]]
    assert seen[0] == 0, seen
    assert set(seen) >= set(LEVELS), seen
    firsts = [seen.index(lv) for lv in LEVELS]
    assert firsts == sorted(firsts), f"levels not reached in order: {seen}"
    # the library decode agrees with the CLI on every warning frame
    lib = [int(v["WarningLevel"]) for _, v in decode(rig.frames(), "RolloverWarning")]
    assert lib == levels

    # the first Critical frame on the bus came before the truth's lift-off: candump's
    # wall clock is mapped to sim time through the simulator's own /can/rx records
    with DriveLogReader(sim_mcap) as r:
        assert r.finished
        offs = [m["timestamp"] - t_ns * 1e-9 / SPEEDUP for _, t_ns, m in r.messages(["/can/rx"])]
    assert offs, "the simulator received none of the service's frames"
    wall0 = sorted(offs)[len(offs) // 2]
    crit = [
        f.t for f, (_, v) in zip(
            from_service(rig.frames(), WARNING_PGN), decode(rig.frames(), "RolloverWarning"),
            strict=True,
        ) if v["WarningLevel"] == 3
    ]  # fmt: skip
    assert crit, "no Critical frame on the bus"
    t_crit = (crit[0] - wall0) * SPEEDUP
    assert math.isfinite(t_crit) and t_crit < s["t_liftoff"], (t_crit, s["t_liftoff"])

    # the service's drive log is complete and its warnings match the bus
    assert rig.record is not None
    with DriveLogReader(rig.record) as r:
        assert r.finished
        logged = [m["level"] for _, _, m in r.messages(["/warning"])]
    assert logged[: len(seen) - 1] == seen[1:] or set(logged) >= set(LEVELS), (logged, seen)
