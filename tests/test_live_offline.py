"""Live equals offline: the service's recorded ``/estimate`` and ``/warning`` against
``analyze``'s chain (the compiled one it runs by default, and the Python one) on the
service's own recorded ``/can/rx``, on a drive with every kind of bus trouble: frames
lost, corrupted and repeated, an input timing out, a silence shorter than the
observer's restart gap and one longer, a flood of copies, jittered stamps, and the
frames' clock stepped back."""

from __future__ import annotations

import math

import numpy as np
import pytest
from service_harness import Harness, scenario_frames

from service.analysis.chains import make_chain
from service.analysis.readers import FrameSource
from service.can import load_database
from service.drivelog import DriveLogReader
from service.onboard.runtime import ServiceConfig
from service.vehicle.params import load_vehicle

DB = load_database()
STEP_BACK_AT_S, STEP_BACK_S = 18.0, 3.0
"""From this frame time on [s] the sender's clock (and the service's) reads this much
less [s]."""


def _troubled(frames: list[tuple[float, int, bytes]]) -> list[tuple[float, int, bytes]]:
    """The frames with the troubles of the module docstring (seeded)."""
    rng = np.random.default_rng(18)
    body = DB.message("BodyMotion").frame_id
    vdc2 = DB.message("VDC2").frame_id
    out = []
    for t, can_id, data in frames:
        u = rng.random()
        if u < 0.03:
            continue  # lost
        if 8.0 <= t < 9.0 and can_id == body:
            continue  # BodyMotion times out
        if 12.0 <= t < 12.1 or 14.0 <= t < 14.5:
            continue  # silences: 0.1 s (shorter than the restart gap), 0.5 s
        if u > 0.99:
            data = bytes([data[0] ^ 0x5A, *data[1:]])  # corrupted (CRC or checked signal)
        t = t + rng.uniform(-0.002, 0.002)  # jitter
        out.append((t, can_id, data))
        if u > 0.985:
            out.append((t, can_id, data))  # repeated
        if 20.0 <= t < 20.3 and can_id == vdc2:
            out.extend((t + 0.0005 * k, can_id, data) for k in range(1, 8))  # a flood
    return sorted(out, key=lambda f: f[0])


@pytest.fixture(scope="module")
def troubled(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("troubled")
    frames = _troubled(scenario_frames("ramp-turn"))
    h = Harness(record=tmp / "service.mcap")
    h.play([f for f in frames if f[0] < STEP_BACK_AT_S])
    h.now -= STEP_BACK_S  # the wall clock is set back, and the sender's with it
    h.play([(t - STEP_BACK_S, i, d) for t, i, d in frames if t >= STEP_BACK_AT_S])
    h.advance(h.now + 0.2)
    h.close()
    with DriveLogReader(tmp / "service.mcap") as r:
        live = [m for _, _, m in r.messages(["/estimate"])]
        events = [m for _, _, m in r.messages(["/warning"])]
    return {"h": h, "log": tmp / "service.mcap", "live": live, "events": events}


def test_the_drive_has_its_troubles(troubled: dict) -> None:
    svc = troubled["h"].service
    assert svc.stats.clock_steps == 1
    # the step back restarted the estimation, at its first cycle only: invalid for the
    # observer's convergence time (0.5 s: 50 cycles) after it, valid before it
    t = [m["t"] for m in troubled["live"]]
    back = next(k for k in range(1, len(t)) if t[k] < t[k - 1] - 1.0)
    assert not any(m["valid"] for m in troubled["live"][back : back + 45])
    assert troubled["live"][back - 1]["valid"]
    cycles = make_chain(
        load_vehicle(), "smo", deadline_s=ServiceConfig().deadline_s, compiled=True
    ).blocks(FrameSource(troubled["log"]))
    restart = np.concatenate([b.cycles.restart for b in cycles])
    assert np.flatnonzero(restart).tolist() == [back]
    assert svc.pipeline.divergences == 0 and svc.pipeline.estimator.restarts >= 1
    assert max(e["level"] for e in troubled["events"]) == 3


@pytest.mark.parametrize("compiled", [True, False])
def test_analyze_gives_the_services_estimates_and_levels(troubled: dict, compiled: bool) -> None:
    chain = make_chain(
        load_vehicle(), "smo", deadline_s=ServiceConfig().deadline_s, compiled=compiled
    )
    blocks = list(chain.blocks(FrameSource(troubled["log"])))
    t = np.concatenate([b.cycles.t for b in blocks])
    res = [b.results for b in blocks]
    live = troubled["live"]
    assert t.size == len(live)
    np.testing.assert_array_equal(t, [m["t"] for m in live])
    valid = np.concatenate([r.valid for r in res])
    np.testing.assert_array_equal(valid, [m["valid"] for m in live])
    for key in ("fn", "ltr_axles"):
        got = np.concatenate([getattr(r, key) for r in res])
        want = np.array([[math.nan if v is None else v for v in m[key]] for m in live])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=key)
    # the warnings: every level change of the chain is one of the live /warning events,
    # in order and at the same cycle's time; the live service's other events are its
    # silent cycles (no cycle for the silence time: here only after the last frame)
    level = np.concatenate([r.level for r in res])
    changes = [
        (float(t[k]), int(level[k]))
        for k in range(t.size)
        if level[k] != (level[k - 1] if k else 0)
    ]
    cycle_times = {m["t"] for m in live}
    events = [(e["t"], e["level"]) for e in troubled["events"]]
    assert changes == [e for e in events if e[0] in cycle_times]
    silent = [e for e in events if e[0] not in cycle_times]
    assert silent == [(silent[0][0], 0)] and silent[0][0] > t.max()
    assert len(changes) > 10 and {lv for _, lv in changes} == {0, 1, 2, 3}


@pytest.mark.xfail(
    strict=True,
    reason="analyze has no silent cycles: a silence of the bus while a level is active "
    "resets the live warning (None at once, the level raised again only after its "
    "confirmation), the recorded frames give the chain no cycle to do it in",
)
def test_a_silence_during_a_warning_gives_analyze_the_live_levels(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    tmp = tmp_path_factory.mktemp("silence")
    frames = [f for f in scenario_frames("ramp-turn") if not 27.0 <= f[0] < 27.1]
    h = Harness(record=tmp / "service.mcap")
    h.play(frames)
    h.close()
    with DriveLogReader(tmp / "service.mcap") as r:
        cycle_times = {m["t"] for _, _, m in r.messages(["/estimate"])}
        events = [(m["t"], m["level"]) for _, _, m in r.messages(["/warning"])]
    assert any(lv == 0 and 27.0 < t < 27.1 for t, lv in events), "the silence dropped it"
    chain = make_chain(load_vehicle(), "smo", deadline_s=ServiceConfig().deadline_s, compiled=True)
    blocks = list(chain.blocks(FrameSource(tmp / "service.mcap")))
    t = np.concatenate([b.cycles.t for b in blocks])
    level = np.concatenate([b.results.level for b in blocks])
    changes = [
        (float(t[k]), int(level[k]))
        for k in range(t.size)
        if level[k] != (level[k - 1] if k else 0)
    ]
    assert changes == [e for e in events if e[0] in cycle_times]
