"""The sliding mode observer of MODEL.md §5 (step-by-step, Barbot–Boukhobza–Djemaï).

State x1 = q, x2 = q̇; the measured output is y = q (the eight coordinates from
the level, heave and roll signals); the IMU's lateral specific force is a known
input (it is exactly the bracket of the roll moment Mx). With f(x1, x2) the
nominal accelerations:

    x̂1' = x̂2 + H1·sat((y − x̂1)/ε1)
    x̃2  = x̂2 + H1·s1,         τ1·ṡ1 + s1 = sat((y − x̂1)/ε1)   (sign_eq)
    x̂2' = f(y, x̃2) + H2·sat((x̃2 − x̂2)/ε2)

the velocity estimate is x̃2 (step 1's equivalent injection added to x̂2: x̂2
itself lags by the unknown acceleration over the step-2 gain), and the
equivalent injection of step 2, v = LPF_τ2(H2·sat(…)), is the acceleration that f
does not know. In MODEL.md's form f has no tyre/road terms (ΔFt = 0), so on the
wheel rows v is −ΔFt_i/mu_i, the tyre force deviations, which give the wheel loads
without any road knowledge:

    F̂n_i = max(0, Fc_i + s_i·ΔFgeo_j(a_y) + mu_i·ẑ̈_w,i − F̂s_i)
         = max(0, Fc_i + s_i·ΔFgeo_j + ΔF̂t_i + mu_i·(v_z + y_i·cos θ·v_θ − v_i))

and the road under the wheel û_i = ẑ_w,i + (F̂n_i − Fc_i − s_i·ΔFgeo_j)/kt_i.

**Road model (a refinement of MODEL.md §5, on by default).** With ``road_bw`` > 0,
f also carries the tyre springs ΔF̂t_i = kt_i·(û_r,i − z_w,i) (clipped at lift-off)
on six road states, with z_w from the measured y; the road states follow the
wheels' unexplained acceleration, û_r,i' = road_bw·(mu_i/kt_i)·v_zw,i, where
v_zw,i = v_z + y_i·cos θ·v_θ − v_i, so that v only carries what the road model
misses. Why: between two 10 ms samples the tyre force follows the wheel's own
motion at once (wheel hop, 9–10 Hz), which a held injection cannot; a spring on a
slowly tracked road predicts it, as the UKF's road random walk does. On the eval
scenarios it lowers the worst-wheel Fn error by 0.3–1.2 points (README); the
integrator is slow (2 rad/s) against the wheel rows' observer (300 rad/s), so the
cascade stays stable. ``road_bw = 0`` gives MODEL.md's form.

Chattering: the discrete sign injection chatters with amplitude ~H·Ts, so the
observer (a) runs sub-steps of at most 10 ms / ``substeps`` (``substeps`` per
nominal 10 ms sensor cycle, more for a longer dt: the explicit sub-step must stay
short against the wheel rows' 300 rad/s, or the state blows up) with the
measurement interpolated linearly across the cycle, (b) replaces sign by a
boundary layer sat(e/ε), inside which it is a high-gain linear observer of
natural frequency √(H1·H2/(ε1·ε2)) and damping ½·√(H1·ε2/(H2·ε1)), and (c)
takes the equivalent values through first-order filters (τ1, τ2). Outside the
layer the injections are the sign functions of the paper with amplitudes H1
(larger than any velocity error) and H2 (larger than any unknown acceleration),
which give finite-time convergence into the layer.

Failing loudly: a cycle longer than ``max_gap_s`` (the bus or the service
stalled) restarts the observer from the measurement (not valid again until
``converge_s`` later); a state that is not finite or beyond physical bounds
(:data:`Q_BOUNDS`) raises :class:`~service.errors.EstimationError`, which the
pipeline counts as a divergence and answers with a reset. A non-finite wheel load
stays NaN (never clipped to a number) and makes the estimate invalid.

The whole cycle runs in one compiled call (:func:`smo_cycle`); the tests hold it
to a plain numpy reference (``tests/observer_reference.py``, one operation per line
of the equations) to 1e-12.

**The noise-aware form** (``[observer] form = "noise-aware"``, :func:`na_cycle`).
Inside its boundary layer the form above is a fixed-gain second-order
observer on a linear interpolation of y: its wheel acceleration is a backward second
difference, a cycle late, with gains not set against the sensor noise. This form
keeps the sliding mode structure and changes the linear part:

    prediction   x̂⁻ = the nominal model over the cycle (RK4, tyre springs on û_r,
                 lift-off), the road states moving along their slopes
    correction   x̂ = x̂⁻ + K·φ(y − q̂⁻),  φ(e) = e           |e| ≤ ε
                                          e + ρ·sign(e)   |e| > ε   (per coordinate)

on the state [q, q̇, û_r, u̇_r, d_z, d_θ] (30): the measurement enters at its sample
instant; K is the steady-state Kalman gain of the nominal model linearised at rest
with Gauss–Markov road slopes (ISO 8608 spectrum of the road input Gd(n0)·V),
unknown heave and roll accelerations (random walks), the sensors' noise and the
unmodelled accelerations (:func:`noise_aware_design`, scipy's DARE); ε is
``layer_sigmas`` σ of each steady-state innovation, ρ = ``outer_gain``·ε.
:data:`N_GRID` designs, from a class A road at 8 m/s to a class D road at 30 m/s,
are computed once at construction (:func:`na_gain_table`); each cycle uses the one,
interpolated between neighbours, whose predicted level innovation variance matches
the measured one (a 2 s filter of the innovations inside the layer): the gains
follow the road and the speed without being told either (one design for all roads
left the form worse than the naive estimate on smooth roads: docs/studies.md).
Outside the layer the discontinuous injection adds a correction
of at least K·ρ per cycle whatever the error, so a wrong start or a matched
disturbance (an unknown force on a wheel row: a pothole's step, a lift-off) is
brought into the layer in finitely many cycles, sooner than by the linear part alone
(tests/test_observer.py); inside, the observer is the noise-optimal linear filter of
its design model. The wheel loads are the model's, F̂n_i = max(0, Fc_i + s_i·ΔFgeo_j
+ kt_i·(û_r,i − ẑ_w,i)) at the corrected state, and û = û_r. ρ is kept small (0.25
ε): a discrete sign injection as large as the layer makes the levels chatter beyond
it (docs/studies.md). A numpy reference in ``tests/observer_reference.py`` holds the compiled
cycle to 1e-9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, make_dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numba import njit

from service.config import NONNEG, Bounds, Rule, check_fields, table_to_dataclass
from service.errors import ConfigError, EstimationError
from service.estimator import (
    MOTION_INPUTS,
    NOMINAL_CYCLE_S,
    Estimate,
    Measurement,
    gap_rule,
    substeps_for,
)
from service.inputs import fresh_speed
from service.jit import all_finite
from service.model import (
    FC,
    GEO,
    ITH,
    IZ,
    K3,
    KS,
    KT,
    MSHR,
    MU,
    N_DOF,
    Q0,
    G,
    ModelArrays,
    S,
    Y,
    accelerations_reference,
    assemble_accelerations,
    centripetal_ay,
    derivatives,
    ltr_into,
    model_arrays,
    tyre_force,
    wheel_height,
    wheel_positions,
    wheel_rate,
)
from service.params import N_GROUPS, N_WHEELS, Vehicle
from service.preview import (
    N_PREVIEW,
    PV_B,
    PV_LAG,
    preview_advance,
    preview_lookup,
    preview_smooth,
    preview_starts,
    preview_state,
)
from service.stiffness import (
    N_TABLE_ROWS,
    SID_SIZE,
    restart_chain,
    spring_cubic,
    spring_scale,
    stiffness_table,
    stiffness_update,
)

Q_BOUNDS = np.array([1.0] * N_WHEELS + [1.0, math.pi / 2])
"""|q̂| or a held |q| beyond these (8,) [m, m, rad] is no vehicle: the observer
diverged (or was fed an impossible measurement)."""

# Rows of the gain table: wheel coordinates q1..q6, heave z, roll θ.
_KINDS = ("wheel", "heave", "roll")
_ROW_KIND = np.array([0] * N_WHEELS + [1, 2])
_GAIN_RULES: dict[str, Rule] = {
    "substeps": Bounds(1, 100),
    "converge_s": NONNEG,
    "road_bw": NONNEG,
    "na_substeps": Bounds(1, 100),
    "level_resolution_m": NONNEG,
    "outer_gain": NONNEG,
    "preview_track_m": NONNEG,
    "design_cycle_s": Bounds(1e-4, 0.1),
    "start_sigma_factor": Bounds(1.0, 1e3),
    "weigh_s": NONNEG,
    "stiffness_s": NONNEG,
}
"""Rules of the ``[observer]`` keys (:func:`service.params.check_fields`); the gain
triples, the noise figures and ``max_gap_s`` must be > 0."""
FORMS = ("model", "noise-aware")
"""Values of ``observer.form``: MODEL.md §5's observer, or the noise-aware one."""


