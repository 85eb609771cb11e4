"""``rollover sim --live``: the sensor frames on a real python-can ``virtual`` bus, in real time.

Every test runs :class:`sim.live.LiveSimulator` against other clients of the
same in-process virtual bus (threads, no mocks), on a channel of its own, at a
speedup that keeps it to a few seconds of wall time. Timing assertions are
against the schedule the simulator recorded, with tolerances for a loaded
2-core machine.
"""

import json
import math
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from service.can import FrameEncoder, FrameParser, load_database
from service.drivelog import DriveLogReader
from service.drivelog.topics import record_to_frame
from sim.live import LiveSimulator, LiveSummary
from sim.offline import simulate_scenario, write_drive
from sim.scenarios import get_scenario

ROLLOVER = [sys.executable, "-m", "service.cli"]
FRAMES_PER_S = 4 * 100 + 10
"""Input frames per second of sim time (CAN.md: four 10 ms messages and CCVS1 at 100 ms)."""


def _channel() -> str:
    return f"live-{uuid.uuid4().hex}"


class Listener:
    """A second client of the bus that keeps every frame it receives, in a thread."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.frames.append(msg)

    def close(self) -> list[can.Message]:
        self._stop.set()
        self._thread.join()
        while (msg := self.bus.recv(timeout=0)) is not None:
            self.frames.append(msg)
        self.bus.shutdown()
        return self.frames


def _live(channel: str, scenario: str, **kw) -> tuple[LiveSimulator, can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    return LiveSimulator(bus, scenario, **kw), bus


def _offline_frames(tmp_path: Path, scenario: str, duration_s: float, vehicle) -> list:
    out = tmp_path / "offline.mcap"
    write_drive(get_scenario(scenario).build(0, duration_s), vehicle, out)
    with DriveLogReader(out) as r:
        return [(t, record_to_frame(m)) for _, t, m in r.messages(["/can/tx"])]


def test_frames_are_the_offline_frames_at_the_rate_with_good_e2e(tmp_path, vehicle):
    channel = _channel()
    listener = Listener(channel)
    out = tmp_path / "live.mcap"
    sim, bus = _live(channel, "lane-change", duration_s=2.0, speedup=4.0, out=out)
    try:
        summary = sim.run()
    finally:
        bus.shutdown()
    frames = listener.close()

    offline = _offline_frames(tmp_path, "lane-change", 2.0, vehicle)
    assert summary.frames_tx == len(frames) == len(offline) > 0.95 * 2.0 * FRAMES_PER_S
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == [
        (f.arbitration_id, f.data) for _, f in offline
    ]
    db = load_database()
    parser = FrameParser(db, db.received_by("RolloverSvc"))
    for m in frames:
        assert parser.update_message(m) is not None
    stats = parser.stats
    assert stats.crc_errors == stats.counter_errors == stats.unknown_id == 0
    assert stats.decoded == len(frames)
    # the rate: X times the sim-time rate, over the wall time the frames spanned
    span_s = frames[-1].timestamp - frames[0].timestamp
    sim_span_s = offline[-1][1].timestamp_s - offline[0][1].timestamp_s
    assert span_s == pytest.approx(sim_span_s / 4.0, abs=0.2)
    # the log: every frame sent, at its offline log time, with its wall-clock send time
    with DriveLogReader(out) as r:
        assert r.finished
        tx = list(r.messages(["/can/tx"]))
        assert [(t, record_to_frame(m).data) for _, t, m in tx] == [(t, f.data) for t, f in offline]
        assert [m["timestamp"] for _, _, m in tx] == pytest.approx(
            [f.timestamp for f in frames], abs=0.05
        )
        assert r.topics()["/truth"] == 200
        assert r.metadata()["live"]["speedup"] == "4.0"


def test_deadlines_are_absolute_and_lateness_is_reported():
    channel = _channel()
    listener = Listener(channel)
    sim, bus = _live(channel, "straight-iso-c", duration_s=3.0, speedup=4.0)
    try:
        summary = sim.run()
    finally:
        bus.shutdown()
    frames = listener.close()
    assert summary.frames_tx == len(frames)
    assert abs(summary.drift_s) < 0.2
    # the receiver's view agrees: last minus first arrival against the schedule (3 s / 4)
    span_s = frames[-1].timestamp - frames[0].timestamp
    assert span_s == pytest.approx(0.75, abs=0.2)
    assert summary.max_lateness_ms >= 0.0
    assert 0 <= summary.late_frames <= summary.frames_tx


def test_a_sender_that_cannot_keep_up_counts_late_frames():
    """At 1000x a 10 ms cycle is 10 µs of wall time: more than one send takes."""
    sim, bus = _live(_channel(), "straight-iso-c", duration_s=1.0, speedup=1000.0)
    try:
        summary = sim.run()
    finally:
        bus.shutdown()
    assert summary.frames_tx > 400
    assert summary.late_frames > 0
    assert summary.max_lateness_ms > 0.01


def _liftoff(scenario: str, vehicle) -> float:
    """First sample with a lifted wheel in the offline truth [s]."""
    first: list[float] = []

    def sink(chunk) -> None:
        hit = chunk.lifted.any(axis=1).nonzero()[0]
        if hit.size and not first:
            first.append(float(chunk.t[hit[0]]))

    simulate_scenario(get_scenario(scenario).build(0), vehicle, [sink])
    return first[0]


def test_a_peers_warnings_are_recorded_and_give_the_lead_time(tmp_path, vehicle):
    t_lift = _liftoff("j-turn", vehicle)
    speedup = 2.0
    plan = [(t_lift - 2.0, 1), (t_lift - 1.5, 2), (t_lift - 1.0, 3)]  # (sim time [s], level)
    channel = _channel()
    out = tmp_path / "live.mcap"
    sim, bus = _live(channel, "j-turn", speedup=speedup, out=out)
    db = load_database()
    encoder = FrameEncoder(db)
    sent_at: list[float] = []
    peer_bus = can.Bus(interface="virtual", channel=channel)

    def peer() -> None:
        """The service's part: one RolloverWarning frame at each planned sim time."""
        for t, level in plan:
            while (now := sim.sim_time_s()) is None or now < t:
                time.sleep(0.001)
            values = {
                "WarningLevel": level,
                "LtrVehicle": 0.8,
                "TimeToRollover": None,
                "CriticalAxle": 2,
                "EstimateValid": 1,
                "SensorFault": 0,
                "LtrCritical": 0.8,
            }
            can_id, data = encoder.encode_frame("RolloverWarning", values)
            peer_bus.send(can.Message(arbitration_id=can_id, is_extended_id=True, data=data))
            sent_at.append(sim.sim_time_s())

    thread = threading.Thread(target=peer, daemon=True)
    thread.start()
    try:
        summary = sim.run()
    finally:
        thread.join(timeout=5)
        peer_bus.shutdown()
        bus.shutdown()

    assert summary.t_liftoff == pytest.approx(t_lift)
    assert summary.frames_rx == 3
    assert summary.frames_rx_by_message == {"RolloverWarning": 3}
    assert summary.rx_e2e_errors == 0
    assert [w["level"] for w in summary.warnings] == [1, 2, 3]
    tol = 0.05 * speedup  # 50 ms of wall time between the peer's send and its reception
    for w, t in zip(summary.warnings, sent_at, strict=True):
        assert w["t"] == pytest.approx(t, abs=tol)
    j = summary.to_json()
    assert j["lead_time_s"] == pytest.approx(t_lift - summary.first_level_s["Critical"])
    assert j["lead_time_s"] == pytest.approx(1.0, abs=0.1 + tol)
    assert j["lead_time_by_level"]["Caution"] == pytest.approx(2.0, abs=0.1 + tol)
    assert j["lead_time_by_level"]["Warning"] == pytest.approx(1.5, abs=0.1 + tol)
    with DriveLogReader(out) as r:
        rx = list(r.messages(["/can/rx"]))
        warnings = list(r.messages(["/warning"]))
    assert [record_to_frame(m).arbitration_id for _, _, m in rx] == [0x08FF202A] * 3
    assert [(m["level"], m["name"], m["axle"], m["ttr"]) for _, _, m in warnings] == [
        (1, "Caution", 2, None),
        (2, "Warning", 2, None),
        (3, "Critical", 2, None),
    ]
    assert [m["ltr"] for _, _, m in warnings] == pytest.approx([0.8] * 3)
    assert [t for _, t, _ in warnings] == [round(w["t"] * 1e9) for w in summary.warnings]


