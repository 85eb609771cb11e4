"""The rollover warning state machine: None / Caution / Warning / Critical.

Inputs each cycle: the signed LTR of each axle group (steer, drive, trailer) [-],
the time-to-rollover TTR [s] (None: none within the horizon) and the validity of
the estimate.

* The rollover band: the levels are decided on each group's LTR through the band
  low-pass (:mod:`service.estimation.band`, ``band_hz`` 2 Hz; 0: on the raw LTR),
  started at rest at the group's first LTR. The filters run on through the cycles
  whose estimate is not trusted (a sensor fault, a silence) on each group's last
  finite LTR, as eval's band treats a missing sample, and no reset of the levels
  restarts them: the first cycle after a fault is not decided on one raw sample (a
  glitch there would be the band's value). |LTR| is max_j |LTR_j|
  of the filtered groups; that group is the *critical axle*. A lift-off counts
  only when it persists: a group whose raw |LTR| is 1 (a side unloaded) or that is
  airborne (NaN in a valid estimate) for ``liftoff_cycles`` (2) cycles in a row has
  |LTR| 1 whatever its filtered value; an airborne group is otherwise skipped. One
  cycle of LTR 1 (a dropped frame and a short cycle after it drove an estimate to
  a zero wheel load) raises nothing.

Level L ∈ {Caution, Warning, Critical} has an LTR threshold λ_L and, for Warning
and Critical, a TTR threshold τ_L (defaults: λ = 0.5 / 0.65 / 0.80 on the band
LTR, τ = – / 1.5 / 0.75 s).

* Entry: L is *demanded* when |LTR| ≥ λ_L or TTR ≤ τ_L, and *confirmed* once it has
  earned ``confirm_s`` (0.05 s) of credit: the time it (or a higher level) was
  demanded, less the time it was not (:func:`confirmed_level`). The output steps up
  to the highest confirmed level at once; a cycle earns at most one sensor cycle
  of credit, so a gap before a demand is none. The confirmation, with the inputs'
  plausibility limits (:mod:`service.can.plausibility`), is what keeps one glitched
  or forged frame from raising a level: a frame within the limits moves the
  estimate for a few cycles, fewer than the credit needs, while a real rise of the
  LTR lasts far longer. A steady rise is raised four cycles later than without it;
  a demand flickering around its threshold (road ripple on the raw LTR) once it
  holds more often than not (a credit earned only without a break delayed a ramp
  turn's levels by seconds).
* Stay (hysteresis): an active level L is *supported* while |LTR| ≥ λ_L − h_L
  (h_L = 0.05) or TTR ≤ τ_L·(1 + h_τ) (h_τ = 10 %: a Warning raised at TTR 1.5 s
  is kept until the TTR exceeds 1.65 s).
* Step-down: when the current level is no longer supported, the output drops to
  the highest level that still is (possibly None, in one step) — but only once the
  current level has been held for ``min_hold_s`` (0.5 s) since it was entered, by
  a rise or by an earlier step-down, and has been unsupported without a break for
  ``release_s`` (0.3 s). A level is therefore never left sooner than the hold time
  after its last change, and one cycle of |LTR| just under the stay threshold (the
  road's wheel-hop ripple on a rising LTR) does not drop it: before ``release_s``
  a ramp turn flickered Critical → Warning → Critical within 10–20 ms, up to ten
  times before the lift-off.
* Sensor fault: while the estimate is invalid (or no axle group has a finite
  LTR), no warning is given: the output is None at once, with
  ``sensor_fault=True``, the critical axle 3 (none) and the LTRs NaN. The hold
  does not apply to this suppression. When the estimate is valid again the
  machine starts afresh (any demanded level is raised at once).

Every change of the output level is an event for the ``/warning`` topic
(:class:`WarningEvent`), returned as ``state.event`` and passed to the optional
``on_event`` listener.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from numba import njit

from service.config import NONNEG, POSITIVE, Bounds, Rule, check_fields, table_to_dataclass
from service.errors import ConfigError
from service.estimation.band import BAND_CYCLE_S, BAND_HZ, BAND_ORDER, band_coefficients, band_step
from service.vehicle.params import N_GROUPS, Vehicle

AXLE_NONE = 3
"""Critical-axle code when there is none (CAN.md ``CriticalAxle``: 0 steer, 1 drive,
2 trailer, 3 none)."""


class WarningLevel(IntEnum):
    """Warning levels, as in the VAL_ table of ``RolloverWarning.WarningLevel``."""

    NONE = 0
    CAUTION = 1
    WARNING = 2
    CRITICAL = 3

    @property
    def label(self) -> str:
        """Display name: ``None``, ``Caution``, ``Warning``, ``Critical``."""
        return LEVEL_NAMES[self]


LEVEL_NAMES: tuple[str, ...] = ("None", "Caution", "Warning", "Critical")
"""Names of levels 0..3 as the ``/warning`` topic and the DBC spell them."""


_OWNED_ELSEWHERE = ("ttr",)
"""Sub-tables of ``[warning]`` validated by other modules (``[warning.ttr]``:
:class:`service.estimation.ttr.TtrConfig`)."""


_LTR_LEVEL = Bounds(0.0, 1.0, lo_open=True, hi_open=True)
_RULES: dict[str, Rule] = {
    "caution_ltr": _LTR_LEVEL,
    "warning_ltr": _LTR_LEVEL,
    "critical_ltr": _LTR_LEVEL,
    "warning_ttr_s": POSITIVE,
    "critical_ttr_s": POSITIVE,
    "ltr_hysteresis": NONNEG,
    "ttr_hysteresis": NONNEG,
    "min_hold_s": NONNEG,
    "release_s": NONNEG,
    "confirm_s": NONNEG,
    "band_hz": Bounds(0.0, 0.5 / BAND_CYCLE_S, hi_open=True),
    "liftoff_cycles": POSITIVE,
}
"""Rules of the ``[warning]`` numbers (:func:`service.vehicle.params.check_fields`); the
order of the levels and the LTR hysteresis against the Caution level are checked
after. An LTR level of exactly 1 is the lift-off itself, too late to warn of."""


@dataclass(frozen=True)
class WarningConfig:
    """Thresholds of the state machine (TOML table ``[warning]``, every key optional).

    caution_ltr, warning_ltr, critical_ltr: |LTR| entry thresholds [-], increasing,
    in (0, 1); warning_ttr_s, critical_ttr_s: TTR entry thresholds [s],
    critical < warning; ltr_hysteresis: |LTR| must fall this far below a level's
    threshold to leave it [-], in [0, caution_ltr); ttr_hysteresis: the TTR must
    rise above threshold·(1 + this) to leave a TTR-raised level [-], ≥ 0;
    min_hold_s: minimum time a level is held before stepping down [s], ≥ 0;
    release_s: how long the current level must have been unsupported, without a
    break, before it steps down [s], ≥ 0 (0: at the first unsupported cycle);
    confirm_s: how long a level must have been demanded, without a break, before it
    is raised [s], ≥ 0 (0: at the first demanding cycle); band_hz: corner of the
    rollover band's low-pass the levels are decided on [Hz], below the cycle's
    Nyquist frequency (0: on the raw LTR); liftoff_cycles: cycles in a row a group's
    lift-off must persist to count as |LTR| 1 [-], ≥ 1.
    """

    caution_ltr: float = 0.5
    warning_ltr: float = 0.65
    critical_ltr: float = 0.80
    warning_ttr_s: float = 1.5
    critical_ttr_s: float = 0.75
    ltr_hysteresis: float = 0.05
    ttr_hysteresis: float = 0.10
    min_hold_s: float = 0.5
    release_s: float = 0.3
    confirm_s: float = 0.05
    band_hz: float = BAND_HZ
    liftoff_cycles: int = 2

    def __post_init__(self) -> None:
        check_fields(self, "warning.", _RULES)
        if not self.caution_ltr < self.warning_ltr < self.critical_ltr:
            raise ConfigError(
                "key 'warning.warning_ltr' must lie between 'warning.caution_ltr' and "
                f"'warning.critical_ltr', got {self.caution_ltr!r} < {self.warning_ltr!r} "
                f"< {self.critical_ltr!r} not holding"
            )
        if not self.critical_ttr_s < self.warning_ttr_s:
            raise ConfigError(
                f"key 'warning.critical_ttr_s' must be below 'warning.warning_ttr_s', got "
                f"{self.critical_ttr_s!r} >= {self.warning_ttr_s!r}"
            )
        if not 0.0 <= self.ltr_hysteresis < self.caution_ltr:
            raise ConfigError(
                f"key 'warning.ltr_hysteresis' must be below 'warning.caution_ltr' = "
                f"{self.caution_ltr!r}, "
                f"got {self.ltr_hysteresis!r}"
            )

    @classmethod
    def from_table(cls, table: dict[str, Any], src: str | None = None) -> WarningConfig:
        """Build from a parsed ``[warning]`` table (src: the file, for the messages);
        unknown keys are errors, ``[warning.ttr]`` is
        :class:`service.estimation.ttr.TtrConfig`'s."""
        return table_to_dataclass(cls, table, "warning.", src, skip=_OWNED_ELSEWHERE)

    @classmethod
    def from_vehicle(cls, vehicle: Vehicle) -> WarningConfig:
        """The vehicle file's ``[warning]`` table, defaults where absent.

        Raises ConfigError naming the file and the key.
        """
        return cls.from_table(vehicle.sections.get("warning", {}), vehicle.source)

    def ltr_threshold(self, level: WarningLevel) -> float:
        """Entry |LTR| threshold of a level [-] (None: never reached by LTR)."""
        return (math.inf, self.caution_ltr, self.warning_ltr, self.critical_ltr)[level]

    def ttr_threshold(self, level: WarningLevel) -> float:
        """Entry TTR threshold of a level [s] (−inf where TTR does not raise it)."""
        return (-math.inf, -math.inf, self.warning_ttr_s, self.critical_ttr_s)[level]