@dataclass(frozen=True)
class ObserverGains:
    """Gains and filter constants per kind of coordinate (wheel, heave, roll).

    form: ``"model"`` (MODEL.md §5, :func:`smo_cycle`) or ``"noise-aware"``
    (:func:`na_cycle`, gains from :func:`noise_aware_design`).

    Model form: h1 [m/s | rad/s], eps1 [m | rad], tau1 [s]; h2 [m/s² | rad/s²],
    eps2 [m/s | rad/s], tau2 [s]; substeps per nominal 10 ms sensor cycle [-] (a
    longer cycle gets proportionally more, so a sub-step is never longer than
    10 ms / substeps); road_bw: bandwidth of the road states [rad/s] (0: no road
    model, f without tyre terms as in MODEL.md).

    Noise-aware form (the design of :func:`noise_aware_design`): na_substeps, RK4
    sub-steps of the prediction per nominal cycle [-]; level_noise_m,
    heave_noise_m [m], roll_noise_rad [rad]: white-noise σ of the measurements
    (CAN.md / sim's SensorSpec: 0.2 mm, 0.5 mm, 0.02°); level_resolution_m: the
    level signals' quantisation step [m] (DBC: 0.05 mm; adds step²/12 to the
    variance); accel_noise: σ of the unmodelled acceleration per kind [m/s²,
    m/s², rad/s²], white over one nominal cycle; road_gd0_min_m3, road_gd0_max_m3:
    the range of ISO 8608 Gd(n0) designed for [m³] (MODEL.md §7; 16e-6 and 1024e-6:
    the class A and D means) and speed_min_m_s, speed_max_m_s the range of speeds
    [m/s]: the road input is Gd(n0)·V, and :data:`N_GRID` designs span it
    log-spaced, from the smoothest road at the lowest speed to the roughest at the
    highest (a maximum below the minimum: one design); adapt_s: the time constant
    of the innovation mean square that selects among them [s]; road_cutoff_n: the
    corner of the road slope's Gauss–Markov spectrum [cycle/m] (correlation time
    1/(2π·n·V) at the range's geometric-mean speed V); layer_sigmas:
    the boundary layer's half-width per measured coordinate in σ of its
    steady-state innovation [-]; outer_gain: the sign injection outside the layer,
    in layer widths [-] (0: none, a plain Kalman correction); heave_walk [m/s²/√s],
    roll_walk [rad/s²/√s]: the random walks of the unknown heave and roll
    accelerations (a payload, a roll moment the nominal model does not know);
    preview: the wheelbase preview of the rear groups' road (:mod:`service.preview`),
    preview_track_m: the RMS difference between the road under a rear wheel and the
    steer wheel's at the same distance [m] (track offsets, twin tyres; not a
    speed-scale error), preview_offset_walk: the random walk of the offset between them [m/√s];
    design_cycle_s: the sample period the designs are made for [s] (the bus's 10 ms;
    the sensor-rate study sets its own); start_sigma_factor: the uncertainty of a
    start (or restart) from the measurement, in σ of the steady state [-]: the first
    N_START cycles, within converge_s, use the Kalman filter's own transient gains
    from it (:func:`start_gains`); weigh_s: the time constant of the onboard weighing
    that scales the roll-centre load transfer by the sprung mass the levels show [s]
    (0: the file's mass; :func:`weighing_table`); stiffness_s: the time constant of
    the onboard identification of the spring rate from the body's heave [s] (0: the
    file's rates; off without the weighing, whose mass it needs;
    :mod:`service.stiffness`).

    Both: converge_s, time after a reset before the estimate is reported valid
    [s]; max_gap_s: a cycle longer than this [s] restarts the observer from the
    measurement (> 0).
    """

    h1: tuple[float, float, float] = (1.2, 0.16, 0.08)
    eps1: tuple[float, float, float] = (0.002, 0.002, 0.001)
    tau1: tuple[float, float, float] = (0.004, 0.002, 0.002)
    h2: tuple[float, float, float] = (180.0, 1.6, 0.8)
    eps2: tuple[float, float, float] = (1.2, 0.08, 0.04)
    tau2: tuple[float, float, float] = (0.004, 0.002, 0.002)
    substeps: int = 10
    converge_s: float = 0.5
    road_bw: float = 2.0
    max_gap_s: float = 0.25
    na_substeps: int = 2
    level_noise_m: float = 0.2e-3
    heave_noise_m: float = 0.5e-3
    roll_noise_rad: float = 3.4907e-4
    level_resolution_m: float = 0.05e-3
    accel_noise: tuple[float, float, float] = (2.0, 0.3, 0.1)
    road_gd0_min_m3: float = 16e-6
    road_gd0_max_m3: float = 1024e-6
    speed_min_m_s: float = 8.0
    speed_max_m_s: float = 30.0
    adapt_s: float = 2.0
    road_cutoff_n: float = 3.0
    layer_sigmas: float = 4.0
    outer_gain: float = 0.25
    heave_walk: float = 0.05
    roll_walk: float = 0.02
    preview_track_m: float = 1.0e-3
    preview_offset_walk: float = 0.2e-3
    design_cycle_s: float = NOMINAL_CYCLE_S
    start_sigma_factor: float = 10.0
    weigh_s: float = 10.0
    stiffness_s: float = 30.0
    preview: bool = True
    form: str = "model"

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ConfigError(
                f"key 'observer.form' must be one of {', '.join(FORMS)}, got {self.form!r}"
            )
        if not isinstance(self.preview, bool):
            raise ConfigError(f"key 'observer.preview' must be true or false, got {self.preview!r}")
        numbers = _ObserverNumbers(
            **{f.name: getattr(self, f.name) for f in fields(_ObserverNumbers)}
        )
        check_fields(numbers, "observer.", _GAIN_RULES, item_names=_KINDS)

    @classmethod
    def from_table(cls, table: dict[str, Any], src: str = "[observer]") -> ObserverGains:
        """Gains from the vehicle TOML's ``[observer]`` table (missing keys: defaults)."""
        return table_to_dataclass(cls, table, "observer.", src)

    @property
    def noise_aware(self) -> bool:
        """The noise-aware form is configured."""
        return self.form == "noise-aware"

    @property
    def level_var_m2(self) -> float:
        """Variance of a level reading: white noise and quantisation (step²/12) [m²]."""
        return self.level_noise_m**2 + self.level_resolution_m**2 / 12

    @property
    def cycle_substeps(self) -> int:
        """Sub-steps per nominal cycle of the configured form [-]."""
        return self.na_substeps if self.noise_aware else self.substeps

    def substeps_for(self, dt: float) -> int:
        """Sub-steps for a cycle of dt [s]: :attr:`cycle_substeps` per nominal cycle, at
        least that many (so a sub-step is at most 10 ms / cycle_substeps long)."""
        return int(substeps_for(dt, self.cycle_substeps))

    def rows(self, name: str) -> np.ndarray:
        """The gain ``name`` expanded to the eight coordinates (8,)."""
        return np.asarray(getattr(self, name), float)[_ROW_KIND]


_ObserverNumbers = make_dataclass(
    "_ObserverNumbers",
    [
        (f.name, f.type, field(default=f.default))
        for f in fields(ObserverGains)
        if f.name not in ("form", "preview")
    ],
    frozen=True,
)
"""The numeric keys of :class:`ObserverGains` (what :func:`check_fields` checks)."""


@njit(cache=True, inline="always")
def _sat(x: float) -> float:
    return -1.0 if x < -1.0 else (1.0 if x > 1.0 else x)


@njit(cache=True, inline="always")
def _tyre_springs(
    y: np.ndarray, sth: float, ur: np.ndarray, ay: float, on: bool, w: np.ndarray, dft: np.ndarray
) -> None:
    """The road model's tyre force deviations ΔFt_i = kt_i·(û_r,i − z_w,i) [N] (6,),
    clipped where the wheel would lift (Fn ≥ 0), from the measured y (sth = sin θ);
    zero when off."""
    for i in range(N_WHEELS):
        if not on:
            dft[i] = 0.0
            continue
        f = tyre_force(w, i, ay, wheel_height(w, i, y, sth), 0.0, ur[i], 0.0)
        dft[i] = (f if f > 0.0 else 0.0) - (w[i, FC] + w[i, S] * w[i, GEO] * ay)


