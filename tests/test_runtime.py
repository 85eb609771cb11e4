"""The live service on python-can's virtual bus: real frames, the service's own loop.

Most tests turn the loop from the test (tests/service_harness.py) with the frames'
clock, so that nothing depends on how busy the machine is; the signal and rebuild
tests use real time with generous bounds.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from service_harness import Harness, scenario_frames
from test_dm1 import decode, dtcs_of

from service.can import load_database
from service.can.database import default_dbc_path
from service.can.dm1 import TP_CM_PGN, TP_DT_PGN
from service.can.faults import Fault
from service.can.j1939 import pgn_of
from service.chain.replay import Replay, is_management, replay_results
from service.drivelog import DriveLogReader
from service.drivelog.topics import record_to_frame
from service.onboard.busio import BusLink
from service.onboard.notify import SystemdNotifier
from service.onboard.runtime import RolloverService, ServiceConfig, open_link
from service.onboard.status import ServiceState
from service.onboard.warmup import warm_up
from service.vehicle.params import load_vehicle

DBC = cantools.database.load_file(str(default_dbc_path()))
DB = load_database()


def _id_of(name: str, sa: int = 0x2A) -> int:
    return DB.message(name).arbitration_id(sa)


def _decoded(msgs: list[can.Message], name: str) -> list[dict]:
    pgn = DB.message(name).pgn
    out = []
    for m in msgs:
        if (m.arbitration_id >> 8) & 0x3FFFF == pgn:
            out.append(DBC.decode_message(name, m.data, decode_choices=False))
    return out


@pytest.fixture(scope="module")
def ramp_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The ramp turn to lift-off through the service, recorded; the truth's lift-off time."""
    from sim.offline import write_drive
    from sim.scenarios import get_scenario

    tmp = tmp_path_factory.mktemp("ramp")
    summary = write_drive(
        get_scenario("ramp-turn").build(0, None), load_vehicle(), None, candump=tmp / "r.log"
    )
    lift = [e["t"] for e in summary.events if "lift" in e["kind"]]
    frames = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(tmp / "r.log")]
    h = Harness(record=tmp / "service.mcap")
    h.play(frames)
    h.advance(frames[-1][0] + 0.2)
    sent = h.received()
    h.close()
    return {"h": h, "sent": sent, "t_liftoff": min(lift), "log": tmp / "service.mcap"}


def test_ramp_turn_warns_caution_warning_critical_before_liftoff(ramp_run: dict) -> None:
    warnings = ramp_run["h"].service.stats.warnings
    first = {lv: next(w["t"] for w in warnings if w["level"] == lv) for lv in (1, 2, 3)}
    assert first[1] < first[2] < first[3] < ramp_run["t_liftoff"]
    assert max(w["level"] for w in warnings if w["t"] < first[2]) == 1
    assert max(w["level"] for w in warnings if w["t"] < first[3]) == 2
    # the bus says the same: WarningLevel of the RolloverWarning frames, in order
    on_bus = [d["WarningLevel"] for d in _decoded(ramp_run["sent"], "RolloverWarning")]
    firsts = [on_bus.index(lv) for lv in (1, 2, 3)]
    assert on_bus[0] == 0 and firsts == sorted(firsts)


def test_output_frames_decode_to_the_estimates(ramp_run: dict) -> None:
    """Every output frame decodes with cantools; its values are those of the cycle's
    /estimate (frames and estimates share the cycle's time in the recording)."""
    with DriveLogReader(ramp_run["log"]) as r:
        records = list(r.messages(["/estimate", "/can/tx"]))
    pairs = []  # each cycle's frames are recorded just before its /estimate
    pending: list = []
    for topic, _, m in records:
        if topic == "/can/tx":
            pending.append(record_to_frame(m))
        else:
            pairs.extend((f, m) for f in pending)
            pending = []
    checked = 0
    for f, est in pairs:
        layout = DB.match(f.arbitration_id)
        if is_management(f.arbitration_id, f.is_extended) or pgn_of(f.arbitration_id) in (
            TP_CM_PGN,
            TP_DT_PGN,
        ):
            continue  # the address claim and DM1's transport: not in the DBC
        assert layout is not None, hex(f.arbitration_id)
        values = DBC.decode_message(layout.name, f.data, decode_choices=False)
        if not est["valid"]:
            continue
        if layout.name == "AxleLoadTransfer":
            for k, sig in enumerate(("LtrSteer", "LtrDrive", "LtrTrailer")):
                assert values[sig] == pytest.approx(est["ltr_axles"][k], abs=0.0006)
            checked += 1
        elif layout.name == "WheelLoadsTractor":
            names = (
                "WheelLoadFrontLeft",
                "WheelLoadFrontRight",
                "WheelLoadRearLeft",
                "WheelLoadRearRight",
            )
            for k, sig in enumerate(names):
                assert values[sig] == pytest.approx(est["fn"][k] / 1e3, abs=0.006)
            checked += 1
        elif layout.name == "RolloverWarning":
            assert values["EstimateValid"] == 1
            assert values["LtrVehicle"] == pytest.approx(est["ltr_vehicle"], abs=0.0006)
            checked += 1
    assert checked > 1000