N_LEVELS = 4
"""Levels None..Critical: the length of a confirmation state (:func:`confirmed_level`)."""
PREVIOUS_T = 0
"""Slot of a confirmation state that holds the previous cycle's time [s] (NaN: none):
level None needs no credit."""
CREDIT_STEP_S = 0.01
"""The most credit one cycle earns [s]: the sensor cycle, so that the time of a gap
before a demanding cycle (a bus silence shorter than the observer's restart) is no
credit."""
_TIME_EPS_S = 1e-6
"""Rounding of frame times [s]: five 10 ms cycles in binary floating point can sum to a
hair under 0.05 s."""


@njit(cache=True)
def reset_confirmation(state: np.ndarray) -> None:
    """No credit for any level, no previous cycle (``state``: N_LEVELS)."""
    state[:] = 0.0
    state[PREVIOUS_T] = np.nan


@njit(cache=True)
def confirmed_level(t: float, demanded: int, state: np.ndarray, confirm_s: float) -> int:
    """The highest level confirmed at t [s] when ``demanded`` (0..3) is the highest level
    this cycle's |LTR| or TTR asks for.

    Each level earns credit for the time [s] since the previous cycle (at most
    :data:`CREDIT_STEP_S`) while it (or a higher one) is demanded and loses as much
    while it is not, within [0, confirm_s];
    it is confirmed at full credit. A rise held for ``confirm_s`` is confirmed then;
    a glitch shorter than that never is, and a demand that flickers around its
    threshold (road ripple on a rising LTR) is confirmed once it holds more often than
    not. ``state`` (N_LEVELS,): the credits, and the previous cycle's time at
    :data:`PREVIOUS_T`; updated here. The one definition of the entry confirmation,
    for the service's state machine and the compiled analysis chain.
    """
    previous = state[PREVIOUS_T]
    dt = min(t - previous, CREDIT_STEP_S) if t > previous else 0.0  # NaN: the first cycle
    state[PREVIOUS_T] = t
    confirmed = 0
    for lv in range(1, N_LEVELS):
        credit = state[lv] + dt if demanded >= lv else state[lv] - dt
        credit = min(max(credit, 0.0), confirm_s)
        state[lv] = credit
        if demanded >= lv and credit >= confirm_s - _TIME_EPS_S:
            confirmed = lv
    return confirmed


