"""Compiling the service's kernels before the loop needs them (``rollover run
--warm-up``, the demo, the unit's ExecStartPre, the HIL guest)."""

from __future__ import annotations

import numpy as np

from service.can import FrameEncoder
from service.can.j1939 import pgn_of
from service.chain.cycle import CycleAssembler
from service.chain.pipeline import N_PS, RolloverPipeline, failed_estimate
from service.chain.replay import is_management, service_parser
from service.estimation.estimator import MOTION_INPUTS, Estimate, Measurement
from service.estimation.inputs import INPUT_MESSAGES
from service.estimation.observer.layout import N_OUT
from service.road.roadstats import RoadStats
from service.vehicle.model import N_DOF, model_arrays
from service.vehicle.params import load_vehicle


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel the service runs, before the
    first cycle needs it: the pipeline's stages on a quiet measurement, then the TTR's
    model propagation on an estimate near rollover, which a quiet drive never reaches
    (compiled mid-drive, it once cost the HIL guest the warning), the road statistics'
    compiled Sayers loop, and the rules of rare cycles: a silent one, a reset (the
    frames' clock stepped back) and a failed estimator step (each compiled in the loop
    would stall it for about a second on a cold cache); first the frame rules (parser,
    E2E, cycle assembler), on two cycles of contract frames and a deadline."""
    _warm_up_frames()
    vehicle = load_vehicle()
    pipe = RolloverPipeline(vehicle)
    for k in range(3):
        pipe.step(Measurement(0.01 * k, np.zeros(8), 0.0, 20.0, True), 0.01)
    zeros8 = np.zeros(8)
    near = Estimate(
        0.03,
        zeros8,
        zeros8,
        zeros8,
        model_arrays(vehicle).fc.copy(),
        np.full(3, 0.8),
        0.8,
        np.zeros(6),
        True,
    )
    for _ in range(3):
        pipe.ttr.update(near, 4.0, 0.01)
    road = RoadStats()
    for _ in range(5):  # 1 m: the road profile reaches the compiled Sayers loop
        road.update(near, 20.0, 0.01)
    # the warning's entry confirmation (a valid estimate)
    pipe.warning.update(0.04, np.full(3, 0.8), None, True)
    pipe.silent(0.05)
    pipe.reset()
    # a failed estimator step's rule, on scratch state (a real failure would be logged)
    failed_estimate(np.zeros(N_PS), np.zeros(N_DOF), np.empty(N_OUT))


def _warm_up_frames() -> None:
    """The compiled frame rules the live loop calls (service.can.parser, service.chain.cycle),
    on a parser and an assembler of their own: frames, a deadline, a timeout check, a
    step back (nothing logged)."""
    parser = service_parser()
    assembler = CycleAssembler(parser, needs=MOTION_INPUTS)
    encoder = FrameEncoder(parser.database)
    for k in range(2):
        t = 0.01 * k
        for name in INPUT_MESSAGES:
            can_id, data = encoder.encode_frame(name, {}, fill_missing=True)
            can_id = int(can_id)  # as python-can hands it over
            is_management(can_id, True)
            pgn_of(can_id)  # the runtime's test for its own warning frame
            parser.message_of(can_id)
            parser.time_verdict(t)
            assembler.expire(parser.frame_time(t))
            assembler.feed(t, can_id, data)
    assembler.feed(0.02, can_id, data)  # opens a cycle
    assembler.expire(0.03)  # closes it by its deadline
    parser.check_timeouts(0.03)
    parser.health[INPUT_MESSAGES[0]].window.error_count  # noqa: B018 (loads its rule)
    parser.rebase(0.0)