def test_live_equals_offline_on_the_recorded_frames(ramp_run: dict) -> None:
    """The service's /estimate equals the offline chain on its own /can/rx, to 1e-9."""
    with DriveLogReader(ramp_run["log"]) as r:
        live = [m for _, _, m in r.messages(["/estimate"])]
        rx = [record_to_frame(m) for _, _, m in r.messages(["/can/rx"])]
    frames = [(f.timestamp_s, f.arbitration_id, f.data, f.is_extended) for f in rx]
    offline = list(replay_results(frames, load_vehicle(), deadline_s=ServiceConfig().deadline_s))
    assert len(offline) == len(live)
    for a, b in zip(live, offline, strict=True):
        assert a["valid"] == b.estimate.valid
        for key, value in (
            ("fn", b.estimate.fn),
            ("qd", b.estimate.qd),
            ("ltr_axles", b.estimate.ltr_axles),
        ):
            got = np.array([math.nan if v is None else v for v in a[key]])
            np.testing.assert_allclose(got, value, rtol=0, atol=1e-9)


def _straight(seconds: float = 4.0) -> list[tuple[float, int, bytes]]:
    return scenario_frames("lane-change", seconds)


def test_an_input_that_stops_degrades_with_its_dtc_and_recovers() -> None:
    frames = _straight(6.0)
    body = DB.message("BodyMotion").pgn
    h = Harness()
    h.play([f for f in frames if f[0] < 3.0])
    assert h.service.state is ServiceState.RUNNING
    h.received()
    gap = [f for f in frames if 3.0 <= f[0] < 4.0 and (f[1] >> 8) & 0x3FFFF != body]
    h.play([f for f in gap if f[0] < 3.0 + 0.045])  # last BodyMotion at ~2.99 s
    assert h.service.state is ServiceState.DEGRADED  # stale after 3 missed cycles
    assert Fault.BODY_MOTION_TIMEOUT in h.service.faults.active_faults
    h.play([f for f in gap if f[0] >= 3.045])
    during = h.received()
    dm1 = _decoded(during, "DM1")
    spns = {(d["SpnHigh"] << 16) | d["SpnLow"] for d in dm1}
    assert Fault.BODY_MOTION_TIMEOUT.spn in spns
    # the independent J1939 decoder reads the same DTC from the service's DM1
    described = decode([(m.arbitration_id, bytes(m.data)) for m in during if m.dlc == 8])
    assert any(
        (Fault.BODY_MOTION_TIMEOUT.spn, Fault.BODY_MOTION_TIMEOUT.fmi) == dtc[:2]
        for d in described
        for dtc in dtcs_of(d)
    )
    status = _decoded(h.sent, "RolloverStatus")[-1]
    assert status["InputsFresh"] == 0b11011  # bit 2: BodyMotion (CAN.md table order)
    assert status["ServiceState"] == int(ServiceState.DEGRADED)
    h.play([f for f in frames if f[0] >= 4.0])
    assert h.service.state is ServiceState.RUNNING
    assert not h.service.faults.active_faults
    # sent at once when the DTC cleared, then every second
    after = decode([(m.arbitration_id, bytes(m.data)) for m in h.received() if m.dlc == 8])
    assert after and dtcs_of(after[-1]) == []
    h.close()