@dataclass(frozen=True)
class WarningEvent:
    """A change of the warning level (the ``/warning`` topic).

    t [s]; level; ltr: signed LTR of the critical axle group [-] (NaN under a
    sensor fault); ttr [s] or None; axle: 0 steer, 1 drive, 2 trailer, 3 none.
    """

    t: float
    level: WarningLevel
    ltr: float
    ttr: float | None
    axle: int

    @property
    def name(self) -> str:
        """Level name as the topic spells it."""
        return self.level.label

    def to_message(self) -> dict[str, Any]:
        """The JSON message of ``/warning`` (CLI.md). With no critical axle (sensor
        fault) ``ltr`` is NaN, written as null by the drive log (never a made-up 0)."""
        return {
            "t": self.t,
            "level": int(self.level),
            "name": self.name,
            "ltr": self.ltr,
            "ttr": self.ttr,
            "axle": self.axle,
        }


@dataclass(frozen=True)
class WarningState:
    """Output of one cycle of the state machine.

    t [s]; level and its name; ltr_critical: signed LTR of the critical axle group
    [-]; ltr_vehicle: the vehicle LTR passed in [-] (reported, not used); ttr [s]
    or None; axle: critical axle group (0 steer, 1 drive, 2 trailer, 3 none);
    sensor_fault: the estimate was invalid, the warning is suppressed; changed:
    the level differs from the last one reported (the previous cycle's, or the level
    before a reset); ltr_band: each axle group's LTR in the rollover band, what the
    levels were decided on [-] (the raw LTR where the band is off; NaN under a sensor
    fault).
    """

    t: float
    level: WarningLevel
    name: str
    ltr_critical: float
    ltr_vehicle: float
    ttr: float | None
    axle: int
    sensor_fault: bool
    changed: bool
    ltr_band: tuple[float, float, float] = (math.nan, math.nan, math.nan)

    @property
    def event(self) -> WarningEvent | None:
        """The ``/warning`` event of this cycle, if the level changed."""
        if not self.changed:
            return None
        return WarningEvent(self.t, self.level, self.ltr_critical, self.ttr, self.axle)


