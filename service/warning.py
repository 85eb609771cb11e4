"""The rollover warning state machine: None / Caution / Warning / Critical.

Inputs each cycle: the signed LTR of each axle group (steer, drive, trailer) [-],
the time-to-rollover TTR [s] (None: none within the horizon) and the validity of
the estimate. |LTR| is max_j |LTR_j| over the axle groups that carry load (an
airborne group, NaN, is skipped); that group is the *critical axle*.

Level L ∈ {Caution, Warning, Critical} has an LTR threshold λ_L and, for Warning
and Critical, a TTR threshold τ_L (defaults: λ = 0.5 / 0.7 / 0.85,
τ = – / 1.5 / 0.75 s).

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
from service.params import N_GROUPS, Vehicle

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
:class:`service.ttr.TtrConfig`)."""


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
}
"""Rules of the ``[warning]`` numbers (:func:`service.params.check_fields`); the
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
    is raised [s], ≥ 0 (0: at the first demanding cycle).
    """

    caution_ltr: float = 0.5
    warning_ltr: float = 0.7
    critical_ltr: float = 0.85
    warning_ttr_s: float = 1.5
    critical_ttr_s: float = 0.75
    ltr_hysteresis: float = 0.05
    ttr_hysteresis: float = 0.10
    min_hold_s: float = 0.5
    release_s: float = 0.3
    confirm_s: float = 0.05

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
        unknown keys are errors, ``[warning.ttr]`` is :class:`service.ttr.TtrConfig`'s."""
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
    the level differs from the previous cycle's.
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

    @property
    def event(self) -> WarningEvent | None:
        """The ``/warning`` event of this cycle, if the level changed."""
        if not self.changed:
            return None
        return WarningEvent(self.t, self.level, self.ltr_critical, self.ttr, self.axle)


class WarningStateMachine:
    """The warning levels with hysteresis and minimum hold (see the module docstring).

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
        self.level = WarningLevel.NONE
        self.t_entered = -math.inf
        self.sensor_fault = False
        self.unsupported_since = math.inf
        """Frame time since when the current level has been unsupported [s] (inf: it is)."""
        self.confirmation = np.empty(N_LEVELS)
        """The entry confirmation's state (:func:`confirmed_level`)."""
        reset_confirmation(self.confirmation)

    @classmethod
    def from_vehicle(
        cls, vehicle: Vehicle, *, on_event: Callable[[WarningEvent], None] | None = None
    ) -> WarningStateMachine:
        """A machine configured by the vehicle file's ``[warning]`` table."""
        return cls(WarningConfig.from_vehicle(vehicle), on_event=on_event)

    def reset(self) -> None:
        """Back to level None, no hold running (no event is emitted)."""
        self.level = WarningLevel.NONE
        self.t_entered = -math.inf
        self.sensor_fault = False
        self.unsupported_since = math.inf
        reset_confirmation(self.confirmation)

    def _demanded(self, mag: float, ttr: float) -> WarningLevel:
        """Highest level whose entry condition holds."""
        c = self.config
        for lv in (WarningLevel.CRITICAL, WarningLevel.WARNING, WarningLevel.CAUTION):
            if mag >= c.ltr_threshold(lv) or ttr <= c.ttr_threshold(lv):
                return lv
        return WarningLevel.NONE

    def _supported(self, mag: float, ttr: float) -> WarningLevel:
        """Highest level whose stay (hysteresis) condition holds."""
        c = self.config
        for lv in (WarningLevel.CRITICAL, WarningLevel.WARNING, WarningLevel.CAUTION):
            if mag >= c.ltr_threshold(lv) - c.ltr_hysteresis or ttr <= c.ttr_threshold(lv) * (
                1.0 + c.ttr_hysteresis
            ):
                return lv
        return WarningLevel.NONE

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
        prev = self.level
        la = np.asarray(ltr_axles, float).reshape(N_GROUPS)
        finite = np.isfinite(la)
        ttr_out = None if ttr is None or not math.isfinite(ttr) else max(0.0, float(ttr))
        if not valid or not finite.any():
            self.level = WarningLevel.NONE
            self.t_entered = -math.inf
            self.unsupported_since = math.inf
            reset_confirmation(self.confirmation)
            self.sensor_fault = True
            return self._emit(t, prev, math.nan, ltr_vehicle, ttr_out, AXLE_NONE)
        self.sensor_fault = False
        # a group with no load at all (NaN LTR) in a valid estimate is airborne: |LTR| 1
        mags = np.where(finite, np.abs(la), 1.0)
        axle = int(np.argmax(mags))
        mag = float(mags[axle])
        tt = math.inf if ttr_out is None else ttr_out
        up = WarningLevel(
            confirmed_level(
                t, int(self._demanded(mag, tt)), self.confirmation, self.config.confirm_s
            )
        )
        down = self._supported(mag, tt)
        if up > self.level:
            self.level = up
            self.t_entered = t
            self.unsupported_since = math.inf
        elif down >= self.level:
            self.unsupported_since = math.inf
        else:
            self.unsupported_since = min(self.unsupported_since, t)
            c = self.config
            if t - self.t_entered >= c.min_hold_s and t - self.unsupported_since >= c.release_s:
                self.level = max(down, up)
                self.t_entered = t
                self.unsupported_since = math.inf
        return self._emit(t, prev, float(la[axle]), ltr_vehicle, ttr_out, axle)

    def _emit(
        self, t: float, prev: WarningLevel, ltr_c: float, ltr_v: float, ttr: float | None, axle: int
    ) -> WarningState:
        level = self.level
        state = WarningState(
            t=t,
            level=level,
            name=level.label,
            ltr_critical=ltr_c,
            ltr_vehicle=float(ltr_v),
            ttr=ttr,
            axle=axle,
            sensor_fault=self.sensor_fault,
            changed=level != prev,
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
    "confirmed_level",
    "reset_confirmation",
]