def _bad_frames(t: float) -> list[can.Message]:
    sa = 0x2F
    good = DB.message("SuspensionLevelTractor").arbitration_id(sa)
    return [
        can.Message(timestamp=t, arbitration_id=good, data=bytes(7), is_extended_id=True),
        can.Message(timestamp=t, arbitration_id=good, data=bytes(8), is_extended_id=True),  # CRC
        can.Message(timestamp=t, arbitration_id=0x18FEEE00, data=bytes(8), is_extended_id=True),
        can.Message(timestamp=t, arbitration_id=0x123, data=bytes(8), is_extended_id=False),
        can.Message(timestamp=t, arbitration_id=good, is_error_frame=True, is_extended_id=True),
    ]


def test_bad_frames_are_counted_and_change_nothing() -> None:
    frames = _straight(4.0)
    h = Harness()
    h.play([f for f in frames if f[0] < 2.0])
    for msg in _bad_frames(2.0):
        h.sender.send(msg)
    h.drain()
    # a repeated frame (frozen counter) of the level message
    level_id = DB.message("SuspensionLevelTractor").pgn
    last = [f for f in frames if f[0] < 2.0 and (f[1] >> 8) & 0x3FFFF == level_id][-1]
    h.send(2.0, last[1], last[2])
    h.play([f for f in frames if f[0] >= 2.0])
    stats = h.service.parser.stats
    assert stats.wrong_dlc >= 1 and stats.crc_errors >= 1 and stats.counter_errors >= 1
    assert stats.unknown_id == 0  # foreign and 11-bit frames stop at the receive filters
    assert h.service.state is ServiceState.RUNNING
    h.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(st.integers(0, 0x1FFFFFFF), st.binary(min_size=0, max_size=8), st.booleans()),
        max_size=40,
    )
)
def test_random_frames_never_crash_the_service(frames: list[tuple[int, bytes, bool]]) -> None:
    h = _FUZZ
    for can_id, data, ext in frames:
        if not ext:
            can_id &= 0x7FF
        h.now += 0.001
        h.send(h.now, can_id, data, is_extended=ext)
    assert h.service.state in ServiceState


_FUZZ = None


def setup_module() -> None:
    global _FUZZ
    _FUZZ = Harness()


def teardown_module() -> None:
    if _FUZZ is not None:
        _FUZZ.close()


class _FlakyBus(VirtualBus):
    """A virtual bus that fails once, like a SocketCAN socket whose link went down."""

    fail_next = False

    def _recv_internal(self, timeout: float | None):  # type: ignore[no-untyped-def]
        if _FlakyBus.fail_next:
            _FlakyBus.fail_next = False
            raise can.CanOperationError("Network is down [Error Code 100]")
        return super()._recv_internal(timeout)


def test_a_bus_that_raises_is_rebuilt() -> None:
    opened = []

    def open_bus() -> can.BusABC:
        bus = _FlakyBus(channel="flaky")
        opened.append(bus)
        return bus

    link = BusLink(open_bus)
    service = RolloverService(link, load_vehicle())
    service.start()
    _FlakyBus.fail_next = True
    deadline = time.monotonic() + 10.0
    while link.rebuilds == 0 and time.monotonic() < deadline:
        service.poll(0.01)
    assert link.rebuilds == 1 and link.up and len(opened) == 2
    assert link.failures == 1
    link.close()


