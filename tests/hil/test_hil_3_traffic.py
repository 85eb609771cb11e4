"""Bad traffic on vcan0: can-utils' ``cansend`` frames with a bad CRC, a repeated
counter, a wrong DLC and not-available values, and ``cangen`` foreign traffic at a
high rate, into a running service fed by ``canplayer``."""

from __future__ import annotations

import time
from pathlib import Path

from hil_support import IFACE, SLOW, Spawner, decode, wait_for
from rig import (
    cansend,
    dm1_dtcs,
    drive_s,
    health,
    play,
    play_for,
    sensor_end,
    start_rig,
    summary_json,
)

from service.can.faults import Fault

LEVELS_TRACTOR = 0x0CFF102F
LEVELS_TRAILER = 0x0CFF112F
BODY = 0x0CFF122F
VDC2 = 0x18F0090B


def _state(rig_frames: list, state: int) -> bool:
    return any(v["ServiceState"] == state for _, v in decode(rig_frames, "RolloverStatus")[-5:])


def test_bad_frames_are_counted_raise_and_clear_dm1_and_the_cycle_goes_on(
    spawn: Spawner, tmp_path: Path, offline_logs: dict[str, Path]
) -> None:
    log = offline_logs["lane-change"]
    rig = start_rig(spawn, tmp_path, record=False)
    player = play(spawn, log)
    wait_for("Running", lambda: _state(rig.frames(), 2), 5.0 + play_for(log) / 3, [player])

    def latest(frame_id: int) -> bytes:
        return [f for f in rig.frames() if f.can_id == frame_id][-1].data

    flood = spawn.tool(
        "cangen",
        ["cangen", IFACE, "-e", "-I", "i", "-L", "8", "-D", "r", "-g", "0.5", "-n", "4000"],
    )
    t_bad = time.time()
    good = latest(LEVELS_TRACTOR)
    for k in range(12):  # bad CRC (byte 0), a burst: the E2E window goes invalid
        cansend(LEVELS_TRACTOR, bytes([good[0] ^ (0x5A + k)]) + good[1:])
    trailer = latest(LEVELS_TRAILER)
    for _ in range(3):  # the sender's last frame again: a repeated counter
        cansend(LEVELS_TRAILER, trailer)
    for _ in range(3):  # wrong DLC
        cansend(BODY, latest(BODY)[:3])
    vdc2 = latest(VDC2)
    for _ in range(3):  # LateralAcceleration (40|16) not available: 0xFFFF
        cansend(VDC2, vdc2[:5] + b"\xff\xff" + vdc2[7:])
    assert flood.wait(30.0 + SLOW) == 0, flood.describe()
    assert player.wait(30.0 + 2.0 * play_for(log)) == 0, player.describe()
    rig.stop_dump()
    assert rig.stop_service() == 0, rig.service.describe()

    svc = summary_json(rig.service)
    print(health(svc))
    assert svc["e2e_errors"] >= 12 + 3, svc  # the CRCs and the repeated counters
    assert svc["dropped"] >= 12 + 3 + 3, svc  # ... and the wrong DLCs
    assert svc["unknown_frames"] == 0, svc  # the kernel filters kept cangen's 4000 out
    assert svc["cycles"] >= 0.9 * 100 * drive_s(log), svc  # every 10 ms (sensor) cycle
    # when the drive ends its inputs go stale: Degraded then is right; never a Fault
    assert svc["state"] in ("RUNNING", "CONVERGING", "DEGRADED"), svc

    frames = rig.frames()
    assert sum(1 for f in frames if f.can_id < 0x10000) >= 3900, "cangen's flood missing"
    end = sensor_end(frames)  # the drive's last sensor frame: what follows is its end
    dm1 = [(t, spns) for t, spns in dm1_dtcs(frames) if t <= end]
    raised = [t for t, spns in dm1 if Fault.E2E_FAILURE.spn in spns]
    assert raised and raised[0] >= t_bad - 1.0, dm1[-10:]
    after = [spns for t, spns in dm1 if t > raised[-1]]
    assert after and after[-1] == set(), f"DM1 not cleared during the drive: {dm1[-5:]}"
    status = [v for t, v in decode(frames, "RolloverStatus") if t <= end]
    assert status[-1]["ServiceState"] == 2 and status[-1]["E2eErrors"] >= 15, status[-1]
    assert any(v["ServiceState"] == 3 for v in status), "never Degraded during the bad frames"
