"""The plant: fixed-step RK4 integration of the 8-DOF model with its refinements.

The integrator runs at ``dt`` (default 0.5 ms, 2 kHz: tyre lift-off and the
stops are kinks in the force law, and at 1 kHz RK4 loses 0.1 % of the energy
over 10 s of violent free motion, at 2 kHz 0.03 %) inside one compiled loop per
chunk; road and lateral inputs are given on the half-step grid so that RK4's
midpoint stages see the inputs of their own instant. Tyre lift-off is part of the
force law (Fn = max(0, …), :mod:`service.vehicle.model`); the run stops cleanly with a
``rolled_over`` event when |θ| passes the rollover limit.

Outputs are sampled at the sensors' rate (100 Hz), at t0 + k·Ts.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from service.errors import SimulationError
from service.vehicle.model import (
    BUMP,
    CS_BOUND,
    CS_REBOUND,
    CT,
    ITH,
    K3,
    KSTOP,
    N_DOF,
    REBOUND,
    ModelArrays,
    derivatives,
    model_arrays,
    rk4_advance,
)
from service.vehicle.params import N_WHEELS, Vehicle

log = logging.getLogger(__name__)

DEFAULT_ROLLOVER_LIMIT_DEG = 15.0
"""|θ| beyond which the combination is taken as rolled over [deg]; past this no
suspension or tyre can bring a loaded semitrailer back (UMTRI tilt-table tests)."""


def plant_arrays(v: Vehicle) -> ModelArrays:
    """The kernel tables of the plant: the nominal model plus the simulator-only
    refinements of ``[plant]`` (:class:`~service.vehicle.params.PlantExtras`).

    Per wheel of group j: bound / rebound damping 2·cs/(1 + r) and 2·cs·r/(1 + r)
    [N·s/m] (mean rate cs, r = ``rebound_ratio``), tyre damping ct_j [N·s/m], the
    progressive spring's cubic coefficient ks/(3·q_p²) [N/m³] (tangent rate
    ks·(1 + (q/q_p)²)), bump and rebound gaps [m] and the stop stiffness [N/m].
    """
    m = model_arrays(v)
    w, p = m.wheel, v.plant
    r = p.rebound_ratio
    for j, ax in enumerate(v.axles):
        for i in (2 * j, 2 * j + 1):
            w[i, CS_BOUND] = 2 * ax.cs / (1 + r)
            w[i, CS_REBOUND] = 2 * ax.cs * r / (1 + r)
            w[i, CT] = p.ct[j]
            w[i, K3] = ax.ks / (3 * p.progressive_q_m[j] ** 2)
            w[i, BUMP] = p.bump_gap_m[j]
            w[i, REBOUND] = p.rebound_gap_m[j]
            w[i, KSTOP] = p.stop_k[j]
    return m


@dataclass(frozen=True)
class DriveInputs:
    """Inputs on a time grid: road u (n, 6) [m], its rate ud (n, 6) [m/s],
    lateral acceleration ay (n,) [m/s²] and speed (n,) [m/s]."""

    u: np.ndarray
    ud: np.ndarray
    ay: np.ndarray
    speed: np.ndarray


InputSource = Callable[[np.ndarray], DriveInputs]
"""Maps a time grid [s] to the inputs there."""


@dataclass
class PlantChunk:
    """Plant outputs at the sample times of one chunk (arrays over samples)."""

    t: np.ndarray  # (n,) [s]
    q: np.ndarray  # (n, 8) [m, m, rad]
    qd: np.ndarray  # (n, 8) [m/s, rad/s]
    qdd: np.ndarray  # (n, 8) [m/s², rad/s²]
    fn: np.ndarray  # (n, 6) tyre normal loads [N]
    u: np.ndarray  # (n, 6) road elevation under each wheel [m]
    ay: np.ndarray  # (n,) lateral acceleration [m/s²]
    speed: np.ndarray  # (n,) [m/s]

    @property
    def lifted(self) -> np.ndarray:
        """(n, 6) True where a tyre has lost contact (Fn = 0)."""
        return self.fn <= 0.0


@dataclass
class Event:
    """Something that happened in the run: ``lift_off`` (wheel index) or ``rolled_over``."""

    t: float
    kind: str
    wheel: int | None = None


@dataclass
class RunLog:
    """What a run reports besides its samples."""

    events: list[Event] = field(default_factory=list)
    rolled_over: bool = False
    end_t: float = 0.0


@njit(cache=True)
def _rk4_chunk(
    x: np.ndarray,
    u: np.ndarray,
    ud: np.ndarray,
    ay: np.ndarray,
    dt: float,
    decim: int,
    theta_limit: float,
    w: np.ndarray,
    sc: np.ndarray,
    out_q: np.ndarray,
    out_qd: np.ndarray,
    out_qdd: np.ndarray,
    out_fn: np.ndarray,
) -> int:
    """Integrate ``len(ay) // 2`` steps from state x (16,), in place.

    u, ud (2n+1, 6) and ay (2n+1,) are on the half-step grid. Every ``decim``
    steps the state at the start of the block is written to the outputs.
    Returns the number of steps done: fewer than n if |θ| passed theta_limit.
    """
    n = (ay.shape[0] - 1) // 2
    q = x[:N_DOF].copy()
    qd = x[N_DOF:].copy()
    k1 = np.empty(N_DOF)
    fn = np.empty(N_WHEELS)
    work = np.empty((8, N_DOF))
    for k in range(n):
        h0, h1, h2 = 2 * k, 2 * k + 1, 2 * k + 2
        derivatives(q, qd, u[h0], ud[h0], ay[h0], w, sc, k1, fn)
        if k % decim == 0:
            s = k // decim
            out_q[s] = q
            out_qd[s] = qd
            out_qdd[s] = k1
            out_fn[s] = fn
        if abs(q[ITH]) > theta_limit:
            x[:N_DOF] = q
            x[N_DOF:] = qd
            return k
        rk4_advance(q, qd, k1, u[h1], ud[h1], ay[h1], u[h2], ud[h2], ay[h2], dt, w, sc, work)
    x[:N_DOF] = q
    x[N_DOF:] = qd
    return n


class Plant:
    """The simulated vehicle.

    vehicle: the true parameter set; dt: integration step [s] (2 kHz default);
    sample_hz: output rate [Hz] (must divide 1/dt); refinements: use the plant-only
    refinements (False gives the nominal model the observer knows);
    rollover_limit_deg: |θ| that ends the run [deg]; arrays: override the packed
    parameters (tests switch damping off this way).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        *,
        dt: float = 5e-4,
        sample_hz: float = 100.0,
        refinements: bool = True,
        rollover_limit_deg: float = DEFAULT_ROLLOVER_LIMIT_DEG,
        arrays: ModelArrays | None = None,
    ) -> None:
        decim = round(1.0 / (dt * sample_hz))
        if decim < 1 or abs(decim * dt * sample_hz - 1.0) > 1e-9:
            raise SimulationError(
                f"sample rate {sample_hz} Hz is not a divisor of 1/dt = {1 / dt} Hz"
            )
        self.vehicle = vehicle
        self.dt = dt
        self.decim = decim
        self.sample_dt = decim * dt
        self.theta_limit = math.radians(rollover_limit_deg)
        if arrays is None:
            arrays = plant_arrays(vehicle) if refinements else model_arrays(vehicle)
        self.arrays = arrays

    def run(
        self,
        inputs: InputSource,
        duration_s: float,
        *,
        chunk_s: float = 10.0,
        x0: np.ndarray | None = None,
        log_out: RunLog | None = None,
    ) -> Iterator[PlantChunk]:
        """Simulate ``duration_s`` from x0 (default: static equilibrium), chunk by chunk.

        Yields :class:`PlantChunk` objects; events (lift-offs, rollover) go to
        ``log_out``. Stops early, after yielding the last samples, on rollover.
        """
        run_log = log_out if log_out is not None else RunLog()
        x = np.zeros(2 * N_DOF) if x0 is None else np.array(x0, float)
        n_total = round(duration_s / self.sample_dt)
        per_chunk = max(1, round(chunk_s / self.sample_dt))
        was_lifted = np.zeros(N_WHEELS, bool)
        done = 0
        while done < n_total:
            n_samples = min(per_chunk, n_total - done)
            steps = n_samples * self.decim
            t0 = done * self.sample_dt
            th = t0 + np.arange(2 * steps + 1) * (self.dt / 2)
            inp = inputs(th)
            out = [np.zeros((n_samples, N_DOF)) for _ in range(3)] + [np.zeros((n_samples, 6))]
            done_steps = _rk4_chunk(
                x,
                inp.u,
                inp.ud,
                inp.ay,
                self.dt,
                self.decim,
                self.theta_limit,
                self.arrays.wheel,
                self.arrays.scalar,
                *out,
            )
            if not np.all(np.isfinite(x)):
                t_bad = t0 + done_steps * self.dt
                raise SimulationError(f"non-finite plant state at t = {t_bad:.3f} s")
            kept = min(n_samples, done_steps // self.decim + 1) if done_steps < steps else n_samples
            idx = np.arange(kept) * 2 * self.decim
            chunk = PlantChunk(
                th[idx],
                out[0][:kept],
                out[1][:kept],
                out[2][:kept],
                out[3][:kept],
                inp.u[idx],
                inp.ay[idx],
                inp.speed[idx],
            )
            self._note_lift_offs(chunk, was_lifted, run_log)
            done += kept
            run_log.end_t = float(chunk.t[-1]) if kept else t0
            yield chunk
            if done_steps < steps:
                run_log.rolled_over = True
                t_roll = t0 + done_steps * self.dt
                run_log.events.append(Event(t_roll, "rolled_over"))
                log.info("rolled over at t = %.3f s", t_roll)
                return

    @staticmethod
    def _note_lift_offs(chunk: PlantChunk, was_lifted: np.ndarray, run_log: RunLog) -> None:
        lifted = chunk.lifted
        prev = np.vstack([was_lifted[None, :], lifted[:-1]])
        for k, i in zip(*np.nonzero(lifted & ~prev), strict=True):
            run_log.events.append(Event(float(chunk.t[k]), "lift_off", int(i)))
        if len(lifted):
            was_lifted[:] = lifted[-1]

    def simulate(
        self, inputs: InputSource, duration_s: float, **kw: object
    ) -> tuple[PlantChunk, RunLog]:
        """Run the whole duration and return the concatenated samples and the run log."""
        run_log = RunLog()
        chunks = list(self.run(inputs, duration_s, log_out=run_log, **kw))  # type: ignore[arg-type]
        return concat_chunks(chunks), run_log


def concat_chunks(chunks: list[PlantChunk]) -> PlantChunk:
    """Join chunks along the sample axis."""
    return PlantChunk(
        *(
            np.concatenate([getattr(c, f) for c in chunks])
            for f in ("t", "q", "qd", "qdd", "fn", "u", "ay", "speed")
        )
    )