def test_notify_ready_then_watchdog_on_a_drive(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(5.0)
    frames = _straight(2.5)
    h = Harness(notifier=SystemdNotifier(str(path)), config=ServiceConfig(watchdog_s=0.0))
    h.play(frames)
    got = []
    sock.settimeout(0.5)
    try:
        while True:
            got.append(sock.recv(4096).decode())
    except TimeoutError:
        pass
    sock.close()
    h.close()
    assert got and got[0].startswith("READY=1")
    assert any(m == "WATCHDOG=1" for m in got[1:])


def test_sigterm_stops_the_service_and_finishes_its_log(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "run",
            "--interface",
            "virtual",
            "--channel",
            "sigterm",
            "--record",
            str(out),
        ],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stderr is not None
    deadline = time.monotonic() + 120
    for line in proc.stderr:
        if "claimed" in line or time.monotonic() > deadline:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(timeout=15)
    finally:
        proc.kill()
    assert rc == 0
    with DriveLogReader(out) as r:
        assert r.finished
        topics = r.topics()
    assert topics.get("/status", 0) > 0 and topics.get("/can/tx", 0) > 0


def test_a_foxglove_client_receives_the_services_estimates() -> None:
    import asyncio
    import json
    import struct

    from websockets.asyncio.client import connect

    from service.onboard.foxglove_live import LEGACY_SUBPROTOCOL, SUBPROTOCOL, FoxgloveLive

    live = FoxgloveLive("127.0.0.1", 0)
    h = Harness(publisher=live)
    frames = _straight(3.0)

    async def main() -> dict:
        async with connect(
            f"ws://127.0.0.1:{live.port}",
            subprotocols=[SUBPROTOCOL, LEGACY_SUBPROTOCOL],  # type: ignore[list-item]
            open_timeout=10,
        ) as ws:
            while True:
                raw = await asyncio.wait_for(ws.recv(), 10)
                if isinstance(raw, str) and json.loads(raw).get("op") == "advertise":
                    channels = {c["topic"]: c["id"] for c in json.loads(raw)["channels"]}
                    break
            sub = {"id": 1, "channelId": channels["/estimate"]}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
            for k in range(0, len(frames), 50):
                h.play(frames[k : k + 50])  # the service's own loop publishes
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.05)
                except TimeoutError:
                    continue
                if isinstance(raw, bytes) and raw[:1] == b"\x01":
                    assert struct.unpack_from("<I", raw, 1)[0] == 1
                    return json.loads(raw[13:])
            raise AssertionError("no /estimate within the run")

    try:
        message = asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        h.close()
        live.close()
    assert set(message) >= {"t", "qd", "fn", "ltr_axles", "ltr_vehicle", "ttr", "valid"}
    assert len(message["fn"]) == 6


def test_a_drive_replayed_at_half_speed_gives_the_same_estimates() -> None:
    """--speedup: the same frames stretched to twice their spacing, with the service
    told 0.5 sensor seconds per wall second, give the real-time run's estimates and
    warnings (every deadline, timeout and hold runs on the sensors' timebase)."""
    frames = scenario_frames("j-turn", 4.0)
    runs = {}
    for x in (1.0, 0.5):
        h = Harness(config=ServiceConfig(speedup=x), t0=0.0)
        got: list = []
        step = h.service.pipeline.step  # every stepped cycle's result, in order

        def record(m, dt, step=step, got=got, **kw):  # type: ignore[no-untyped-def]
            got.append(step(m, dt, **kw))
            return got[-1]

        h.service.pipeline.step = record  # type: ignore[method-assign]
        h.play([(t / x, i, d) for t, i, d in frames])
        runs[x] = (got, list(h.service.stats.warnings))
        h.close()
    (a, wa), (b, wb) = runs[1.0], runs[0.5]
    assert len(a) == len(b) > 300
    assert [(round(w["t"], 6), w["level"]) for w in wa] == [
        (round(w["t"], 6), w["level"]) for w in wb
    ]
    assert 3 in [w["level"] for w in wa]
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_allclose(rb.estimate.fn, ra.estimate.fn, rtol=0, atol=1e-9)


def _pgn(can_id: int) -> int:
    return (can_id >> 8) & 0x3FFFF


def test_frames_that_waited_in_the_socket_still_close_their_own_cycles() -> None:
    """A 120 ms stall of the loop while Critical: the frames queued meanwhile are taken
    before any deadline is judged, so the cycles are the replay's (review finding)."""
    frames = scenario_frames("j-turn", 3.0)
    h = Harness()
    stall = [f for f in frames if 2.0 <= f[0] < 2.12]
    h.play([f for f in frames if f[0] < 2.0])
    for t, i, d in stall:  # queued, nobody reading
        h.sender.send(can.Message(timestamp=t, arbitration_id=i, data=d, is_extended_id=True))
    h.now = stall[-1][0] + 0.005  # the loop wakes up late
    h.drain()
    h.play([f for f in frames if f[0] >= 2.12])
    h.close()
    replay = Replay(load_vehicle(), deadline_s=ServiceConfig().deadline_s)
    offline = list(replay.cycles([(t, i, d, True) for t, i, d in frames]))
    assert h.service.stats.cycles == len(offline)
    assert dict(h.service.stats.closed_by) == dict(Counter(c.closed_by for c, _ in offline))
    assert [w["level"] for w in h.service.stats.warnings] == [
        r.warning.level for _, r in offline if r.warning.changed
    ]


