"""Live equals offline: a ``rollover sim --candump`` log, replayed by can-utils'
``canplayer`` into the service over vcan0, gives the service's recorded estimates and
warnings that the offline chain computes on the service's own recorded frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hil_support import SERVICE_SA, Spawner, read_candump
from rig import clean_run, health, play, play_for, start_rig, summary_json

from service.chain.replay import is_management, replay_results
from service.drivelog import DriveLogReader
from service.drivelog.topics import record_to_frame
from service.onboard.runtime import ServiceConfig
from service.vehicle.params import load_vehicle


def test_canplayer_replay_equals_the_offline_chain(
    spawn: Spawner, tmp_path: Path, offline_logs: dict[str, Path]
) -> None:
    log = offline_logs["j-turn"]
    rig = start_rig(spawn, tmp_path)
    player = play(spawn, log)
    assert player.wait(30.0 + 2.0 * play_for(log)) == 0, player.describe()
    rig.stop_dump()
    assert rig.stop_service() == 0, rig.service.describe()
    svc = summary_json(rig.service)
    print(health(svc))
    clean_run(rig.frames())
    assert svc["e2e_errors"] == 0 and svc["dropped"] == 0, svc

    assert rig.record is not None
    with DriveLogReader(rig.record) as r:
        assert r.finished
        live = [m for _, _, m in r.messages(["/estimate"])]
        warnings = [m for _, _, m in r.messages(["/warning"])]
        rx = [record_to_frame(m) for _, _, m in r.messages(["/can/rx"])]

    # the bus carried the log bit-exact: the service received every sensor frame in order
    sent = [(f.can_id, f.data) for f in read_candump(log)]
    got = [
        (f.arbitration_id, bytes(f.data))
        for f in rx
        if not is_management(f.arbitration_id, f.is_extended)
        and f.arbitration_id & 0xFF != SERVICE_SA
    ]
    assert got == sent, f"{len(got)} frames received of {len(sent)} sent"

    frames = [(f.timestamp_s, f.arbitration_id, f.data, f.is_extended) for f in rx]
    offline = list(replay_results(frames, load_vehicle(), deadline_s=ServiceConfig().deadline_s))
    assert len(live) == len(offline) > 300
    for a, b in zip(live, offline, strict=True):
        assert a["valid"] == b.estimate.valid
        assert a["t"] == b.estimate.t
        for key, value in (
            ("fn", b.estimate.fn),
            ("qd", b.estimate.qd),
            ("ltr_axles", b.estimate.ltr_axles),
        ):
            got_v = np.array([math.nan if v is None else v for v in a[key]])
            np.testing.assert_allclose(got_v, value, rtol=0, atol=1e-9)

    changes = [(b.warning.t, int(b.warning.level)) for b in offline if b.warning.changed]
    # after the drive's last frame the live service's silence (no cycle for silence_s)
    # withdraws the warning: a time-driven event the frame-driven replay cannot have
    t_end = max(f.timestamp_s for f in rx if f.arbitration_id & 0xFF != SERVICE_SA)
    live_w = [(w["t"], w["level"]) for w in warnings]
    during = [(t, lv) for t, lv in live_w if t <= t_end + ServiceConfig().deadline_s]
    assert during == changes
    assert [lv for _, lv in live_w[len(during) :]] in ([], [0]), live_w[len(during) :]
    assert max(lv for _, lv in changes) == 3, changes  # the j-turn rolls over: Critical