WS_LEVEL, WS_T_ENTERED, WS_UNSUPPORTED, WS_FAULT = range(4)
WS_CONFIRM = 4
WS_LIFT = WS_CONFIRM + N_LEVELS
WS_STARTED = WS_LIFT + N_GROUPS
WS_HELD = WS_STARTED + N_GROUPS
WS_BAND = WS_HELD + N_GROUPS
WS_BAND_LTR = WS_BAND + N_GROUPS * BAND_ORDER
"""Fields of the state machine's state (N_WS,) float64: the level (0..3), when it was
entered [s] (−inf: never), since when it has been unsupported [s] (inf: it is
supported), the sensor-fault flag (1: the estimate was invalid), the entry
confirmation's N_LEVELS entries (:func:`confirmed_level`), then per axle group
(N_GROUPS each): its cycles in a row lifted off, whether its band filter has started
(:func:`band_reset`), its last finite LTR, its band filter state (N_GROUPS ×
BAND_ORDER) and its latest band LTR."""
N_WS = WS_BAND_LTR + N_GROUPS
WC_LTR, WC_TTR = 0, N_LEVELS
(
    WC_LTR_HYST, WC_TTR_HYST, WC_MIN_HOLD, WC_RELEASE, WC_CONFIRM, WC_BAND_ON, WC_LIFTOFF,
) = range(2 * N_LEVELS, 2 * N_LEVELS + 7)  # fmt: skip
WC_BAND_B = 2 * N_LEVELS + 7
WC_BAND_A = WC_BAND_B + BAND_ORDER + 1
WC_BAND_ZI = WC_BAND_A + BAND_ORDER + 1
"""Fields of the packed thresholds (N_WC,) float64 (:func:`warning_settings`): the
entry |LTR| and TTR thresholds of levels 0..3 (:meth:`WarningConfig.ltr_threshold`,
:meth:`~WarningConfig.ttr_threshold`), then the hystereses, hold, release and
confirmation times of :class:`WarningConfig`."""
N_WC = WC_BAND_ZI + BAND_ORDER