def test_the_replay_loads_no_kernel_once_it_has_started():
    """The sender's deadlines start only after every compiled rule it calls is loaded:
    in a fresh interpreter, a peer's RolloverWarning frames received during the replay
    (decoded by the parser's compiled rule) add no signature to any kernel. Found by the
    HIL guest, where the rule loaded at the first frame received held the sender up for
    0.3 s, and compiled there, for the whole drive (no Critical before the lift-off)."""
    code = """
import sys, threading, time
import can
from numba.core.registry import CPUDispatcher
from service.can import FrameEncoder, load_database
from sim.live import LiveSimulator

def compiled():
    return {
        f"{m.__name__}.{k}": len(v.signatures)
        for m in list(sys.modules.values())
        if getattr(m, "__name__", "").startswith(("service", "sim"))
        for k, v in vars(m).items()
        if isinstance(v, CPUDispatcher)
    }

bus = can.Bus(interface="virtual", channel="warm")
peer = can.Bus(interface="virtual", channel="warm")
sim = LiveSimulator(bus, "j-turn", duration_s=1.0, speedup=2.0)
encoder = FrameEncoder(load_database())
values = {"LtrVehicle": 0.8, "CriticalAxle": 2, "EstimateValid": 1, "SensorFault": 0}
frames = [  # encoded first: the peer's own CRC rule is not the simulator's
    encoder.encode_frame("RolloverWarning", {**values, "WarningLevel": level}, fill_missing=True)
    for level in (1, 2, 3)
]
before = {}

def send() -> None:
    while sim.sim_time_s() is None:  # the replay has started: its first deadline is set
        time.sleep(0.001)
    before.update(compiled())
    for can_id, data in frames:
        peer.send(can.Message(arbitration_id=can_id, is_extended_id=True, data=data))
        time.sleep(0.05)

thread = threading.Thread(target=send)
thread.start()
summary = sim.run()
thread.join()
peer.shutdown()
bus.shutdown()
assert [w["level"] for w in summary.warnings] == [1, 2, 3], summary.warnings
new = {k: n for k, n in compiled().items() if n > before.get(k, 0)}
print(new)
sys.exit(1 if new else 0)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]


def test_summary_json_has_the_keys(tmp_path):
    sim, bus = _live(_channel(), "j-turn", duration_s=0.5, speedup=10.0)
    try:
        j = sim.run().to_json()
    finally:
        bus.shutdown()
    for key in (
        "scenario",
        "duration_s",
        "speedup",
        "frames_tx",
        "frames_rx",
        "late_frames",
        "max_lateness_ms",
        "rolled_over",
        "t_liftoff",
        "first_level_s",
        "lead_time_s",
        "lead_time_by_level",
        "out",
    ):
        assert key in j
    assert j["t_liftoff"] is None and j["lead_time_s"] is None
    assert json.loads(json.dumps(j)) == j


def test_sigterm_stops_the_subprocess_and_the_log_is_complete(tmp_path):
    out = tmp_path / "term.mcap"
    cmd = [
        *ROLLOVER,
        "sim",
        "--live",
        "--interface",
        "virtual",
        "--channel",
        "x",
        "--scenario",
        "straight-iso-c",
        "--duration",
        "30",
        "--out",
        str(out),
        "--json",
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stderr is not None
        for line in p.stderr:  # wait for the replay to start
            if "playing at" in line:
                break
        else:
            pytest.fail(f"no replay: rc {p.wait()}")
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        stdout, _ = p.communicate(timeout=10)
        assert time.monotonic() - t0 < 3.0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0
    summary = json.loads(stdout)
    assert summary["stopped"] is True
    assert 0 < summary["played_s"] < 30
    with DriveLogReader(out) as r:
        assert r.finished
        assert r.topics()["/can/tx"] == summary["frames_tx"] > 0
        assert r.topics()["/truth"] == 3000  # simulated first: the whole drive


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--live", "--scenario", "j-turn"), "--interface"),
        (("--live", "--scenario", "j-turn", "--interface", "virtual"), "--channel"),
        (
            (
                "--live",
                "--scenario",
                "j-turn",
                "--interface",
                "virtual",
                "--channel",
                "x",
                "--candump",
                "x.log",
            ),
            "--candump",
        ),
        (
            ("--live", "--scenario", "j-turn", "--interface", "no-such-bus", "--channel", "x"),
            "cannot open CAN bus no-such-bus:x",
        ),
        (
            ("--live", "--scenario", "nope", "--interface", "virtual", "--channel", "x"),
            "unknown scenario",
        ),
        (
            (
                "--live",
                "--scenario",
                "j-turn",
                "--interface",
                "virtual",
                "--channel",
                "x",
                "--speedup",
                "0",
            ),
            "speedup",
        ),
        (("--scenario", "j-turn", "--out", "x.mcap", "--interface", "virtual"), "--live"),
    ],
)
def test_bad_options_exit_2_with_one_line(tmp_path, args, needle):
    r = subprocess.run(
        [*ROLLOVER, "sim", *args], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert needle in lines[0]
    assert r.stdout == ""


def test_a_speedup_that_is_not_positive_is_a_config_error():
    from service.errors import ConfigError

    bus = can.Bus(interface="virtual", channel=_channel())
    try:
        with pytest.raises(ConfigError, match="speedup"):
            LiveSimulator(bus, "j-turn", speedup=math.inf)
    finally:
        bus.shutdown()


def test_a_stop_before_the_replay_ends_the_run_at_once():
    bus = can.Bus(interface="virtual", channel=_channel())
    stop = threading.Event()
    stop.set()
    try:
        t0 = time.monotonic()
        summary: LiveSummary = LiveSimulator(bus, "normal-mix").run(stop)
    finally:
        bus.shutdown()
    assert time.monotonic() - t0 < 2.0
    assert summary.stopped and summary.frames_tx == 0
