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
which give finite-time convergence into the layer. Sized to the bound:
on the body rows H2 exceeds the unknown heave and roll accelerations of a payload
from empty to overload, springs ±20 % and a CoG ±15 % (8 m/s², 4 rad/s²), and ε1 =
H2/ω² holds the linear part's steady error d/ω² inside the layer, with H1/ε1 and
H2/ε2 (so ω and the damping) as before (docs/estimation.md). With ``smo_weighing``
the onboard weighing and the spring identification enter f (:func:`smo_step`).

Failing loudly: a cycle longer than ``max_gap_s`` (the bus or the service
stalled) restarts the observer from the measurement (not valid again until
``converge_s`` later); a state that is not finite or beyond physical bounds
(:data:`Q_BOUNDS`) raises :class:`~service.errors.EstimationError`, which the
pipeline counts as a divergence and answers with a reset. A non-finite wheel load
stays NaN (never clipped to a number) and makes the estimate invalid.

The whole cycle runs in one compiled call (:func:`smo_cycle`); the tests hold it
to a plain numpy reference (``tests/observer_reference.py``, one operation per line
of the equations) to 1e-12.

**The road-state Kalman filter** (estimator ``kf``, :class:`~.cycle.RoadStateKalmanFilter`,
:func:`kf_cycle` in :mod:`.kalman`; once this package's "noise-aware form",
``[observer] form = "noise-aware"``, a key that is gone). It runs on the same cycle
(start, gap restart, divergence, validity, packed state: :mod:`.cycle`) but it is no
sliding mode observer: a gain-scheduled steady-state Kalman filter, kept as a baseline.
Inside its boundary layer the sliding mode observer above is a fixed-gain second-order
observer on a linear interpolation of y: its wheel acceleration is a backward second
difference, a cycle late, with gains not set against the sensor noise. This filter
has a prediction and a steady-state Kalman correction:

    prediction   x̂⁻ = the nominal model over the cycle (RK4, tyre springs on û_r,
                 lift-off), the road states moving along their slopes
    correction   x̂ = x̂⁻ + K·φ(y − q̂⁻),  φ(e) = e           |e| ≤ ε
                                          e + ρ·sign(e)   |e| > ε   (per coordinate)

on the state [q, q̇, û_r, u̇_r, d_z, d_θ] (30): the measurement enters at its sample
instant; K is the steady-state Kalman gain of the nominal model linearised at rest
with Gauss–Markov road slopes (ISO 8608 spectrum of the road input Gd(n0)·V),
unknown heave and roll accelerations (random walks), the sensors' noise and the
unmodelled accelerations (:func:`kf_design`, scipy's DARE); ε is
``layer_sigmas`` σ of each steady-state innovation, ρ = ``outer_gain``·ε.
:data:`N_GRID` designs, from a class A road at 8 m/s to a class D road at 30 m/s,
are computed once at construction (:func:`kf_gain_table`); each cycle uses the one,
interpolated between neighbours, whose predicted level innovation variance matches
the measured one (a 2 s filter of the innovations inside the layer): the gains
follow the road and the speed without being told either (one design for all roads
left the filter worse than the naive estimate on smooth roads: docs/studies.md).
Outside the layer the discontinuous injection adds a correction
of at least K·ρ per cycle whatever the error, so a wrong start or a matched
disturbance (an unknown force on a wheel row: a pothole's step, a lift-off) is
brought into the layer in finitely many cycles, sooner than by the linear part alone
(tests/test_observer.py); inside, it is the noise-optimal linear filter of
its design model. The wheel loads are the model's, F̂n_i = max(0, Fc_i + s_i·ΔFgeo_j
+ kt_i·(û_r,i − ẑ_w,i)) at the corrected state, and û = û_r. ρ is kept small (0.25
ε): a discrete sign injection as large as the layer makes the levels chatter beyond
it (docs/studies.md). A numpy reference in ``tests/observer_reference.py`` holds the compiled
cycle to 1e-9.
"""
