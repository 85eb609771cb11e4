"""The chain with numba's JIT disabled (``NUMBA_DISABLE_JIT=1``): every compiled rule
then runs as the plain Python it is written in, so that a debugger can step through
it. A short drive through the pipeline in a child process with the JIT off gives what
the compiled rules give here."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from service.chain.pipeline import RolloverPipeline
from service.estimation.estimator import Measurement
from sim.sensed import simulate

CHILD = """
import sys
import numba
import numpy as np
from service.vehicle.params import load_vehicle
from service.chain.pipeline import RolloverPipeline
sys.path.insert(0, sys.argv[3])
from test_plain_python import run_rows
assert numba.config.DISABLE_JIT
d = dict(np.load(sys.argv[1]))
np.save(sys.argv[2], run_rows(RolloverPipeline(load_vehicle(), "smo"), d))
"""


def run_rows(pipe: RolloverPipeline, d: dict[str, np.ndarray]) -> np.ndarray:
    """The pipeline's steps over the cycles d (t, q, am, speed): per cycle F̂n (6), LTR (3),
    valid, level, TTR (NaN: none)."""
    rows = []
    for i in range(d["t"].size):
        m = Measurement(float(d["t"][i]), d["q"][i], float(d["am"][i]), float(d["speed"][i]))
        r = pipe.step(m, 0.01)
        e = r.estimate
        ttr = float("nan") if r.ttr is None else r.ttr
        rows.append([*e.fn, *e.ltr_axles, float(e.valid), float(r.warning.level), ttr])
    return np.array(rows)


def test_the_pipeline_runs_as_plain_python(vehicle, tmp_path: Path) -> None:
    """4.5 s of the double lane change (every level, model TTRs): the same loads, LTRs,
    levels and TTRs to 1e-9 with the JIT off as compiled."""
    ms = simulate("double-lane-change", 1, 4.5, vehicle=vehicle).measurements
    d = {
        "t": np.array([m.t for m in ms]),
        "q": np.array([m.q for m in ms]),
        "am": np.array([m.ay_meas for m in ms]),
        "speed": np.array([m.speed for m in ms]),
    }
    inp, outp = tmp_path / "in.npz", tmp_path / "out.npy"
    np.savez(inp, **d)
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, *(str(p) for p in (inp, outp, Path(__file__).parent))],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    plain = np.load(outp)
    compiled = run_rows(RolloverPipeline(vehicle, "smo"), d)
    levels = compiled[:, 10]
    assert levels.max() >= 2 and (np.diff(levels) < 0).any(), "the warning rules ran"
    assert np.isfinite(compiled[:, 11]).any(), "the TTR model ran"
    np.testing.assert_allclose(plain, compiled, rtol=1e-9, atol=1e-9, equal_nan=True)