@njit(cache=True)
def smo_cycle(
    x1: np.ndarray,
    x2: np.ndarray,
    s1: np.ndarray,
    v2: np.ndarray,
    ur: np.ndarray,
    y0: np.ndarray,
    y1: np.ndarray,
    am0: float,
    am1: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    road_bw: float,
    w: np.ndarray,
    sc: np.ndarray,
    f: np.ndarray,
    fs: np.ndarray,
) -> None:
    """One sensor cycle of length dt [s] in n_sub sub-steps, state updated in place.

    x1, x2 (8,): estimates of q, q̇; s1 (8,): filtered sat of step 1; v2 (8,):
    filtered injection of step 2 (the equivalent output injection) [m/s², rad/s²];
    ur (≥ 6,): the road states û_r [m]; y0, y1 (8,): measurements at the start and end
    of the cycle; am0, am1: lateral specific force there [m/s²]; g (6, 8): rows h1,
    eps1, tau1, h2, eps2, tau2; road_bw [rad/s] (0: no road model); f (8,): out, the
    known accelerations at the end; fs (6,): out, F̂s [N].
    """
    ts = dt / n_sub
    on = road_bw > 0.0
    y = np.empty(N_DOF)
    x2t = np.empty(N_DOF)
    sat1 = np.empty(N_DOF)
    dft = np.empty(N_WHEELS)
    for k in range(n_sub):
        a = (k + 1.0) / n_sub
        for j in range(N_DOF):
            y[j] = y0[j] + a * (y1[j] - y0[j])
            sat1[j] = _sat((y[j] - x1[j]) / g[1, j])
            s1[j] += ts / g[2, j] * (sat1[j] - s1[j])
            x2t[j] = x2[j] + g[0, j] * s1[j]
        am = am0 + a * (am1 - am0)
        sth, cth = np.sin(y[ITH]), np.cos(y[ITH])
        _tyre_springs(y, sth, ur, (am - sc[G] * sth) / cth, on, w, dft)
        assemble_accelerations(y, x2t, dft, sc[MSHR] * am, w, sc, f, fs)
        for j in range(N_DOF):
            inj = g[3, j] * _sat((x2t[j] - x2[j]) / g[4, j])
            v2[j] += ts / g[5, j] * (inj - v2[j])
            x1[j] += ts * (x2[j] + g[0, j] * sat1[j])
            x2[j] += ts * (f[j] + inj)
        if on:  # the road follows the wheel's unexplained acceleration, mu·v/kt
            for i in range(N_WHEELS):
                ur[i] += ts * road_bw * w[i, MU] / w[i, KT] * wheel_rate(w, i, v2, cth)


@njit(cache=True)
def smo_outputs(
    q: np.ndarray,
    v2: np.ndarray,
    dft: np.ndarray,
    ay: float,
    w: np.ndarray,
    fn: np.ndarray,
    u: np.ndarray,
    axles: np.ndarray,
) -> float:
    """F̂n (6,) [N], û (6,) [m] and LTR per group (3,) from the measured q, the road
    model's tyre forces dft (6,) [N] and the equivalent injection v2; returns the
    vehicle LTR [-] (MODEL.md §5)."""
    th = q[ITH]
    sth, cth = np.sin(th), np.cos(th)
    for i in range(N_WHEELS):
        geo = w[i, S] * w[i, GEO] * ay
        f = w[i, FC] + geo + dft[i] + w[i, MU] * wheel_rate(w, i, v2, cth)
        fn[i] = 0.0 if f < 0.0 else f  # NaN stays NaN
        u[i] = wheel_height(w, i, q, sth) + (fn[i] - w[i, FC] - geo) / w[i, KT]
    return ltr_into(fn, axles)


# The noise-aware form: its linear state [q (8), q̇ (8), u_r (6), u̇_r (6), d (2)] (d: the
# unknown accelerations of heave and roll), with the wheelbase preview four offsets b
# more, and the rows of its gain table (na_cycle's g).
_NA_U, _NA_S, _NA_D = 2 * N_DOF, 2 * N_DOF + N_WHEELS, 2 * N_DOF + 2 * N_WHEELS
N_NA = _NA_D + 2
N_NA_PV = N_NA + N_PREVIEW
"""States of the preview design: the 30 of the form and the offsets b (4,) [m]."""
NA_COLS = N_DOF + N_PREVIEW
"""Columns of the gain table: the eight measured coordinates, then the four previewed
roads (:mod:`service.preview`)."""
NA_KNP = N_NA_PV
NA_KLAG = NA_KNP + N_NA
NA_EPS = NA_KLAG + 2 * PV_LAG
NA_RHO, NA_WC = NA_EPS + 1, NA_EPS + 2
"""Rows of one design in the gain table: K with the preview (rows 0..33, 12 columns),
K without it (:data:`NA_KNP`, 30 rows, 8 columns), the steer road smoother's lag rows
(:data:`NA_KLAG`, 2·PV_LAG rows, 8 columns), the layer half-widths ε (8,) [m, m, rad],
the outer sign amplitudes ρ (8,) (same units) and, in its first entry, the road slope's
corner frequency ω_c [rad/s]."""
NA_BLOCK = NA_WC + 1
"""Rows of one design in the gain table."""
N_GRID = N_DOF
"""Designs per gain table (road input Gd(n0)·V log-spaced over its range)."""
NA_S2, NA_ADAPT, NA_X = N_GRID * NA_BLOCK, N_GRID * NA_BLOCK + 1, N_GRID * NA_BLOCK + 2
"""Rows of the gain table after the designs: the innovation variance of the steer
levels per design (N_GRID,) [m²]; adapt_s, converge_s [s] and the preview switch (1/0)
in its first three entries; each wheel's distance behind the steer axle x_m (6,) [m]."""
N_START = 50
"""Cycles of the start-up gains (the Kalman filter's own transient from an uncertain
start, :func:`start_gains`), at most converge_s."""
NA_W = N_GRID * NA_BLOCK + 3
"""Row of the onboard weighing (:func:`weighing_table`, :func:`_onboard_table`): per
wheel the sprung part of the roll-centre transfer coefficient Ms_j·h_rc/T_j [kg]
(columns 0..5), the sprung mass change per metre of the axle group's mean level,
−2·ks_j/g [kg/m] (columns 6..11); the sprung mass Ms_j [kg] in NA_W + 1 (columns
0..5) and, in its column 6, 1/weigh_s [1/s] (0: no weighing)."""
NA_KS = N_GRID * NA_BLOCK + 5
"""Rows of the spring rate's identification (:func:`service.stiffness.stiffness_table`)."""
NA_START = NA_KS + N_TABLE_ROWS
"""First row of the start-up gains: N_START blocks of N_NA rows (8 columns)."""
N_NA_ROWS = NA_START + N_START * N_NA
_N0 = 0.1
"""ISO 8608's reference spatial frequency n0 [cycle/m]."""
_STEER = slice(0, 2)
"""The steer wheels, whose innovations select the design (the preview leaves them
alone)."""


def _linear_model(m: ModelArrays, wc: float) -> np.ndarray:
    """The continuous-time system matrix (30, 30) of [q, q̇, u_r, u̇_r, d] at rest (a_y =
    0): the nominal accelerations linearised by central differences of
    :func:`service.model.accelerations_reference`, the body accelerations d entering
    as in :func:`_add_body_accel`, u_r' = u̇_r, u̇_r' = −ω_c·u̇_r, d' = 0."""
    a = np.zeros((N_NA, N_NA))
    a[:N_DOF, N_DOF:_NA_U] = np.eye(N_DOF)
    a[_NA_U:_NA_S, _NA_S:_NA_D] = np.eye(N_WHEELS)
    a[_NA_S:_NA_D, _NA_S:_NA_D] = -wc * np.eye(N_WHEELS)
    zero_ud = np.zeros(N_WHEELS)
    h = 1e-6
    for c in range(_NA_S):
        d = np.zeros(_NA_S)
        d[c] = h
        fp, _ = accelerations_reference(d[:8], d[8:16], d[16:], zero_ud, 0.0, m)
        fm, _ = accelerations_reference(-d[:8], -d[8:16], -d[16:], zero_ud, 0.0, m)
        a[N_DOF:_NA_U, c] = (fp - fm) / (2 * h)
    a[N_DOF : N_DOF + N_WHEELS, _NA_D] = 1.0
    a[N_DOF : N_DOF + N_WHEELS, _NA_D + 1] = m.wheel[:, Y]
    a[N_DOF + IZ, _NA_D] = 1.0
    a[N_DOF + ITH, _NA_D + 1] = 1.0
    return a


def road_inputs(gains: ObserverGains) -> np.ndarray:
    """The road inputs Gd(n0)·V (N_GRID,) [m³/s] of the designs, log-spaced from the
    smoothest road at the lowest speed to the roughest at the highest."""
    lo = gains.road_gd0_min_m3 * gains.speed_min_m_s
    hi = gains.road_gd0_max_m3 * gains.speed_max_m_s
    return np.geomspace(lo, max(lo, hi), N_GRID)


def corner_frequency(gains: ObserverGains) -> float:
    """ω_c = 2π·road_cutoff_n·V at the geometric-mean speed of the range [rad/s]."""
    return 2 * math.pi * gains.road_cutoff_n * math.sqrt(gains.speed_min_m_s * gains.speed_max_m_s)