def warning_settings(config: WarningConfig) -> np.ndarray:
    """The thresholds of ``config`` packed for :func:`warning_update` (fields WC_*)."""
    out = np.empty(N_WC)
    for lv in WarningLevel:
        out[WC_LTR + lv] = config.ltr_threshold(lv)
        out[WC_TTR + lv] = config.ttr_threshold(lv)
    out[WC_LTR_HYST] = config.ltr_hysteresis
    out[WC_TTR_HYST] = config.ttr_hysteresis
    out[WC_MIN_HOLD] = config.min_hold_s
    out[WC_RELEASE] = config.release_s
    out[WC_CONFIRM] = config.confirm_s
    out[WC_LIFTOFF] = config.liftoff_cycles
    out[WC_BAND_ON] = 1.0 if config.band_hz > 0.0 else 0.0
    if config.band_hz > 0.0:
        b, a, zi = band_coefficients(config.band_hz)
    else:  # unused: the raw LTR is decided on
        b, a, zi = np.zeros(BAND_ORDER + 1), np.zeros(BAND_ORDER + 1), np.zeros(BAND_ORDER)
    out[WC_BAND_B : WC_BAND_B + BAND_ORDER + 1] = b
    out[WC_BAND_A : WC_BAND_A + BAND_ORDER + 1] = a
    out[WC_BAND_ZI : WC_BAND_ZI + BAND_ORDER] = zi
    return out


@njit(cache=True)
def warning_reset(ws: np.ndarray) -> None:
    """Level None, no hold running, no credit, no lift-off run (``ws``: the state, fields
    WS_*). The band filters run on (:func:`band_reset` starts them over)."""
    ws[WS_LEVEL] = 0.0
    ws[WS_T_ENTERED] = -np.inf
    ws[WS_UNSUPPORTED] = np.inf
    ws[WS_FAULT] = 0.0
    ws[WS_LIFT : WS_LIFT + N_GROUPS] = 0.0
    reset_confirmation(ws[WS_CONFIRM : WS_CONFIRM + N_LEVELS])


@njit(cache=True)
def band_reset(ws: np.ndarray) -> None:
    """The band filters not started: each starts at rest at its group's next finite LTR
    (a new machine; ``ws``: the state, fields WS_*)."""
    ws[WS_STARTED : WS_STARTED + N_GROUPS] = 0.0
    ws[WS_HELD : WS_HELD + N_GROUPS] = np.nan
    ws[WS_BAND : WS_BAND + N_GROUPS * BAND_ORDER] = 0.0
    ws[WS_BAND_LTR : WS_BAND_LTR + N_GROUPS] = np.nan


@njit(cache=True)
def _band_ltr(ltr: np.ndarray, trusted: bool, ws: np.ndarray, wc: np.ndarray) -> None:
    """Each group's LTR through its band filter (the raw LTR where the band is off) into
    ws[WS_BAND_LTR:], and, from a trusted estimate, its lift-off run into ws[WS_LIFT:].
    A group with no finite LTR (airborne), or any group of an estimate not trusted (an
    invalid or a silent cycle), feeds its filter its last finite LTR (ws[WS_HELD:]), as
    a receiver holds a value and as eval's band treats a missing sample; a filter starts
    at rest at its group's first finite LTR (until then the group has no band LTR)."""
    b = wc[WC_BAND_B : WC_BAND_B + BAND_ORDER + 1]
    a = wc[WC_BAND_A : WC_BAND_A + BAND_ORDER + 1]
    for j in range(N_GROUPS):
        x = ltr[j] if trusted else np.nan
        finite = np.isfinite(x)
        if trusted:
            ws[WS_LIFT + j] = ws[WS_LIFT + j] + 1.0 if not finite or abs(x) >= 1.0 else 0.0
        if wc[WC_BAND_ON] == 0.0:
            ws[WS_BAND_LTR + j] = x
            continue
        if finite:
            ws[WS_HELD + j] = x
        z = ws[WS_BAND + j * BAND_ORDER : WS_BAND + (j + 1) * BAND_ORDER]
        if ws[WS_STARTED + j] == 0.0:
            if not finite:
                continue  # no LTR of this group yet: nothing to filter
            z[:] = wc[WC_BAND_ZI : WC_BAND_ZI + BAND_ORDER] * x
            ws[WS_STARTED + j] = 1.0
        ws[WS_BAND_LTR + j] = band_step(ws[WS_HELD + j], z, b, a)


