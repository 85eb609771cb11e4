"""The demo's live terminal view (rich), and its plain-line form for pipes and logs.

It reads :class:`service.onboard.runtime.LiveView` snapshots, which the service replaces as
a whole once per cycle, so the view never sees a half-updated cycle and never
holds the service's loop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

from rich.console import Console, Group
from rich.logging import RichHandler
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from service.estimation.warning import LEVEL_NAMES, WarningConfig
from service.onboard.runtime import LiveView

AXLES = ("steer", "drive", "trailer")
WHEELS = ("steer L", "steer R", "drive L", "drive R", "trailer L", "trailer R")
LEVEL_STYLES = ("green", "yellow", "dark_orange", "bold white on red")
BAR_WIDTH = 40
"""Characters of one |LTR| bar (|LTR| 0..1)."""


def figure(value: float | None, spec: str) -> str:
    """A figure for a terminal in ``format`` spec ``spec``; "—" for a missing (None) or
    non-finite one, which no cycle has given (never a made-up number)."""
    return "—" if value is None or not math.isfinite(value) else format(value, spec)


def _address(sa: int | None) -> str:
    return "none" if sa is None else f"{sa:#04x}"


def ltr_bar(ltr: float, bands: WarningConfig) -> Text:
    """|LTR| as a bar over the warning bands: green below Caution, then yellow,
    orange and red; the band edges are marked with ``|``."""
    text = Text()
    mag = abs(ltr) if math.isfinite(ltr) else 0.0
    edges = (bands.caution_ltr, bands.warning_ltr, bands.critical_ltr)
    for k in range(BAR_WIDTH):
        x = (k + 0.5) / BAR_WIDTH
        level = sum(x >= e for e in edges)
        edge = any(abs(x - e) < 0.5 / BAR_WIDTH for e in edges)
        char = "█" if x <= mag else ("|" if edge else "·")
        text.append(char, style=LEVEL_STYLES[level] if x <= mag else "grey50")
    return text


def render(view: LiveView, bands: WarningConfig, header: str) -> Panel:
    """One frame of the live view."""
    result = view.result
    level = int(result.warning.level) if result is not None else 0
    title = Text(f"{header}   drive time {figure(view.drive_s, '.2f')} s   state {view.state.name}")
    warn = Text(f"  {LEVEL_NAMES[level].upper()}  ", style=LEVEL_STYLES[level])
    if result is not None and result.ttr is not None:
        warn.append(f"  time to rollover {result.ttr:.2f} s")
    if result is not None and result.warning.sensor_fault:
        warn.append("  (estimate not valid: warnings suppressed)", style="bold red")
    ltr_table = Table(show_header=True, box=None, pad_edge=False)
    ltr_table.add_column("LTR")
    ltr_table.add_column("raw", justify="right")
    ltr_table.add_column("band", justify="right")
    ltr_table.add_column(
        f"|band LTR| 0 … 1   levels {bands.caution_ltr:g} / {bands.warning_ltr:g} / "
        f"{bands.critical_ltr:g}"
    )
    ltrs = result.estimate.ltr_axles if result is not None else [math.nan] * 3
    band = result.warning.ltr_band if result is not None else (math.nan,) * 3
    for name, value, decided in zip(AXLES, ltrs, band, strict=True):
        ltr_table.add_row(
            name, figure(float(value), "+.3f"), figure(decided, "+.3f"), ltr_bar(decided, bands)
        )
    if result is not None:  # the warning decides per axle group: no band for the vehicle
        v = result.estimate.ltr_vehicle
        ltr_table.add_row("vehicle", figure(float(v), "+.3f"), "", "")
    loads = Table(show_header=True, box=None, pad_edge=False)
    for name in WHEELS:
        loads.add_column(name, justify="right")
    fn = result.estimate.fn if result is not None else [math.nan] * 6
    loads.add_row(*(figure(float(f) / 1e3, ".1f") + " kN" for f in fn))
    status = view.status
    counters = Text(
        f"rx {view.frames_rx} ({view.rx_rate:.0f}/s)   tx {view.frames_tx} ({view.tx_rate:.0f}/s)"
    )
    if status is not None:
        counters.append(
            f"   dropped {status.frames_dropped}   E2E errors {status.e2e_errors}   "
            f"overruns {status.cycle_overruns}   SA {_address(status.source_address)}   "
            f"DTCs {', '.join(status.active_dtcs) or 'none'}"
        )
    frames = Table(show_header=True, box=None, pad_edge=False)
    frames.add_column("output frame")
    frames.add_column("data (latest)")
    for name, data in sorted(view.latest_tx.items()):
        frames.add_row(name, data)
    return Panel(Group(title, warn, ltr_table, loads, counters, frames), title="rollover demo")


class PlainView:
    """The view as plain lines (stdout not a terminal): one a second and one per
    warning-level change."""

    def __init__(self, stream: TextIO, period_s: float = 1.0) -> None:
        self.stream = stream
        self.period_s = period_s
        self._next_t = -math.inf
        self._level = 0

    def update(self, view: LiveView) -> None:
        """Print a line if one is due."""
        result = view.result
        if result is None or not math.isfinite(view.t):
            return
        level = int(result.warning.level)
        if level != self._level:
            self.stream.write(
                f"t={view.drive_s:.2f} level {LEVEL_NAMES[self._level]} -> {LEVEL_NAMES[level]} "
                f"(axle {AXLES[result.warning.axle] if result.warning.axle < 3 else 'none'}, "
                f"LTR {figure(result.warning.ltr_critical, '+.3f')})\n"
            )
            self._level = level
        if view.drive_s >= self._next_t:
            self._next_t = view.drive_s + self.period_s
            ltr = " ".join(figure(float(x), "+.3f") for x in result.estimate.ltr_axles)
            self.stream.write(
                f"t={view.drive_s:.2f} {view.state.name} LTR {ltr} level {LEVEL_NAMES[level]} "
                f"rx {view.frames_rx} tx {view.frames_tx}\n"
            )
        self.stream.flush()


@contextmanager
def logs_through(console: Console) -> Iterator[None]:
    """Route every log record through ``console`` while a rich ``Live`` view owns it:
    rich prints the record above the panel and redraws the panel below, so that a log
    line never tears it (a plain stderr handler wrote into the middle of the frame).
    The root logger's handlers are restored on exit."""
    root = logging.getLogger()
    saved = root.handlers[:]
    handler = RichHandler(console=console, show_path=False, log_time_format="%H:%M:%S")
    handler.setLevel(min((h.level for h in saved), default=logging.NOTSET))
    root.handlers = [handler]
    try:
        yield
    finally:
        root.handlers = saved