def test_outputs_carry_on_after_the_wall_clock_is_set_back() -> None:
    frames = scenario_frames("lane-change", 4.0)
    h = Harness()
    h.play([f for f in frames if f[0] < 2.0])
    h.received()
    back = 3600.0  # the frames' stamps (the wall clock) jump back an hour
    later = [(t - back, i, d) for t, i, d in frames if t >= 2.0]
    h.now = later[0][0]  # the harness clock follows the frames down
    h.play(later)
    sent = _decoded(h.received(), "RolloverWarning")
    h.close()
    assert h.service.stats.clock_steps == 1
    assert len(sent) >= 90  # 2 s at 20 ms: the schedule restarted, not an hour away
    assert sent[-1]["EstimateValid"] == 1


def test_a_signal_not_available_for_three_cycles_invalidates_the_estimate() -> None:
    """LevelTrailerRight sent as all ones ("not available", CRC and counter good): held
    at its last value by the observer, so after 3 cycles the estimate is invalid on the
    bus and the implausible-input DTC is active (review finding)."""
    from service.can.e2e import p01_crc

    layout = DB.message("SuspensionLevelTrailer")
    frames = scenario_frames("lane-change", 4.0)
    out = []
    for t, i, d in frames:
        if _pgn(i) == layout.pgn and 2.0 <= t < 3.0:
            raw = int.from_bytes(d, "little") | (0x1FFF << 25)  # LevelTrailerRight 25|13
            b = bytearray(raw.to_bytes(8, "little"))
            b[0] = p01_crc(bytes(b), layout.e2e.data_id)
            d = bytes(b)
        out.append((t, i, d))
    h = Harness()
    h.play([f for f in out if f[0] < 2.1])
    warn = _decoded(h.received(), "RolloverWarning")
    assert warn[-1]["EstimateValid"] == 0
    assert Fault.IMPLAUSIBLE_INPUT in h.service.faults.active_faults
    h.play([f for f in out if f[0] >= 2.1])
    h.close()
    assert Fault.IMPLAUSIBLE_INPUT not in h.service.faults.active_faults


def test_frames_stamped_far_off_cost_nothing_and_every_output_keeps_its_schedule() -> None:
    """Issue 18 item 4: on a straight drive, one BodyMotion frame stamped +1e6 s, one
    +3600 s and one -1 s. Each costs one poll of the loop well under 50 ms of wall time
    (the +1e6 s one hung the service 406 s, the +3600 s one 0.64 s) and every output
    frame keeps its schedule, in the loop's frame time, within 50 ms; the two far ones
    are rejected and counted, the estimate stays valid."""
    frames = _straight(3.0)
    body_pgn = DB.message("BodyMotion").pgn
    body, body_id = b"", 0
    h = Harness()
    schedule: dict[int, list[float]] = {}
    glitches = {1.0: 3600.0, 1.5: 1e6, 2.0: -1.0}  # unfixed, the first fails in 0.6 s
    worst_poll_s = 0.0
    for t, can_id, data in frames:
        h.play([(t, can_id, data)])
        if _pgn(can_id) == body_pgn:
            body, body_id = data, can_id
        due = [g for g in glitches if t >= g]
        if due and body:
            jump = glitches.pop(due[0])
            h.sender.send(
                can.Message(
                    timestamp=t + jump, arbitration_id=body_id, data=body, is_extended_id=True
                )
            )
            t0 = time.perf_counter()
            h.drain()
            worst_poll_s = max(worst_poll_s, time.perf_counter() - t0)
            assert worst_poll_s < 0.05, f"a {jump:+g} s stamp held the loop {worst_poll_s:.3f} s"
        for msg in h.received():
            schedule.setdefault(_pgn(msg.arbitration_id), []).append(h.now)
    sent = _decoded(h.sent, "RolloverWarning")
    h.close()
    assert not glitches
    for pgn, times in schedule.items():
        if len(times) > 10:  # the periodic outputs (not the claim, not a DM1 burst)
            gaps = np.diff(times)
            period = float(np.median(gaps))
            assert gaps.max() <= period + 0.05, f"PGN {pgn:#x}: a gap of {gaps.max():.3f} s"
    assert h.service.parser.stats.bad_timestamp == 2
    assert h.service.stats.clock_steps == 0 and h.service.pipeline.errors == 0
    assert all(m["EstimateValid"] == 1 for m in sent[-50:])