@njit(cache=True)
def _level_of(mag: float, ttr: float, wc: np.ndarray, ltr_off: float, ttr_gain: float) -> int:
    """Highest level L (3..1) with |LTR| ≥ λ_L − ltr_off or TTR ≤ τ_L·ttr_gain, else 0:
    the demanded level (0, 1) and the supported one (the hystereses: h, 1 + h_τ)."""
    for lv in range(N_LEVELS - 1, 0, -1):
        if mag >= wc[WC_LTR + lv] - ltr_off or ttr <= wc[WC_TTR + lv] * ttr_gain:
            return lv
    return 0


@njit(cache=True)
def warning_update(
    t: float, ltr: np.ndarray, ttr: float, valid: bool, ws: np.ndarray, wc: np.ndarray
) -> int:
    """One cycle of the state machine (the module docstring's rules), state ``ws`` updated
    in place (the new level at WS_LEVEL); returns the critical axle group (AXLE_NONE
    under a sensor fault).

    t [s], monotonic; ltr (3,): signed LTR per axle group [-]; ttr: the TTR [s] (inf:
    none within the horizon; a negative one counts as 0); valid: the estimate can be
    trusted; wc: :func:`warning_settings`.
    """
    finite_any = False
    for j in range(N_GROUPS):
        finite_any = finite_any or np.isfinite(ltr[j])
    if not valid or not finite_any:
        _band_ltr(ltr, False, ws, wc)
        warning_reset(ws)
        ws[WS_FAULT] = 1.0
        return AXLE_NONE
    ws[WS_FAULT] = 0.0
    _band_ltr(ltr, True, ws, wc)
    axle = 0
    mag = -np.inf
    for j in range(N_GROUPS):  # a lift-off (|LTR| 1, or airborne) that persists: |LTR| 1
        if ws[WS_LIFT + j] >= wc[WC_LIFTOFF]:
            m = 1.0
        elif np.isfinite(ltr[j]):
            m = abs(ws[WS_BAND_LTR + j])
        else:
            continue  # airborne for less than the persistence: skipped
        if m > mag:  # the first of equal maxima
            mag, axle = m, j
    tt = max(0.0, ttr) if math.isfinite(ttr) else np.inf
    confirmation = ws[WS_CONFIRM : WS_CONFIRM + N_LEVELS]
    up = confirmed_level(t, _level_of(mag, tt, wc, 0.0, 1.0), confirmation, wc[WC_CONFIRM])
    down = _level_of(mag, tt, wc, wc[WC_LTR_HYST], 1.0 + wc[WC_TTR_HYST])
    level = int(ws[WS_LEVEL])
    if up > level:
        ws[WS_LEVEL] = up
        ws[WS_T_ENTERED] = t
        ws[WS_UNSUPPORTED] = np.inf
    elif down >= level:
        ws[WS_UNSUPPORTED] = np.inf
    else:
        ws[WS_UNSUPPORTED] = min(ws[WS_UNSUPPORTED], t)
        if t - ws[WS_T_ENTERED] >= wc[WC_MIN_HOLD] and t - ws[WS_UNSUPPORTED] >= wc[WC_RELEASE]:
            ws[WS_LEVEL] = max(down, up)
            ws[WS_T_ENTERED] = t
            ws[WS_UNSUPPORTED] = np.inf
    return axle