def _design_model(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The discrete design model of :func:`noise_aware_design` over dt [s]: Φ (30, 30),
    the process noise Qd (30, 30) (Van Loan), C (8, 30) and the measurement noise R
    (8, 8)."""
    wc = corner_frequency(gains)
    a = _linear_model(m, wc)
    qc = np.zeros((N_NA, N_NA))
    sa = np.asarray(gains.accel_noise, float)[_ROW_KIND]
    qc[N_DOF:_NA_U, N_DOF:_NA_U] = np.diag(sa**2 * NOMINAL_CYCLE_S)
    slope_psd = (2 * math.pi * _N0) ** 2 * road_input  # one-sided [m²/s]
    qc[_NA_S:_NA_D, _NA_S:_NA_D] = wc**2 * slope_psd / 2 * np.eye(N_WHEELS)
    qc[_NA_D:, _NA_D:] = np.diag([gains.heave_walk**2, gains.roll_walk**2])
    vl = scipy.linalg.expm(np.block([[-a, qc], [np.zeros_like(a), a.T]]) * dt)
    phi = vl[N_NA:, N_NA:].T
    qd = phi @ vl[:N_NA, N_NA:]
    c = np.zeros((N_DOF, N_NA))
    c[:, :N_DOF] = np.eye(N_DOF)
    r = np.diag([gains.level_var_m2] * N_WHEELS + [gains.heave_noise_m**2, gains.roll_noise_rad**2])
    return phi, (qd + qd.T) / 2, c, r


def filter_riccati(
    phi: np.ndarray, c: np.ndarray, q: np.ndarray, r: np.ndarray, iterations: int = 64
) -> np.ndarray:
    """The a priori steady-state covariance P of the filter x⁺ = Φx + w, y = Cx + v
    (the discrete algebraic Riccati equation P = Φ(P − PCᵀ(CPCᵀ + R)⁻¹CP)Φᵀ + Q, what
    ``scipy.linalg.solve_discrete_are(Φᵀ, Cᵀ, Q, R)`` solves) by the structured
    doubling algorithm (quadratic convergence; it also solves the preview designs,
    whose ill-conditioned pencil scipy's QZ reordering refuses). Raises
    :class:`~service.errors.ConfigError` if it does not converge."""
    a, h = phi.T.copy(), q.copy()
    gm = c.T @ np.linalg.solve(r, c)
    eye = np.eye(len(phi))
    for _ in range(iterations):
        w = eye + gm @ h
        wa, wg = np.linalg.solve(w, a), np.linalg.solve(w, gm)
        gm = gm + a @ wg @ a.T
        h = h + a.T @ h @ wa
        a = a @ wa
        if np.abs(a).max() < 1e-13:
            break
    p = (h + h.T) / 2
    s = c @ p @ c.T + r
    residual = phi @ (p - p @ c.T @ np.linalg.solve(s, c @ p)) @ phi.T + q - p
    if not (np.isfinite(p).all() and np.abs(residual).max() <= 1e-8 * max(np.abs(p).max(), 1e-30)):
        raise ConfigError(
            "observer: no steady-state Kalman design (the Riccati iteration did not converge)"
        )
    return p


def noise_aware_design(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float = NOMINAL_CYCLE_S
) -> tuple[np.ndarray, np.ndarray]:
    """The steady-state Kalman gain of the noise-aware form for one road input, from
    the parameters and the sensor figures of ``gains`` (no tuning per scenario).

    The design model: the nominal model linearised at rest (:func:`_linear_model`)
    with a road state per wheel whose slope is Gauss–Markov, u̇_r' = −ω_c·u̇_r + w,
    w white with the intensity that gives ISO 8608's flat slope spectrum below the
    corner, G_u̇(f) = (2π·n0)²·Gd(n0)·V (one-sided), for road_input = Gd(n0)·V
    [m³/s] (ω_c: :func:`corner_frequency`); white unmodelled accelerations of
    σ = accel_noise per kind over one cycle on the q̇ rows; random-walk unknown
    accelerations of heave and roll (heave_walk, roll_walk: a payload, a roll moment the nominal
    model does not know); y = q with the sensors' white noise (plus the level
    quantisation, step²/12). Discretised exactly over dt [s] (Van Loan), the a
    priori covariance from the discrete algebraic Riccati equation (scipy's solver, or
    :func:`filter_riccati` where scipy's reordering refuses the pencil). Returns K
    (30, 8), the correction of the state by the innovation y − q̂⁻, and σ of each
    innovation (8,) [m, m, rad]. Raises :class:`~service.errors.ConfigError` if the
    design has no stabilising solution.
    """
    phi, qd, c, r = _design_model(m, gains, road_input, dt)
    try:
        p = scipy.linalg.solve_discrete_are(phi.T, c.T, qd, r)
    except (np.linalg.LinAlgError, ValueError):
        # scipy's QZ reordering refuses some ill-conditioned pencils (scipy 1.17 on the
        # mismatch table's vehicles): the structured doubling solves the same equation
        p = filter_riccati(phi, c, qd, r)
    s = c @ p @ c.T + r
    k = p @ c.T @ np.linalg.inv(s)
    return k, np.sqrt(np.diag(s))


def preview_design(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float = NOMINAL_CYCLE_S
) -> tuple[np.ndarray, np.ndarray, float]:
    """The wheelbase preview's part of the design for one road input
    (:mod:`service.preview`), on :func:`noise_aware_design`'s model.

    The steer road's fixed-lag smoother: the state augmented by PV_LAG delayed copies
    of the two steer road states (lag_1(k+1) = û_r(k), lag_j(k+1) = lag_j−1(k)); its
    steady-state gain's lag rows K_lag (2·PV_LAG, 8) correct them by each cycle's level
    innovations, and its a posteriori variance at the full lag is the smoothed steer
    road's. The preview measurement of a rear road, p_i = u_r,i − b_i + v, has that
    variance plus preview_track_m² (white v), through an offset b_i per rear wheel,
    a random walk of preview_offset_walk [m/√s]. Returns K_lag, the gain with the
    preview K_pv (34, 12) (columns: the eight measured coordinates, then the four
    previews; rows: the 30 states and the offsets) and the preview's σ [m].
    """
    phi, qd, c, r = _design_model(m, gains, road_input, dt)
    n_lag = 2 * PV_LAG
    n1 = N_NA + n_lag
    f1 = np.zeros((n1, n1))
    f1[:N_NA, :N_NA] = phi
    f1[N_NA : N_NA + 2, _NA_U : _NA_U + 2] = np.eye(2)
    for j in range(1, PV_LAG):
        f1[N_NA + 2 * j : N_NA + 2 * j + 2, N_NA + 2 * j - 2 : N_NA + 2 * j] = np.eye(2)
    q1 = np.zeros((n1, n1))
    q1[:N_NA, :N_NA] = qd
    c1 = np.zeros((N_DOF, n1))
    c1[:, :N_NA] = c
    p1 = filter_riccati(f1, c1, q1, r)
    s1 = c1 @ p1 @ c1.T + r
    k1 = p1 @ c1.T @ np.linalg.inv(s1)
    post = np.diag(p1 - k1 @ s1 @ k1.T)
    sigma_p = math.sqrt(float(np.mean(post[n1 - 2 :])) + gains.preview_track_m**2)
    f2 = np.eye(N_NA_PV)
    f2[:N_NA, :N_NA] = phi
    q2 = np.zeros((N_NA_PV, N_NA_PV))
    q2[:N_NA, :N_NA] = qd
    q2[N_NA:, N_NA:] = gains.preview_offset_walk**2 * dt * np.eye(N_PREVIEW)
    c2 = np.zeros((NA_COLS, N_NA_PV))
    c2[:N_DOF, :N_NA] = c
    for j in range(N_PREVIEW):
        c2[N_DOF + j, _NA_U + 2 + j] = 1.0
        c2[N_DOF + j, N_NA + j] = -1.0
    r2 = scipy.linalg.block_diag(r, sigma_p**2 * np.eye(N_PREVIEW))
    p2 = filter_riccati(f2, c2, q2, r2)
    k2 = p2 @ c2.T @ np.linalg.inv(c2 @ p2 @ c2.T + r2)
    return k1[N_NA:], k2, sigma_p


def start_gains(
    m: ModelArrays, gains: ObserverGains, road_input: float, dt: float = NOMINAL_CYCLE_S
) -> np.ndarray:
    """The gains K_k (N_START, 30, 8) of the first cycles after a start, for one road
    input: the time-varying Kalman filter of :func:`noise_aware_design`'s model from
    an a priori covariance start_sigma_factor² × the steady state's (a state known
    only as well as a measurement and a guess of the rates), P_k+1 = Φ(P_k −
    K_k·C·P_k)Φᵀ + Q; they fall to the steady-state gain as P_k does, so a wrong start
    converges at the transient's rate instead of the steady filter's."""
    phi, qd, c, r = _design_model(m, gains, road_input, dt)
    p = gains.start_sigma_factor**2 * filter_riccati(phi, c, qd, r)
    out = np.empty((N_START, N_NA, N_DOF))
    for k in range(N_START):
        s = c @ p @ c.T + r
        out[k] = p @ c.T @ np.linalg.inv(s)
        p = phi @ (p - out[k] @ c @ p) @ phi.T + qd
        p = (p + p.T) / 2
    return out


def wheel_offsets(vehicle: Vehicle) -> np.ndarray:
    """Each wheel's distance behind the steer axle x_m (6,) [m] (the road delay)."""
    return np.array([ax.x_m for ax in vehicle.axles for _ in (0, 1)], float)


def weighing_table(vehicle: Vehicle, gains: ObserverGains) -> np.ndarray:
    """The onboard weighing's rows (2, 12) of the gain table (:data:`NA_W`).

    The level sensors read the suspension relative to the parameter file's ride height,
    so an axle group's static mean level δ_j [m] is a sprung mass change ΔMs_j =
    −2·ks_j·δ_j/g (the air-suspension weighing of trucks). The load transferred through
    the roll centre, (Ms_j·h_rc + mu_j·r_w)/T_j·a_y, is the one part of the lateral
    load transfer no sensor sees (the springs' part shows in the levels): with the
    sprung mass off, it is off by as much (the mismatch table's sprung-mass rows). So
    its sprung part is scaled by (Ms_j + ΔMs_j)/Ms_j. Rows: per wheel Ms_j·h_rc/T_j
    [kg], −2·ks_j/g [kg/m]; then per wheel Ms_j [kg] and 1/weigh_s [1/s] (0: off)."""
    t = np.zeros((2, NA_COLS))
    for j, ax in enumerate(vehicle.axles):
        for i in (2 * j, 2 * j + 1):
            t[0, i] = ax.sprung_kg * vehicle.h_rc / ax.track_m
            t[0, N_WHEELS + i] = -2.0 * ax.ks / vehicle.g
            t[1, i] = ax.sprung_kg
    t[1, N_WHEELS] = 1.0 / gains.weigh_s if gains.weigh_s > 0 else 0.0
    return t


def na_gain_table(
    m: ModelArrays,
    gains: ObserverGains,
    x_m: np.ndarray,
    weighing: np.ndarray | None = None,
    stiffness: np.ndarray | None = None,
) -> np.ndarray:
    """The packed gain table (N_NA_ROWS, 12) of :func:`na_step` for wheels x_m (6,) [m]
    behind the steer axle (:func:`wheel_offsets`): per design of
    :func:`road_inputs` a block of :data:`NA_BLOCK` rows, K with the preview (rows
    0..33), K without it (:data:`NA_KNP`), the steer smoother's lag rows
    (:data:`NA_KLAG`), the layer half-widths ε = layer_sigmas·σ_innovation, the outer
    amplitudes ρ = outer_gain·ε, ω_c [rad/s] (:data:`NA_EPS`, :data:`NA_RHO`,
    :data:`NA_WC` within the block); then the innovation variance of the steer levels
    per design (:data:`NA_S2`), adapt_s, converge_s and the preview switch
    (:data:`NA_ADAPT`), the wheels' x_m (:data:`NA_X`), the weighing rows
    (:func:`weighing_table`, zero: none), the spring rate's identification
    (:func:`service.stiffness.stiffness_table`, :data:`NA_KS`, zero: none) and the
    start-up gains of the middle design, the one of the first cycles
    (:data:`NA_START`)."""
    g = np.zeros((N_NA_ROWS, NA_COLS))
    for b, road in enumerate(road_inputs(gains)):
        k, sigma = noise_aware_design(m, gains, float(road), gains.design_cycle_s)
        block = g[b * NA_BLOCK : (b + 1) * NA_BLOCK]
        block[NA_KNP : NA_KNP + N_NA, :N_DOF] = k
        if gains.preview:
            k_lag, k_pv, _ = preview_design(m, gains, float(road), gains.design_cycle_s)
            block[:N_NA_PV] = k_pv
            block[NA_KLAG : NA_KLAG + 2 * PV_LAG, :N_DOF] = k_lag
        block[NA_EPS, :N_DOF] = gains.layer_sigmas * sigma
        block[NA_RHO, :N_DOF] = gains.outer_gain * block[NA_EPS, :N_DOF]
        block[NA_WC, 0] = corner_frequency(gains)
        g[NA_S2, b] = np.mean(sigma[_STEER] ** 2)
    g[NA_ADAPT, 0] = gains.adapt_s
    g[NA_ADAPT, 1] = gains.converge_s
    g[NA_ADAPT, 2] = 1.0 if gains.preview else 0.0
    g[NA_X, :N_WHEELS] = x_m
    if weighing is not None:
        g[NA_W : NA_W + 2] = weighing
    if stiffness is not None:
        g[NA_KS : NA_KS + N_TABLE_ROWS] = stiffness
    middle = float(road_inputs(gains)[N_GRID // 2])  # the design of the first cycles
    start = start_gains(m, gains, middle, gains.design_cycle_s)
    g[NA_START:, :N_DOF] = start.reshape(N_START * N_NA, N_DOF)
    return g


@njit(cache=True)
def _add_body_accel(qdd: np.ndarray, d: np.ndarray, th: float, w: np.ndarray) -> None:
    """Unknown heave and roll accelerations d[IZ], d[ITH] [m/s², rad/s²] added to q̈ (8,) in
    place: z̈ += d_z, θ̈ += d_θ, and so q̈_i += d_z + y_i·cos θ·d_θ (the wheels do not
    feel them directly, z_w,i = z + y_i·sin θ − q_i)."""
    cth = np.cos(th)
    for i in range(N_WHEELS):
        qdd[i] += d[IZ] + w[i, Y] * cth * d[ITH]
    qdd[IZ] += d[IZ]
    qdd[ITH] += d[ITH]


@njit(cache=True)
def _na_accel(
    q: np.ndarray,
    qd: np.ndarray,
    u: np.ndarray,
    ud: np.ndarray,
    ay: float,
    d: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    qdd: np.ndarray,
    fn: np.ndarray,
) -> None:
    """The noise-aware form's accelerations: :func:`service.model.derivatives` plus the
    body accelerations d (:func:`_add_body_accel`); writes qdd (8,) and fn (6,) [N]."""
    derivatives(q, qd, u, ud, ay, w, sc, qdd, fn)
    _add_body_accel(qdd, d, q[ITH], w)


@njit(cache=True)
def na_cycle(
    x1: np.ndarray,
    x2: np.ndarray,
    ur: np.ndarray,
    sr: np.ndarray,
    d: np.ndarray,
    b: np.ndarray,
    y: np.ndarray,
    yp: np.ndarray,
    start: bool,
    am0: float,
    am1: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    f: np.ndarray,
    fn: np.ndarray,
    phi: np.ndarray,
) -> float:
    """One sensor cycle of the noise-aware form, state updated in place.

    x1, x2 (8,): q̂, q̂̇; ur, sr (≥ 6,): road states û_r [m] and their slopes [m/s];
    d (8,): entries 6, 7 the unknown heave and roll accelerations [m/s², rad/s²]
    (held over the cycle; the others unused); b (4,): the preview offsets [m]; y (8,):
    the measurement at the end of the cycle (a non-finite entry: no correction from
    it); yp (4,): the previewed road under wheels 2..5 [m] (:mod:`service.preview`;
    any NaN: no preview this cycle); am0, am1: lateral specific force at the start
    and end [m/s²]; g (NA_BLOCK, 12): one design's block of :func:`na_gain_table`.
    Prediction: the nominal model (:func:`_na_accel`: tyre springs on û_r,
    lift-off) in n_sub RK4 sub-steps with the road moving along its Gauss–Markov
    slope and a_y from the specific force interpolated across the cycle (θ of the
    sub-step's start); correction at the sample instant: the state moves by
    K·φ(y − q̂), φ(e) = e inside the boundary layer |e| ≤ ε, e + ρ·sign(e) outside
    (the sliding mode injection), with the preview by the preview design's K on
    [φ, yp − (û_r,rear − b)] (the offsets corrected too), without it by the 30-state
    K. Writes f (8,), the accelerations, and fn (6,), the wheel loads [N], of the
    corrected state, and phi (8,), the injected φ (0 where y is missing); returns the
    mean square of the steer level innovations y_i − q̂⁻_i that were measured and
    inside the layer [m²] (NaN: none; what is outside is the reaching phase, not the
    noise and the road).
    """
    ts = dt / n_sub
    wc = g[NA_WC, 0]
    decay = math.exp(-wc * ts)
    decay_mid = math.exp(-wc * ts / 2)
    ks = np.empty((4, N_DOF))
    vs = np.empty((4, N_DOF))
    qs = np.empty(N_DOF)
    u_mid, s_mid = np.empty(N_WHEELS), np.empty(N_WHEELS)
    u_end, s_end = np.empty(N_WHEELS), np.empty(N_WHEELS)
    for k in range(n_sub):
        th = x1[ITH]
        ay0 = centripetal_ay(am0 + k / n_sub * (am1 - am0), th, sc[G])
        ay_mid = centripetal_ay(am0 + (k + 0.5) / n_sub * (am1 - am0), th, sc[G])
        ay1 = centripetal_ay(am0 + (k + 1.0) / n_sub * (am1 - am0), th, sc[G])
        for i in range(N_WHEELS):
            u_mid[i] = ur[i] + sr[i] * (1.0 - decay_mid) / wc
            s_mid[i] = sr[i] * decay_mid
            u_end[i] = ur[i] + sr[i] * (1.0 - decay) / wc
            s_end[i] = sr[i] * decay
        # classical RK4: stages at the start, twice at the midpoint, at the end
        for j in range(N_DOF):
            vs[0, j] = x2[j]
        _na_accel(x1, x2, ur, sr, ay0, d, w, sc, ks[0], fn)
        for st in range(1, 4):
            c = 0.5 * ts if st < 3 else ts
            for j in range(N_DOF):
                qs[j] = x1[j] + c * vs[st - 1, j]
                vs[st, j] = x2[j] + c * ks[st - 1, j]
            if st < 3:
                _na_accel(qs, vs[st], u_mid, s_mid, ay_mid, d, w, sc, ks[st], fn)
            else:
                _na_accel(qs, vs[st], u_end, s_end, ay1, d, w, sc, ks[st], fn)
        for j in range(N_DOF):
            x1[j] += ts / 6.0 * (vs[0, j] + 2.0 * vs[1, j] + 2.0 * vs[2, j] + vs[3, j])
            x2[j] += ts / 6.0 * (ks[0, j] + 2.0 * ks[1, j] + 2.0 * ks[2, j] + ks[3, j])
        for i in range(N_WHEELS):
            ur[i] = u_end[i]
            sr[i] = s_end[i]
    sq, n_sq = 0.0, 0
    for j in range(N_DOF):
        phi[j] = 0.0
        if np.isfinite(y[j]):
            e = y[j] - x1[j]
            eps, rho = g[NA_EPS, j], g[NA_RHO, j]
            phi[j] = e if abs(e) <= eps else e + (rho if e > 0.0 else -rho)
            if j < 2 and abs(e) <= eps:  # the steer levels: the design's selector
                sq += e * e
                n_sq += 1
    use_pv = True
    for r in range(N_PREVIEW):
        if not np.isfinite(yp[r]):
            use_pv = False
    inn = np.empty(NA_COLS)
    for j in range(N_DOF):
        inn[j] = phi[j]
    n_rows, n_cols, row0 = N_NA, N_DOF, NA_KNP
    if use_pv:
        for r in range(N_PREVIEW):  # both corrections from the predicted state
            if start:
                b[r] = ur[2 + r] - yp[r]
            inn[N_DOF + r] = yp[r] - (ur[2 + r] - b[r])
        n_rows, n_cols, row0 = N_NA_PV, NA_COLS, 0
    for r in range(n_rows):
        dx = 0.0
        for j in range(n_cols):
            dx += g[row0 + r, j] * inn[j]
        if r < N_DOF:
            x1[r] += dx
        elif r < _NA_U:
            x2[r - N_DOF] += dx
        elif r < _NA_S:
            ur[r - _NA_U] += dx
        elif r < _NA_D:
            sr[r - _NA_S] += dx
        elif r < N_NA:
            d[IZ + r - _NA_D] += dx
        else:
            b[r - N_NA] += dx
    _na_accel(x1, x2, ur, sr, centripetal_ay(am1, x1[ITH], sc[G]), d, w, sc, f, fn)
    return sq / n_sq if n_sq > 0 else np.nan


# Rows of the packed observer state and slices of the packed outputs.
X1, X2, S1, V2, YP, UR, WM, SID = range(8)
N_ST = SID + -(-SID_SIZE // N_DOF)
"""Rows of the packed observer state (the last ones only the noise-aware form's: WM
the slow mean level of each axle group, entries 0..2 [m], and in entry 3 whether it
has started; from SID on the spring rate's identifier, :mod:`service.stiffness`)."""
OUT_QD, OUT_QDD, OUT_FN, OUT_U, OUT_LTR, OUT_Q = 0, 8, 16, 22, 28, 31
"""Offsets of the packed estimate (N_OUT,) of a cycle: q̂̇, q̂̈ (8 each), F̂n, û (6 each),
the LTR per axle group (3), q (8, the measurement in force)."""
N_OUT = OUT_Q + N_DOF
_QD, _QDD = slice(OUT_QD, OUT_QD + N_DOF), slice(OUT_QDD, OUT_QDD + N_DOF)
_FN, _U = slice(OUT_FN, OUT_FN + N_WHEELS), slice(OUT_U, OUT_U + N_WHEELS)
_LTR, _Q = slice(OUT_LTR, OUT_LTR + N_GROUPS), slice(OUT_Q, OUT_Q + N_DOF)


@njit(cache=True)
def smo_step(
    st: np.ndarray,
    y: np.ndarray,
    am_prev: float,
    am: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    road_bw: float,
    w: np.ndarray,
    sc: np.ndarray,
    out: np.ndarray,
) -> tuple[float, bool]:
    """The whole cycle in one compiled call.

    st (N_ST, 8): rows x̂1, x̂2, s1, v2, the previous measurement and the road states
    û_r (first six entries); road_bw [rad/s]; y (8,): this
    cycle's measurement, a missing (non-finite) entry held at its last value;
    am_prev, am: lateral specific force [m/s²] at the start and end of the cycle (a
    missing am is held too). Runs :func:`smo_cycle` (n_sub sub-steps; 0 skips it:
    not started yet; stale inputs are held and run through, only ``valid`` reflects
    them) and writes out (39,): q̂̇ = x̃2, q̂̈ = f + v2, F̂n, û, LTR per group, the
    measured q in force. Returns the vehicle LTR [-] and
    whether y and am were complete.
    """
    f = np.zeros(N_DOF)
    complete = np.isfinite(am)
    y_use = y.copy()
    for j in range(N_DOF):  # a missing entry is held at its last value (predict through)
        if not np.isfinite(y[j]):
            y_use[j] = st[YP, j]
            complete = False
    am_use = am if np.isfinite(am) else am_prev
    if n_sub > 0:
        fs = np.empty(N_WHEELS)
        smo_cycle(
            st[X1],
            st[X2],
            st[S1],
            st[V2],
            st[UR],
            st[YP],
            y_use,
            am_prev,
            am_use,
            dt,
            n_sub,
            g,
            road_bw,
            w,
            sc,
            f,
            fs,
        )
        st[YP] = y_use
    for j in range(N_DOF):
        out[OUT_QD + j] = st[X2, j] + g[0, j] * st[S1, j]
        out[OUT_QDD + j] = f[j] + st[V2, j]
    out[_Q] = st[YP]
    th = st[YP, ITH]
    # the centripetal a_y from the specific force (Measurement.lateral_acceleration)
    ay = centripetal_ay(am_use, th, sc[G])
    dft = np.empty(N_WHEELS)  # the road model's tyre forces at the end of the cycle
    _tyre_springs(st[YP], np.sin(th), st[UR], ay, road_bw > 0.0, w, dft)
    veh = smo_outputs(st[YP], st[V2], dft, ay, w, out[_FN], out[_U], out[_LTR])
    return veh, complete


@njit(cache=True)
def _interpolate_design(g: np.ndarray, ms: float, block: np.ndarray) -> float:
    """The design for a level innovation mean square ms [m²]: the two neighbouring
    designs of the gain table g whose predicted variances bracket it, interpolated
    linearly in log(variance) (the ends held beyond the range), written into block
    (NA_BLOCK, 12); returns its position on the grid [-] (0 … N_GRID − 1)."""
    k, a = 0, 0.0
    if ms >= g[NA_S2, N_GRID - 1]:
        k, a = N_GRID - 2, 1.0
    elif ms > g[NA_S2, 0]:
        while ms >= g[NA_S2, k + 1]:
            k += 1
        a = math.log(ms / g[NA_S2, k]) / math.log(g[NA_S2, k + 1] / g[NA_S2, k])
    lo, hi = k * NA_BLOCK, (k + 1) * NA_BLOCK
    for r in range(NA_BLOCK):
        for j in range(NA_COLS):
            block[r, j] = (1.0 - a) * g[lo + r, j] + a * g[hi + r, j]
    return k + a


@njit(cache=True, inline="always")
def _group_mass(st: np.ndarray, g: np.ndarray, c: float, i: int) -> float:
    """The sprung mass of wheel i's axle group that the onboard weighing shows [kg]
    (:func:`weighing_table`): the file's plus c·(−2·ks/g) per metre of mean level."""
    return g[NA_W + 1, i] + c * g[NA_W, N_WHEELS + i] * st[WM, i // 2]


@njit(cache=True)
def _weighed_mass(st: np.ndarray, g: np.ndarray, c: float) -> float:
    """The sprung mass the onboard weighing shows [kg] (the file's when it is off),
    with the spring rates scaled by c [-], held within 0.5 … 2 of the file's (as the
    roll-centre ratio)."""
    ms, ms_file = 0.0, 0.0
    for i in range(N_WHEELS):  # both wheels of a group carry its mass: halves
        ms += 0.5 * _group_mass(st, g, c, i)
        ms_file += 0.5 * g[NA_W + 1, i]
    return min(2.0 * ms_file, max(0.5 * ms_file, ms))


@njit(cache=True)
def _identifier(st: np.ndarray) -> np.ndarray:
    """The spring rate identifier's state (SID_SIZE,): a view of st's rows from SID."""
    return st.reshape(st.size)[SID * N_DOF : SID * N_DOF + SID_SIZE]


@njit(cache=True)
def restart_keeping_vehicle(st: np.ndarray) -> None:
    """The packed state st after a gap: the motion's rows (before WM) zero, the
    onboard weighing and the spring rate's identification kept (what the vehicle is
    has not changed), the identifier's chain started over (its last readings are
    from before the gap)."""
    st[:WM] = 0.0
    restart_chain(_identifier(st))


@njit(cache=True)
def _onboard_table(
    st: np.ndarray,
    g: np.ndarray,
    w: np.ndarray,
    y: np.ndarray,
    am: float,
    dt: float,
    speed: float,
) -> np.ndarray:
    """The wheel table w as the onboard weighing sees it, for a cycle of dt [s] with
    the raw measurement y (8,), the lateral specific force am [m/s²] and the speed
    [m/s]: the springs as identified (:func:`service.stiffness.stiffness_update`,
    state in st's rows from SID, the weighed sprung mass in its regression): rates
    c·ks (c less its dead band), cubic coefficient c·β·ks (as identified) about the
    axle group's mean level; and the weighing of
    :func:`weighing_table`: each axle group's mean level (of the held measurement, st
    row YP) through a first-order filter of weigh_s (started at the first cycle's;
    state in st row WM), the roll-centre coefficient scaled by the sprung mass that
    level shows (a mass change of c·(−2·ks/g) per metre), the ratio held within
    0.5 … 2. w itself when the weighing is off (the identification is then off too:
    it needs the mass)."""
    rate = g[NA_W + 1, N_WHEELS]
    if rate <= 0.0:
        return w
    sid = _identifier(st)
    ms = _weighed_mass(st, g, spring_scale(sid))
    c = stiffness_update(sid, g[NA_KS : NA_KS + N_TABLE_ROWS], y, st[WM, :3], am, dt, speed, ms)
    cubic = spring_cubic(sid)
    out = w.copy()
    for i in range(N_WHEELS):
        out[i, KS] = c * w[i, KS]
        out[i, K3] = cubic * w[i, KS]
    a = 1.0 if st[WM, 3] == 0.0 else min(1.0, dt * rate)
    for j in range(3):
        level = 0.5 * (st[YP, 2 * j] + st[YP, 2 * j + 1])
        st[WM, j] += a * (level - st[WM, j])
    st[WM, 3] = 1.0
    for i in range(N_WHEELS):
        ratio = min(2.0, max(0.5, _group_mass(st, g, c, i) / g[NA_W + 1, i]))
        out[i, GEO] = w[i, GEO] + (ratio - 1.0) * g[NA_W, i]
        out[i, Q0] = st[WM, i // 2]
    return out


@njit(cache=True)
def na_step(
    st: np.ndarray,
    pv: np.ndarray,
    y: np.ndarray,
    am_prev: float,
    am: float,
    speed: float,
    dt: float,
    n_sub: int,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    out: np.ndarray,
) -> tuple[float, bool]:
    """:func:`smo_step` of the noise-aware form, same arguments but pv, the preview
    state (:mod:`service.preview`), the vehicle speed [m/s], g (N_NA_ROWS, 12), the
    table of :func:`na_gain_table`, and no road_bw; st's rows are x̂1 = q̂, x̂2 = q̂̇, the
    road slopes (row S1, first six entries), row V2: the mean square steer level
    innovation [m²] (entry 0; 0: not yet), the position of the design in use on the
    grid (entry 1), the time since the start [s] (entry 2), the cycles since the
    start (entry 3) and the unknown heave and roll accelerations (entries 6, 7), the
    measurement held, û_r, row WM the weighing's mean levels and the rows from SID the
    spring rate's identifier (the wheel table w goes to the cycle with its spring
    rates identified and its roll-centre coefficient weighed: :func:`_onboard_table`).

    Runs :func:`na_cycle` (0 sub-steps skips it: not started yet) with the design
    that the innovation mean square selects (:func:`_interpolate_design`: the gains
    follow the road's roughness and the speed), the missing entries of y left out
    of the correction (held in the state's measurement row) and, when the preview is
    on and covers the rear axles, the previewed road (:func:`preview_lookup`), whose
    smoother it then corrects (:func:`preview_smooth`; the ring is written from
    converge_s after the start on); then updates the mean
    square with this cycle's steer level innovations inside the layer (first-order
    filter of adapt_s), once converge_s has passed since the start (until then the
    middle design, its 30-state gain for the first N_START cycles the start-up
    transient of :func:`start_gains`): what the settling of a wrong start leaves in
    the innovations is not the road's, and a run started wrong then adapts as one
    started right. Writes out (39,): q̂̇, the accelerations,
    F̂n, û_r, LTR per group, the measured q in force. Returns the vehicle LTR [-] and
    whether y and am were complete.
    """
    f = np.zeros(N_DOF)
    complete = np.isfinite(am)
    for j in range(N_DOF):
        if np.isfinite(y[j]):
            st[YP, j] = y[j]
        else:
            complete = False
    am_use = am if np.isfinite(am) else am_prev
    fn = out[_FN]
    if n_sub > 0:
        w = _onboard_table(st, g, w, y, am_use, dt, speed)
        if st[V2, 0] <= 0.0:  # first cycle: the middle design
            st[V2, 0] = g[NA_S2, N_GRID // 2]
        block = np.empty((NA_BLOCK, NA_COLS))
        st[V2, 1] = _interpolate_design(g, st[V2, 0], block)
        cycle = int(st[V2, 3])
        if cycle < N_START and st[V2, 2] < g[NA_ADAPT, 1]:  # the start-up transient
            row = NA_START + cycle * N_NA
            block[NA_KNP : NA_KNP + N_NA, :N_DOF] = g[row : row + N_NA, :N_DOF]
        st[V2, 3] = cycle + 1
        yp = np.full(N_PREVIEW, np.nan)
        phi = np.empty(N_DOF)
        preview = g[NA_ADAPT, 2] > 0.0
        start = False
        if preview:
            preview_advance(pv, st[UR], speed, dt)
            start = preview_starts(pv, preview_lookup(pv, g[NA_X], yp))
        ms = na_cycle(
            st[X1],
            st[X2],
            st[UR],
            st[S1],
            st[V2],
            pv[PV_B : PV_B + N_PREVIEW],
            y,
            yp,
            start,
            am_prev,
            am_use,
            dt,
            n_sub,
            block,
            w,
            sc,
            f,
            fn,
            phi,
        )
        st[V2, 2] += dt
        if preview:
            converged = st[V2, 2] > g[NA_ADAPT, 1]
            lag = block[NA_KLAG : NA_KLAG + 2 * PV_LAG]
            preview_smooth(pv, lag, phi, converged, fn, w[:, FC])
        if np.isfinite(ms) and st[V2, 2] > g[NA_ADAPT, 1]:
            st[V2, 0] += min(1.0, dt / g[NA_ADAPT, 0]) * (ms - st[V2, 0])
    else:
        ay = centripetal_ay(am_use, st[X1, ITH], sc[G])
        _na_accel(st[X1], st[X2], st[UR], st[S1], ay, st[V2], w, sc, f, fn)
    for j in range(N_DOF):
        out[OUT_QD + j] = st[X2, j]
        out[OUT_QDD + j] = f[j]
        out[OUT_Q + j] = st[YP, j]
    for i in range(N_WHEELS):
        out[OUT_U + i] = st[UR, i]
    return ltr_into(fn, out[_LTR]), complete


@njit(cache=True)
def sane(st: np.ndarray, bounds: np.ndarray) -> bool:
    """Every entry of the packed state st (N_ST, 8) finite and |x̂1|, |y| within bounds (8,)."""
    for r in range(st.shape[0]):
        for j in range(N_DOF):
            x = st[r, j]
            if not np.isfinite(x) or (r in (X1, YP) and abs(x) > bounds[j]):
                return False
    return True


OB_STARTED, OB_MISSING, OB_RESTARTS, OB_AM, OB_T_START = range(5)
"""Fields of the observer's scalar state (N_OB,) float64: started (1: from a complete
measurement), measurement entries missing since the reset, restarts after a gap since
construction, the last finite lateral specific force [m/s²], the time of the first
started cycle [s] (NaN: none)."""
N_OB = 5
OC_FORM, OC_ROAD_BW, OC_MAX_GAP, OC_CONVERGE, OC_SUBSTEPS = range(5)
"""Fields of the packed settings (N_OC,) float64 (:func:`observer_settings`): the form
(0 the model form, :func:`smo_step`; 1 the noise-aware form, :func:`na_step`),
``road_bw`` [rad/s], ``max_gap_s`` [s], ``converge_s`` [s], sub-steps per cycle."""
N_OC = 5
FAILED_DT, FAILED_DIVERGED = 1, 2
""":func:`observer_cycle`'s failures: a dt that is not a positive number, a diverged
state (the service raises :class:`~service.errors.EstimationError` for either)."""


def failure_message(failed: int, t: float, dt: float, x1: np.ndarray) -> str:
    """The message of a failure of :func:`observer_cycle` (FAILED_*) at t [s] in a cycle
    of dt [s], with q̂ (8,) at the divergence."""
    if failed == FAILED_DT:
        return f"smo: dt must be a positive number of seconds, got {dt!r}"
    return f"smo: state diverged at t = {t:.3f} s (q̂ = {np.array2string(x1, precision=3)})"


def observer_settings(gains: ObserverGains) -> np.ndarray:
    """The settings of ``gains`` packed for :func:`observer_cycle` (fields OC_*)."""
    out = np.empty(N_OC)
    out[OC_FORM] = 1.0 if gains.noise_aware else 0.0
    out[OC_ROAD_BW] = gains.road_bw
    out[OC_MAX_GAP] = gains.max_gap_s
    out[OC_CONVERGE] = gains.converge_s
    out[OC_SUBSTEPS] = gains.cycle_substeps
    return out


@njit(cache=True)
def observer_reset(st: np.ndarray, pv: np.ndarray, ob: np.ndarray, keep_vehicle: bool) -> None:
    """Start over from the next complete measurement. keep_vehicle: the restart after a
    gap, which keeps the onboard weighing and the spring rate's identification
    (:func:`restart_keeping_vehicle`); else the whole state is zeroed. The restart
    count is kept either way."""
    if keep_vehicle:
        restart_keeping_vehicle(st)
    else:
        st[:] = 0.0
    pv[:] = 0.0
    ob[OB_STARTED] = 0.0
    ob[OB_MISSING] = 0.0
    ob[OB_AM] = 0.0
    ob[OB_T_START] = np.nan


@njit(cache=True)
def observer_cycle(
    t: float,
    y: np.ndarray,
    am: float,
    speed: float,
    fresh: bool,
    dt: float,
    st: np.ndarray,
    pv: np.ndarray,
    ob: np.ndarray,
    g: np.ndarray,
    w: np.ndarray,
    sc: np.ndarray,
    oc: np.ndarray,
    out: np.ndarray,
) -> tuple[int, float, bool]:
    """One sensor cycle of dt [s] of :class:`SlidingModeObserver` (its ``step``): the
    restart after a gap (:func:`~service.estimator.gap_rule`), the start from the first
    complete measurement (the road under a static tyre), the sub-stepped form of
    ``oc``, the divergence check (:func:`sane` on :data:`Q_BOUNDS`), the missing count
    and the validity.

    t [s]; y (8,) the measurement [m, m, rad] (NaN: missing, held); am: the IMU's
    lateral specific force [m/s²] (NaN: missing); speed: the vehicle speed [m/s] (NaN:
    none or stale; the noise-aware form's preview); fresh: the inputs the estimate
    needs are valid; st, pv, ob: the packed state, preview state and scalar state
    (OB_*); g, w, sc: the gain table and the model; oc: :func:`observer_settings`;
    out (N_OUT,): the packed estimate, written.

    Returns (0 or FAILED_*, the vehicle LTR [-], valid).
    """
    if not (dt > 0 and math.isfinite(dt)):
        return FAILED_DT, np.nan, False
    gap, dt = gap_rule(dt, oc[OC_MAX_GAP])  # a gap: one nominal cycle
    if gap and ob[OB_STARTED]:
        observer_reset(st, pv, ob, True)
        ob[OB_RESTARTS] += 1
    finite_am = math.isfinite(am)
    if not ob[OB_STARTED] and finite_am and all_finite(y):
        sth = np.sin(y[ITH])
        for j in range(N_DOF):
            st[X1, j] = y[j]
            st[YP, j] = y[j]
        for i in range(N_WHEELS):  # the road under a static tyre
            st[UR, i] = wheel_height(w, i, y, sth)
        ob[OB_AM] = am
        ob[OB_STARTED] = 1.0
    if ob[OB_STARTED] and math.isnan(ob[OB_T_START]):
        ob[OB_T_START] = t
    n_sub = substeps_for(dt, int(oc[OC_SUBSTEPS])) if ob[OB_STARTED] else 0
    if oc[OC_FORM] == 1.0:
        veh, complete = na_step(st, pv, y, ob[OB_AM], am, speed, dt, n_sub, g, w, sc, out)
    else:
        veh, complete = smo_step(st, y, ob[OB_AM], am, dt, n_sub, g, oc[OC_ROAD_BW], w, sc, out)
    if not sane(st, Q_BOUNDS):
        return FAILED_DIVERGED, veh, False
    if ob[OB_STARTED] and finite_am:
        ob[OB_AM] = am
    if not complete:
        n_missing = 0 if finite_am else 1
        for j in range(N_DOF):
            if not np.isfinite(y[j]):
                n_missing += 1
        ob[OB_MISSING] += n_missing
    t_start = ob[OB_T_START]
    valid = (
        fresh
        and not math.isnan(t_start)
        and t - t_start >= oc[OC_CONVERGE]
        and all_finite(out[_FN])
    )
    return 0, veh, valid


class SlidingModeObserver:
    """The onboard estimator (protocol :class:`service.estimator.Estimator`): the
    holder of :func:`observer_cycle`'s state, gain table and settings."""

    name = "smo"
    needs = MOTION_INPUTS
    """The input messages the estimate depends on (levels, body motion, VDC2)."""

    def __init__(self, vehicle: Vehicle, gains: ObserverGains | None = None) -> None:
        self.vehicle = vehicle
        if gains is None:
            gains = ObserverGains.from_table(vehicle.sections.get("observer", {}), vehicle.source)
        self.gains = gains
        self.m = model_arrays(vehicle)
        self.gain_table = (  # smo_step's g (6, 8) or na_step's (N_NA_ROWS, 12)
            na_gain_table(
                self.m,
                gains,
                wheel_offsets(vehicle),
                weighing_table(vehicle, gains),
                stiffness_table(
                    vehicle,
                    gains.stiffness_s,
                    gains.design_cycle_s,
                    gains.heave_noise_m**2,
                    NA_COLS,
                ),
            )
            if gains.noise_aware
            else np.stack([gains.rows(k) for k in ("h1", "eps1", "tau1", "h2", "eps2", "tau2")])
        )
        self.settings = observer_settings(gains)
        """The packed settings (:func:`observer_settings`)."""
        self._st = np.zeros((N_ST, N_DOF))
        self._pv = preview_state()
        self.scalars = np.zeros(N_OB)
        """The scalar state (fields OB_*), updated in place by :func:`observer_cycle`."""
        self.reset()

    @property
    def arrays(self) -> tuple[np.ndarray, ...]:
        """:func:`observer_cycle`'s state, gain and model arguments, in its order
        (st … sc)."""
        return (self._st, self._pv, self.scalars, self.gain_table, self.m.wheel, self.m.scalar)

    @property
    def restarts(self) -> int:
        """Restarts from the measurement after a gap longer than ``max_gap_s``."""
        return int(self.scalars[OB_RESTARTS])

    @property
    def missing(self) -> int:
        """Measurement entries missing (NaN, held) since the reset, as the baselines count."""
        return int(self.scalars[OB_MISSING])

    @property
    def x1(self) -> np.ndarray:
        """q̂ (8,) [m, m, rad]."""
        return self._st[X1]

    @property
    def v2(self) -> np.ndarray:
        """Model form: the equivalent output injection of step 2 (8,) [m/s², rad/s²].
        Noise-aware form: the steer level innovation mean square [m²], the design in
        use, the time since the start [s], the cycles since the start and, in entries
        6 and 7, the unknown heave and roll accelerations (:func:`na_step`)."""
        return self._st[V2]

    @property
    def spring_scale(self) -> float:
        """Noise-aware form: the scale in use on the file's spring rates [-]
        (:mod:`service.stiffness`; 1 until identified and in the model form)."""
        return float(spring_scale(_identifier(self._st)))

    @property
    def spring_cubic(self) -> float:
        """Noise-aware form: the identified cubic term c·β on the file's spring rates
        [1/m²] (the springs' cubic coefficient is this times ks; 0 until identified
        and in the model form)."""
        return float(spring_cubic(_identifier(self._st)))

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Start over; x0 = [q̂, q̂̇] (16,) or None: initialised from the first measurement."""
        observer_reset(self._st, self._pv, self.scalars, False)
        if x0 is not None:
            x0 = np.asarray(x0, float)
            if x0.shape != (2 * N_DOF,) or not np.isfinite(x0).all():
                raise EstimationError(f"smo: x0 must be 16 finite numbers, got {x0!r}")
            self._st[X1] = self._st[YP] = x0[:N_DOF]
            self._st[UR, :N_WHEELS] = wheel_positions(x0[:N_DOF], self.m)
            self._st[X2] = x0[N_DOF:]
            self.scalars[OB_STARTED] = 1.0

    def step(self, m: Measurement, dt: float) -> Estimate:
        """One sensor cycle of dt [s] (:func:`observer_cycle`): sub-stepped SMO (the
        configured form), then F̂n, LTR and û.

        Raises :class:`~service.errors.EstimationError` for a dt that is not a
        positive number and when the state diverged (non-finite or beyond
        :data:`Q_BOUNDS`); restarts from the measurement after a gap (dt >
        ``max_gap_s``), keeping the onboard weighing and the spring rate's
        identification (the vehicle's mass and springs have not changed in a gap; a
        reset, or a divergence, starts them over too), and integrates one nominal
        cycle after it, never the gap (:func:`~service.estimator.gap_rule`).
        """
        out = np.empty(N_OUT)
        failed, veh, valid = observer_cycle(
            m.t,
            np.ascontiguousarray(m.q, dtype=float),
            m.ay_meas,
            fresh_speed(m.speed, m.inputs_fresh),
            m.fresh,
            dt,
            *self.arrays,
            self.settings,
            out,
        )
        if failed:
            raise EstimationError(failure_message(failed, m.t, dt, self.x1))
        # positional, in Estimate's field order (t, q, qd, qdd, fn, ltr_axles, ltr_vehicle, u,
        # valid)
        return Estimate(m.t, out[_Q], out[_QD], out[_QDD], out[_FN], out[_LTR], veh, out[_U], valid)
