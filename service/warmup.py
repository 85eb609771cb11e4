"""Compiling the service's kernels before the loop needs them (``rollover run
--warm-up``, the demo, the unit's ExecStartPre, the HIL guest)."""

from __future__ import annotations

import numpy as np

from service.estimator import Estimate, Measurement
from service.model import N_DOF, model_arrays
from service.observer.layout import N_OUT
from service.params import load_vehicle
from service.pipeline import N_PS, RolloverPipeline, failed_estimate
from service.roadstats import RoadStats


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel the service runs, before the
    first cycle needs it: the pipeline's stages on a quiet measurement, then the TTR's
    model propagation on an estimate near rollover, which a quiet drive never reaches
    (compiled mid-drive, it once cost the HIL guest the warning), the road statistics'
    compiled Sayers loop, and the rules of rare cycles: a silent one, a reset (the
    frames' clock stepped back) and a failed estimator step (each compiled in the loop
    would stall it for about a second on a cold cache)."""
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
    # the warning's entry confirmation (a valid estimate); the frame rules (time gate,
    # plausibility, the estimator's time) run as plain Python live (service.jit)
    pipe.warning.update(0.04, np.full(3, 0.8), None, True)
    pipe.silent(0.05)
    pipe.reset()
    # a failed estimator step's rule, on scratch state (a real failure would be logged)
    failed_estimate(np.zeros(N_PS), np.zeros(N_DOF), np.empty(N_OUT))