class WarningStateMachine:
    """The warning levels with hysteresis and minimum hold (see the module docstring):
    a holder of the state and thresholds of :func:`warning_update`, which it calls.

    config: the thresholds (default: :class:`WarningConfig` defaults; use
    :meth:`WarningConfig.from_vehicle` for the vehicle file's); on_event: called
    with each :class:`WarningEvent` (a level change).
    """

    def __init__(
        self,
        config: WarningConfig | None = None,
        *,
        on_event: Callable[[WarningEvent], None] | None = None,
    ) -> None:
        self.config = config if config is not None else WarningConfig()
        self.on_event = on_event
        self.settings = warning_settings(self.config)
        """The packed thresholds (:func:`warning_settings`)."""
        self.state = np.empty(N_WS)
        """The state (fields WS_*), updated in place by :func:`warning_update`."""
        warning_reset(self.state)
        band_reset(self.state)
        self.reported = WarningLevel.NONE
        """The level of the last state handed out: a change against it is an event, so a
        reset (the frames' clock stepped back) that dropped the level shows at the next
        cycle."""

    @classmethod
    def from_vehicle(
        cls, vehicle: Vehicle, *, on_event: Callable[[WarningEvent], None] | None = None
    ) -> WarningStateMachine:
        """A machine configured by the vehicle file's ``[warning]`` table."""
        return cls(WarningConfig.from_vehicle(vehicle), on_event=on_event)

    @property
    def level(self) -> WarningLevel:
        """The current output level."""
        return WarningLevel(int(self.state[WS_LEVEL]))

    @property
    def sensor_fault(self) -> bool:
        """The last cycle's estimate was invalid: the warning is suppressed."""
        return bool(self.state[WS_FAULT])

    def reset(self) -> None:
        """Back to level None, no hold running (no event now: the next state reports the
        drop); the band filters run on."""
        warning_reset(self.state)

    def update(
        self,
        t: float,
        ltr_axles: Sequence[float] | np.ndarray,
        ttr: float | None,
        valid: bool,
        *,
        ltr_vehicle: float = math.nan,
    ) -> WarningState:
        """One cycle.

        t: time [s], monotonic; ltr_axles: signed LTR per axle group (3,) [-];
        ttr: time to rollover [s], None when none within the horizon; valid: the
        estimate can be trusted; ltr_vehicle: the vehicle LTR [-], passed through
        to the state for reporting.
        """
        la = np.asarray(ltr_axles, float).reshape(N_GROUPS)
        tt = math.inf if ttr is None else ttr
        axle = warning_update(t, la, tt, valid, self.state, self.settings)
        return self.state_of(t, la, ttr, axle, ltr_vehicle)

    def state_of(
        self,
        t: float,
        ltr_axles: np.ndarray,
        ttr: float | None,
        axle: int,
        ltr_vehicle: float,
    ) -> WarningState:
        """The :class:`WarningState` of a cycle that :func:`warning_update` has just run
        (axle: its return), and its event (a level other than the last one reported)
        passed to ``on_event``."""
        level = self.level
        prev, self.reported = self.reported, level
        ttr_out = None if ttr is None or not math.isfinite(ttr) else max(0.0, float(ttr))
        state = WarningState(
            t=t,
            level=level,
            name=level.label,
            ltr_critical=math.nan if axle == AXLE_NONE else float(ltr_axles[axle]),
            ltr_vehicle=float(ltr_vehicle),
            ttr=ttr_out,
            axle=axle,
            sensor_fault=self.sensor_fault,
            changed=level != prev,
            ltr_band=(
                (math.nan, math.nan, math.nan)
                if self.sensor_fault
                else tuple(float(x) for x in self.state[WS_BAND_LTR : WS_BAND_LTR + N_GROUPS])
            ),
        )
        event = state.event
        if event is not None and self.on_event is not None:
            self.on_event(event)
        return state


__all__ = [
    "AXLE_NONE",
    "LEVEL_NAMES",
    "N_LEVELS",
    "WarningConfig",
    "WarningEvent",
    "WarningLevel",
    "WarningState",
    "WarningStateMachine",
    "band_reset",
    "confirmed_level",
    "reset_confirmation",
    "warning_reset",
    "warning_settings",
    "warning_update",
]