def test_a_forward_clock_step_is_a_restart_not_an_hour_of_integration() -> None:
    """Issue 18 item 4: the frames' stamps (the wall clock) step forward an hour. The
    gate takes the new time after three frames, the observer restarts in one poll well
    under 50 ms (it integrated the hour, 0.64 s, before), and RolloverWarning carries on
    every 20 ms with a valid estimate again. The kernels are compiled first, as
    ``rollover run`` does before it opens the bus (loading one mid-test is not the
    step's cost)."""
    frames = _straight(3.0)
    warm_up()
    h = Harness()
    h.play([f for f in frames if f[0] < 1.5])
    h.received()
    later = [(t + 3600.0, i, d) for t, i, d in frames if t >= 1.5]
    h.now = later[0][0]  # the service's clock follows the frames (its offset)
    worst_poll_s = 0.0
    for t, can_id, data in later:
        t0 = time.perf_counter()
        h.play([(t, can_id, data)])
        worst_poll_s = max(worst_poll_s, time.perf_counter() - t0)
    sent = _decoded(h.received(), "RolloverWarning")
    h.close()
    assert worst_poll_s < 0.05, f"the step held the loop {worst_poll_s:.3f} s"
    assert h.service.parser.stats.time_steps == 1
    assert len(sent) >= 70  # 1.5 s at 20 ms
    assert sent[-1]["EstimateValid"] == 1


