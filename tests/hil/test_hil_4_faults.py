"""Faults: the interface goes down and up; the service is killed while recording."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

from hil_support import IFACE, SERVICE_SA, SLOW, SPEEDUP, Spawner, decode, read_candump, wait_for
from rig import health, play, play_for, start_rig, summary_json

from service.drivelog import DriveLogReader
from service.drivelog.topics import record_to_frame


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", *args], check=True, timeout=20)


def test_link_down_degrades_rebuilds_the_bus_and_warning_resumes(
    spawn: Spawner, tmp_path: Path, offline_logs: dict[str, Path]
) -> None:
    rig = start_rig(spawn, tmp_path, record=False)
    first = play(spawn, offline_logs["lane-change"], "canplayer-before")
    assert first.wait(30.0 + 2.0 * play_for(offline_logs["lane-change"])) == 0, first.describe()
    t_down = time.time()
    _ip(IFACE, "down")
    try:
        time.sleep(2.0)
    finally:
        _ip(IFACE, "up")
    t_up = time.time()
    # the second drive only once the service has its bus back (however long the rebuild
    # takes on a busy host): frames sent before that are lost, not the point here
    wait_for(
        "the service rebuilds its bus",
        lambda: "CAN bus rebuilt" in rig.service.stderr,
        30.0 * SLOW,
        [rig.service],
    )
    second = play(spawn, offline_logs["j-turn"], "canplayer-after")
    assert second.wait(30.0 + 2.0 * play_for(offline_logs["j-turn"])) == 0, second.describe()
    time.sleep(1.0)
    rig.stop_dump()
    assert rig.service.poll() is None, f"the service died\n{rig.service.describe()}"
    assert rig.stop_service() == 0, rig.service.describe()
    svc = summary_json(rig.service)
    print(health(svc))
    assert svc["bus_rebuilds"] >= 1, svc

    status = decode(rig.frames(), "RolloverStatus")
    before = [v["ServiceState"] for t, v in status if t < t_down]
    after = [(t, v["ServiceState"]) for t, v in status if t > t_up]
    assert 2 in before, "not Running before the link went down"
    assert any(s == 3 for _, s in after), f"no Degraded after the link came back: {after[:20]}"
    warn = [v["WarningLevel"] for t, v in decode(rig.frames(), "RolloverWarning") if t > t_up]
    assert 3 in warn, "no Critical warning after the bus came back"
    assert {w["level"] for w in svc["warnings"]} >= {3}, svc["warnings"]


def _last_rx_s(path: Path) -> tuple[bool, float, int]:
    """(finished, wall time of the last frame in ``/can/rx`` [s], frames): the recorded
    stamps are on the sensors' timebase (wall × SPEEDUP)."""
    with DriveLogReader(path) as r:
        ts = [record_to_frame(m).timestamp_s for _, _, m in r.messages(["/can/rx"])]
        return r.finished, max(ts) / SPEEDUP, len(ts)


def _last_sensor_frame_before(dump_log: Path, t: float) -> float:
    """candump's time of the last sensor frame on the bus before wall time ``t`` [s]."""
    return max(f.t for f in read_candump(dump_log) if f.t < t and f.can_id & 0xFF != SERVICE_SA)


def test_sigkill_while_recording_loses_at_most_the_last_second_sigterm_loses_nothing(
    spawn: Spawner, tmp_path: Path, offline_logs: dict[str, Path]
) -> None:
    """At SPEEDUP the drive log's writer still flushes once a wall second, so "the last
    second" is wall time: the last recorded frame's stamp / SPEEDUP against the kill."""
    log = offline_logs["lane-change"]
    recorded_s = min(4.0, 0.6 * play_for(log))  # wall time recorded before the signal
    runs = {}
    for sig in (signal.SIGKILL, signal.SIGTERM):
        work = tmp_path / sig.name
        work.mkdir()
        rig = start_rig(spawn, work)
        player = play(spawn, log, f"canplayer-{sig.name}")

        def recorded(r=rig) -> bool:
            sensor = [f.t for f in read_candump(r.dump_log) if f.can_id & 0xFF != SERVICE_SA]
            return len(sensor) > 10 and sensor[-1] - sensor[0] >= recorded_s

        wait_for(
            f"{recorded_s:.1f} s of frames recorded",
            recorded,
            30.0 + play_for(log) * 2,
            [player, rig.service],
        )
        time.sleep(0.5)
        t_stop = time.time()
        rc = rig.stop_service(sig)
        player.kill()
        rig.stop_dump()
        assert player.returncode == -signal.SIGKILL, "the drive ended before the signal"
        assert rig.record is not None
        runs[sig] = (
            rc,
            t_stop,
            *_last_rx_s(rig.record),
            _last_sensor_frame_before(rig.dump_log, t_stop),
        )
    rc, t_kill, finished, last, n, _ = runs[signal.SIGKILL]
    print(f"SIGKILL: last recorded frame {t_kill - last:.2f} s (wall) before the kill, {n} frames")
    assert rc == -signal.SIGKILL and not finished and n > 0
    assert last >= t_kill - 1.0 - 0.1 * SLOW / 30, f"lost {t_kill - last:.2f} s on SIGKILL"
    rc, t_term, finished, last, n, on_bus = runs[signal.SIGTERM]
    print(
        f"SIGTERM: last recorded frame {t_term - last:.3f} s before the signal, "
        f"last on the bus {t_term - on_bus:.3f} s"
    )
    assert rc == 0 and finished, runs
    # complete: every frame on the bus up to 0.1 s before the signal is in the log
    assert last >= min(t_term - 0.1, on_bus) - 0.005, f"lost {t_term - last:.2f} s on SIGTERM"