def test_a_run_without_cycles_has_no_latency_figures_and_no_numpy_warning() -> None:
    """No frame at all: the latency percentiles are None (JSON null), never NaN made
    up by numpy over an empty list, and numpy's "All-NaN slice" RuntimeWarning stays out."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        h = Harness()
        h.advance(3.0)
        summary = h.service.summary()
        h.close()
    assert summary["cycles"] == 0
    for key in ("latency_ms_p50", "latency_ms_p99", "processing_ms_p50", "processing_ms_p99"):
        assert summary[key] is None, key
    assert [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)] == []


def test_latency_figures_skip_the_samples_a_clock_step_makes_meaningless() -> None:
    """Issue 18 item 13: the frames stamped by the wall clock, as SocketCAN does; after
    1 s their stamps step +600 s (a GPS or NTP step of the clock that stamps them, not
    yet of the service's). ``latency_ms_p50`` was -599 999 ms: a stamp ahead of the wall
    clock made every later sample negative. Now only samples within [0, the time gate]
    count; the others are counted as ``latency_skipped``."""
    frames = _straight(3.0)
    start = time.time() + 0.5
    h = Harness(t0=start)
    for t_sim, can_id, data in frames:
        stamp = start + t_sim - frames[0][0]  # when the frame is on the bus
        while (wait := stamp - time.time()) > 0:  # never stamped ahead of the wall clock
            time.sleep(wait)
        h.send(stamp + (600.0 if stamp - start >= 1.0 else 0.0), can_id, data)
    summary = h.service.summary()
    h.close()
    assert h.service.parser.stats.time_steps == 1
    assert 0.0 <= summary["latency_ms_p50"] <= summary["latency_ms_p99"] < 1000.0
    assert summary["latency_skipped"] > 90  # RolloverWarning every 20 ms for 2 s


def test_outputs_keep_their_schedule_whatever_the_stamps_jitter() -> None:
    """Issue 18 item 13: the service on its own clock (as ``rollover run``), frames paced
    in real time and stamped by the wall clock, each stamp jittered back by up to 0.5 s
    (within the time gate, so every frame is taken) for 1.5 s. The loop's clock was
    rebased on every frame's stamp, so it jumped back and forth with them, and with it
    the output schedule: RolloverWarning fell to 32 of 75 frames. The clock follows
    the stamps forward only (back only for a step the gate confirms)."""
    frames = _straight(3.6)
    warm_up()  # as `rollover run`: no kernel compiled while the frames are paced
    rng = np.random.default_rng(13)
    channel = "jitter-own-clock"
    link = open_link("virtual", channel, None)
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel=channel)
    service = RolloverService(link, load_vehicle())
    service.start()
    start = time.time() + 0.3  # the address claim settles meanwhile
    sent: list[tuple[float, can.Message]] = []
    for t, can_id, data in frames:
        on_bus = start + t - frames[0][0]
        while (wait := on_bus - time.time()) > 0:
            service.poll(min(wait, 0.002))
        jitter = float(rng.uniform(0.0, 0.5)) if t - frames[0][0] >= 2.0 else 0.0
        sender.send(can.Message(timestamp=on_bus - jitter, arbitration_id=can_id, data=data))
        service.poll(0.0)
        while (msg := listener.recv(0.0)) is not None:
            sent.append((on_bus, msg))
    link.close()
    sender.shutdown()
    listener.shutdown()
    warn_pgn = DB.message("RolloverWarning").pgn
    jittered = [
        m for t, m in sent if 2.05 <= t - start < 3.55 and _pgn(m.arbitration_id) == warn_pgn
    ]
    assert service.parser.stats.bad_timestamp == 0  # every jittered frame taken
    # 1.5 s at 20 ms: 72 of 75 leaves a loaded machine three late slots
    assert len(jittered) >= 72, f"{len(jittered)} of 75 RolloverWarning frames in 1.5 s"


def test_a_flood_of_valid_vdc2_frames_keeps_the_estimators_time() -> None:
    """Issue 18 item 13: copies of the genuine VDC2 frame (its source address, its
    payload) at 7 600 frames/s for 0.5 s on a straight drive. Each copy was "a second
    frame first" and closed a cycle stepped 10 ms (the estimator's time ran 76 times
    too fast: 52 estimator resets). The cycles that open within half a cycle of the
    estimator's time are merged (:func:`service.chain.cycle.estimator_step`): about 50 cycles
    run in the 0.5 s, no reset, no level; VDC2 (no E2E) stays valid, and the flood is
    reported while it lasts (merged cycles before three stepped ones in a row: DTC
    "implausible input")."""
    frames = _straight(4.0)
    vdc2 = DB.message("VDC2").pgn
    flood_s = (1.5, 2.0)
    copies = []
    latest = None
    stamps = list(flood_s[0] + np.arange(int(7600 * (flood_s[1] - flood_s[0]))) / 7600)
    for t, can_id, data in frames:
        while latest is not None and stamps and stamps[0] < t:
            copies.append((float(stamps.pop(0)), *latest))
        if _pgn(can_id) == vdc2:
            latest = (can_id, data)
    traffic = sorted(frames + copies, key=lambda f: f[0])
    h = Harness()
    h.play(f for f in traffic if f[0] < flood_s[0])
    before = h.service.stats.cycles
    h.play(f for f in traffic if flood_s[0] <= f[0] < flood_s[1])
    during = h.service.stats.cycles - before
    flooded = h.service.faults.active_faults
    h.play(f for f in traffic if f[0] >= flood_s[1])
    summary = h.service.summary()
    h.close()
    assert len(copies) == 3800
    assert summary["estimator_resets"] == 0
    assert 48 <= during <= 53, f"{during} cycles in 0.5 s of flood"
    assert summary["cycles_merged"] >= 3800 - 60
    assert summary["warnings"] == []  # no level raised
    assert flooded == (Fault.IMPLAUSIBLE_INPUT,), flooded
    assert h.service.parser.health["VDC2"].valid
    assert not h.service.faults.active_faults  # cleared after it


def test_one_frame_stamped_ahead_raises_no_timeout_dtc() -> None:
    """Review finding: one BodyMotion frame stamped +0.5 s on the live service timed the
    other inputs out (their DTCs, Degraded) and moved its clock half a second ahead.
    Its clocks take a frame's time at most 20 ms after the latest stamp before it
    (:meth:`~service.can.parser.FrameParser.frame_time`): nothing times out."""
    frames = _straight(3.0)
    body = DB.message("BodyMotion").pgn
    k = next(j for j, f in enumerate(frames) if f[0] >= 2.0 and _pgn(f[1]) == body)
    t, can_id, data = frames[k]
    h = Harness()
    h.play(frames[:k])
    h.advance(t)  # the wall clock runs on with the bus; only the stamp is ahead
    h.sender.send(can.Message(timestamp=t + 0.5, arbitration_id=can_id, data=data))
    h.drain()
    h.play(frames[k + 1 : k + 40])
    during = h.service.faults.active_faults
    h.play(frames[k + 40 :])
    summary = h.service.summary()
    h.close()
    assert during == () and h.service.parser.stats.timeouts == 0
    assert summary["estimator_resets"] == 0 and summary["warnings"] == []
