"""The drive report of ``rollover analyze --report DIR``: PNG figures, one HTML page, the JSON.

:func:`write_report` writes into ``DIR``:

* ``ltr.png``: the Load Transfer Ratio of each axle group and of the vehicle [-]
  over time, the caution / warning / critical |LTR| bands shaded on both signs,
  |LTR| = 1 (wheel lift-off) dashed, and above it a strip with the warnings
  (one span per warning, in the colour of its level) and the cycles without a
  valid estimate (grey);
* ``wheel_loads.png``: the six vertical tyre forces [kN], one panel per axle
  group, left and right: the live (causal) estimate, the smoothed one and the
  simulator's truth where the drive has them, and the estimated static wheel
  load (half the static axle load of the summary);
* ``roll.png``: the measured roll angle [deg] and the speed [km/h];
* ``road.png``: the road profile the estimator sees under each wheel [mm],
  over the distance travelled (∫v dt) or, with no speed, over time;
* ``summary.json``: the drive's summary (CLI.md ``analyze`` JSON; non-finite
  numbers as ``null``);
* ``report.html``: one self-contained page (inline CSS, the figures as base64
  ``data:`` URIs, no external resource, no script) with the summary tables and
  the figures; it opens from a mail attachment or an archive as well.

Long drives are decimated for plotting by a min/max envelope
(:func:`envelope`): at most ``2·PLOT_BINS`` points per line, every peak kept
(a stride would miss a 10 ms spike), so an hour of 100 Hz cycles (360 000
points) plots as fast and as small as a minute. Cycles without a valid estimate
are gaps in the estimated channels (LTR, wheel loads, road), not zeros.

The figures use matplotlib's object API (:class:`matplotlib.figure.Figure`
rendered by Agg), never pyplot: no display, no global figure state, safe in
the worker processes of fleet mode.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from service.errors import LogError
from service.estimation.warning import LEVEL_NAMES
from service.jsonsafe import json_safe

if TYPE_CHECKING:
    from service.analysis.drive import DriveAnalysis, DriveSeries

__all__ = [
    "AXLE_NAMES",
    "LEVEL_COLOURS",
    "PLOT_BINS",
    "WHEEL_NAMES",
    "envelope",
    "write_report",
]

_log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

AXLE_NAMES: Final = ("steer", "drive", "trailer")
"""The axle groups in the order of ``ltr_axles`` and of the wheel columns."""
SIDE_NAMES: Final = ("left", "right")
WHEEL_NAMES: Final = tuple(f"{a} {s}" for a in AXLE_NAMES for s in SIDE_NAMES)
"""The six wheels in the order of ``fn`` and ``road``: steer L/R, drive L/R, trailer L/R."""

PLOT_BINS: Final = 2000
"""Envelope bins per plotted line: about two points per pixel of a 1200 px wide figure."""

LEVEL_COLOURS: Final = {1: "#E8B500", 2: "#EF7D00", 3: "#C8102E"}
"""Warning level -> colour (amber, orange, red), in the bands, the strip and the tables."""
_BAND_ALPHA: Final = {1: 0.16, 2: 0.20, 3: 0.22}
_AXLE_COLOURS: Final = ("#0072B2", "#009E73", "#7B3294")  # blue, green, purple (Okabe-Ito-like)
_SIDE_COLOURS: Final = ("#0072B2", "#D55E00")  # left blue, right vermillion
_INVALID_COLOUR: Final = "#9E9E9E"
_DPI: Final = 100
_WIDTH_IN: Final = 12.0
_G: Final = 9.80665  # standard gravity [m/s²], kg -> N
_MAX_WARNING_ROWS: Final = 200  # warnings listed in the HTML table; the JSON has them all
_LABEL_SPACING: Final = 0.06  # least distance of two axle labels in the strip [time axis]


def envelope(
    x: npt.ArrayLike, y: npt.ArrayLike, bins: int = PLOT_BINS
) -> tuple[FloatArray, FloatArray]:
    """Min/max envelope of the line ``y(x)`` for plotting: at most ``2·bins`` points.

    The samples are split into ``bins`` consecutive runs of equal count; each
    run keeps its smallest and its largest finite sample, in the order they
    occur and each at its own ``x``, so the decimated line reaches every peak
    of the original and ``x`` stays non-decreasing. A run with no finite sample
    gives a NaN pair: a gap in the line. Inputs of at most ``2·bins`` samples
    are returned unchanged (as float arrays). ``x``, ``y``: 1-D, same length,
    any units.
    """
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    n = ya.size
    if n <= 2 * bins:
        return xa, ya
    per_bin = math.ceil(n / bins)
    n_bins = math.ceil(n / per_bin)
    pad = n_bins * per_bin - n
    yb = np.concatenate([ya, np.full(pad, np.nan)]).reshape(n_bins, per_bin)
    xb = np.concatenate([xa, np.full(pad, xa[-1])]).reshape(n_bins, per_bin)
    finite = np.isfinite(yb)
    i_lo = np.argmin(np.where(finite, yb, np.inf), axis=1)
    i_hi = np.argmax(np.where(finite, yb, -np.inf), axis=1)
    pick = np.sort(np.stack([i_lo, i_hi], axis=1), axis=1)
    rows = np.arange(n_bins)[:, None]
    return xb[rows, pick].ravel(), yb[rows, pick].ravel()


def write_report(analysis: DriveAnalysis, out_dir: Path) -> Path:
    """Write the report of one analysed drive into ``out_dir`` and return the HTML's path.

    ``out_dir`` is created if missing (with its parents); files of an earlier
    report there are replaced. Raises :class:`LogError` (one line naming the
    folder or file) when they cannot be written.
    """
    out_dir = Path(out_dir)
    summary = json_safe(analysis.summary)
    series = analysis.series
    caution, warning, critical = (float(v) for v in analysis.thresholds)
    figures = _Figures(series, summary, (caution, warning, critical))
    pngs = {
        "ltr": figures.ltr(),
        "wheel_loads": figures.wheel_loads(),
        "roll": figures.roll(),
        "road": figures.road(),
    }
    page = _html_page(summary, pngs, figures.captions, (caution, warning, critical))
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, png in pngs.items():
            (out_dir / f"{name}.png").write_bytes(png)
        (out_dir / "summary.json").write_text(
            json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
        html_path = out_dir / "report.html"
        html_path.write_text(page, encoding="utf-8")
    except OSError as exc:
        where = exc.filename or out_dir
        raise LogError(f"{where}: cannot write the report: {exc.strerror or exc}") from exc
    _log.info(
        "report of %s: %s (%d figures, %.0f kB)",
        summary.get("input", "drive"),
        html_path,
        len(pngs),
        len(page) / 1024,
    )
    return html_path


# --------------------------------------------------------------------------- figures


@dataclass(frozen=True)
class _TimeAxis:
    """Time as plotted: seconds for short drives, minutes beyond 20 min."""

    scale: float  # plotted value = t [s] / scale
    label: str

    @classmethod
    def of(cls, t: FloatArray) -> _TimeAxis:
        """The axis for a drive of time stamps ``t`` [s]."""
        span = float(t[-1] - t[0]) if t.size else 0.0
        return cls(60.0, "time [min]") if span > 1200.0 else cls(1.0, "time [s]")


def _runs(mask: npt.NDArray[np.bool_], t: FloatArray) -> list[tuple[float, float]]:
    """(start, duration) [s] of each run of True in ``mask`` over the cycle times ``t``."""
    if not mask.any():
        return []
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.01
    edges = np.diff(mask.astype(np.int8), prepend=np.int8(0), append=np.int8(0))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(float(t[s]), float(t[e] - t[s]) + step) for s, e in zip(starts, ends, strict=True)]


def _png(fig: Figure) -> bytes:
    """The figure as PNG bytes at the report's resolution."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return buf.getvalue()


def _no_data(fig: Figure, what: str) -> bytes:
    """A figure that says there is nothing to plot."""
    ax = fig.add_subplot()
    ax.set_axis_off()
    ax.text(0.5, 0.5, f"{what}: no cycles in this drive", ha="center", va="center", fontsize=14)
    return _png(fig)


def _axle_label(axle: Any) -> str:
    """The axle of a warning (0 steer, 1 drive, 2 trailer, 3 or None: none) as a word."""
    if isinstance(axle, int) and 0 <= axle < len(AXLE_NAMES):
        return AXLE_NAMES[axle]
    if axle is None or axle == len(AXLE_NAMES):
        return "—"
    return str(axle)


class _Figures:
    """The four figures of a drive, each as PNG bytes, and their captions."""

    def __init__(
        self,
        series: DriveSeries,
        summary: Mapping[str, Any],
        thresholds: tuple[float, float, float],
    ) -> None:
        self.s = series
        self.summary = summary
        self.thresholds = thresholds
        self.t = np.asarray(series.t, dtype=np.float64)
        self.n = self.t.size
        self.time = _TimeAxis.of(self.t)
        self.tp = self.t / self.time.scale
        self.valid = np.asarray(series.valid, dtype=bool)
        self.captions: dict[str, str] = {}

    def _estimated(self, values: npt.ArrayLike) -> FloatArray:
        """An estimated channel with the cycles of no valid estimate as NaN (gaps)."""
        out = np.array(values, dtype=np.float64)
        out[~self.valid] = np.nan
        return out

    def _line(self, ax: Axes, x: FloatArray, y: FloatArray, **style: Any) -> None:
        """Plot ``y(x)`` through its min/max envelope."""
        xe, ye = envelope(x, y)
        ax.plot(xe, ye, **style)

    def _finish(self, ax: Axes, xlabel: str) -> None:
        ax.set_xlabel(xlabel)
        if self.n:
            ax.set_xlim(float(self.tp[0]), float(self.tp[-1]))

    # -- (a) LTR ----------------------------------------------------------------
    def ltr(self) -> bytes:
        """LTR per axle group and of the vehicle, the bands, the warnings and the gaps."""
        caution, warning, critical = self.thresholds
        fig = Figure(figsize=(_WIDTH_IN, 5.6), layout="constrained")
        self.captions["ltr"] = (
            f"Load transfer ratio LTR = (F<sub>right</sub> − F<sub>left</sub>) / "
            f"(F<sub>right</sub> + F<sub>left</sub>) per axle group and of the vehicle "
            f"(+: load moved onto the right wheels). "
            f"Shaded: caution |LTR| ≥ {caution:.2f}, warning ≥ {warning:.2f}, "
            f"critical ≥ {critical:.2f}; dashed: |LTR| = 1, wheel lift-off. "
            f"Strip above: the warnings raised (level colour) and the cycles without a "
            f"valid estimate (grey)."
        )
        if not self.n:
            return _no_data(fig, "Load transfer ratio")
        strip, ax = fig.subplots(2, 1, sharex=True, height_ratios=(1.0, 5.0))
        bounds = (caution, warning, critical, 1.0)
        for level in (1, 2, 3):
            lo, hi = bounds[level - 1], bounds[level]
            for sign in (1.0, -1.0):
                ax.axhspan(
                    sign * lo,
                    sign * hi,
                    color=LEVEL_COLOURS[level],
                    alpha=_BAND_ALPHA[level],
                    lw=0,
                )
        for sign in (1.0, -1.0):
            ax.axhline(sign, color="#444444", lw=0.9, ls="--")
        ax.axhline(0.0, color="#444444", lw=0.6)
        ltr = self._estimated(self.s.ltr_axles)
        for j, name in enumerate(AXLE_NAMES):
            self._line(ax, self.tp, ltr[:, j], color=_AXLE_COLOURS[j], lw=1.0, label=name)
        self._line(
            ax,
            self.tp,
            self._estimated(self.s.ltr_vehicle),
            color="#222222",
            lw=1.1,
            ls=(0, (4, 2)),
            label="vehicle",
        )
        peak = float(np.nanmax(np.abs(ltr), initial=0.0)) if np.isfinite(ltr).any() else 0.0
        lim = max(1.08, 1.05 * peak)
        ax.set_ylim(-lim, lim)
        ax.set_ylabel("LTR [-]   (+: load on the right)")
        max_ltr = self.summary.get("max_abs_ltr")
        title = "Load transfer ratio per axle group"
        if isinstance(max_ltr, int | float):
            title += f" — max |LTR| {max_ltr:.3f}"
        ax.set_title(title, loc="left", fontsize=11)
        ax.grid(True, color="#dddddd", lw=0.5)
        handles, _ = ax.get_legend_handles_labels()
        handles += [
            Patch(color=LEVEL_COLOURS[1], alpha=0.6, label=f"caution ≥ {caution:.2f}"),
            Patch(color=LEVEL_COLOURS[2], alpha=0.6, label=f"warning ≥ {warning:.2f}"),
            Patch(color=LEVEL_COLOURS[3], alpha=0.6, label=f"critical ≥ {critical:.2f}"),
            Patch(color=_INVALID_COLOUR, label="no valid estimate"),
        ]
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
        self._warning_strip(strip)
        self._finish(ax, self.time.label)
        return _png(fig)

    def _warning_strip(self, strip: Axes) -> None:
        """The warnings (upper row, level colour) and the invalid cycles (lower row)."""
        warnings = [w for w in self.summary.get("warnings") or [] if isinstance(w, Mapping)]
        for level in (1, 2, 3):
            spans = [
                (
                    float(w["t_start"]) / self.time.scale,
                    max(float(w["t_end"]) - float(w["t_start"]), 0.0) / self.time.scale,
                )
                for w in warnings
                if w.get("level") == level
                and w.get("t_start") is not None
                and w.get("t_end") is not None
            ]
            if spans:
                strip.broken_barh(spans, (1.1, 0.8), color=LEVEL_COLOURS[level], lw=0)
        # the axle of a warning, above its span; one label per 6 % of the time axis at most
        span = float(self.t[-1] - self.t[0]) or 1.0
        last = -math.inf
        for w in warnings:
            start = w.get("t_start")
            if not isinstance(start, int | float) or start - last < _LABEL_SPACING * span:
                continue
            last = float(start)
            strip.text(
                last / self.time.scale,
                2.0,
                f" {_axle_label(w.get('axle'))}",
                fontsize=7,
                va="bottom",
                ha="left",
                color="#333333",
            )
        gaps = [(s / self.time.scale, d / self.time.scale) for s, d in _runs(~self.valid, self.t)]
        if gaps:
            strip.broken_barh(gaps, (0.1, 0.8), color=_INVALID_COLOUR, lw=0)
        strip.set_ylim(0.0, 2.9)
        strip.set_yticks([0.5, 1.5], ["no estimate", "warnings"], fontsize=8)
        strip.tick_params(axis="x", labelbottom=False)
        strip.grid(True, axis="x", color="#dddddd", lw=0.5)
        strip.set_title(
            f"{len(warnings)} warning{'s' if len(warnings) != 1 else ''}",
            loc="right",
            fontsize=9,
        )

    # -- (b) wheel loads --------------------------------------------------------
    def wheel_loads(self) -> bytes:
        """The six wheel loads [kN]: live, smoothed and truth where present, static."""
        fig = Figure(figsize=(_WIDTH_IN, 7.8), layout="constrained")
        kinds = ["live estimate (faint)"]
        if self.s.fn_smoothed is not None:
            kinds.append("smoothed (solid)")
        if self.s.truth_fn is not None:
            kinds.append("truth (thin black)")
        self.captions["wheel_loads"] = (
            "Vertical tyre forces F<sub>n</sub> [kN] per wheel, left blue, right vermillion: "
            + ", ".join(kinds)
            + "; grey dash-dot: the estimated static wheel load (half the static axle load)."
        )
        if not self.n:
            return _no_data(fig, "Wheel loads")
        axes = fig.subplots(3, 1, sharex=True)
        live = self._estimated(self.s.fn) / 1000.0
        smoothed = (
            None if self.s.fn_smoothed is None else self._estimated(self.s.fn_smoothed) / 1000.0
        )
        truth = None if self.s.truth_fn is None else np.asarray(self.s.truth_fn, float) / 1000.0
        static = self.summary.get("axle_load_static_kg")
        for a, ax in enumerate(axes):
            for side in (0, 1):
                w = 2 * a + side
                colour = _SIDE_COLOURS[side]
                name = SIDE_NAMES[side]
                faint = smoothed is not None
                self._line(
                    ax,
                    self.tp,
                    live[:, w],
                    color=colour,
                    lw=0.6 if faint else 0.9,
                    alpha=0.45 if faint else 1.0,
                    label=f"{name} live",
                )
                if smoothed is not None:
                    self._line(
                        ax, self.tp, smoothed[:, w], color=colour, lw=1.2, label=f"{name} smoothed"
                    )
            if truth is not None:  # on top of the estimates, thin, both sides
                for side in (0, 1):
                    self._line(
                        ax,
                        self.tp,
                        truth[:, 2 * a + side],
                        color="#111111",
                        lw=0.7,
                        zorder=3,
                        label="truth" if side == 0 else None,
                    )
            if isinstance(static, Sequence) and len(static) == 3 and static[a] is not None:
                ax.axhline(
                    float(static[a]) * _G / 2000.0,
                    color="#777777",
                    lw=1.0,
                    ls="-.",
                    label="static (est.)",
                )
            ax.set_ylabel("F$_n$ [kN]")
            ax.set_title(f"{AXLE_NAMES[a]} axle group", loc="left", fontsize=10)
            ax.grid(True, color="#dddddd", lw=0.5)
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
        self._finish(axes[-1], self.time.label)
        return _png(fig)

    # -- (c) roll and speed -----------------------------------------------------
    def roll(self) -> bytes:
        """The measured roll angle [deg] and the speed [km/h]."""
        fig = Figure(figsize=(_WIDTH_IN, 4.8), layout="constrained")
        self.captions["roll"] = (
            "Measured roll angle of the sprung mass [deg] (ISO 8855: + lowers the right side) "
            "and the vehicle speed [km/h]."
        )
        if not self.n:
            return _no_data(fig, "Roll angle")
        ax_roll, ax_speed = fig.subplots(2, 1, sharex=True, height_ratios=(3.0, 2.0))
        self._line(
            ax_roll, self.tp, np.degrees(np.asarray(self.s.roll, float)), color="#0072B2", lw=1.0
        )
        ax_roll.axhline(0.0, color="#444444", lw=0.6)
        ax_roll.set_ylabel("roll angle [deg]")
        ax_roll.set_title("Roll angle", loc="left", fontsize=10)
        ax_roll.grid(True, color="#dddddd", lw=0.5)
        self._line(
            ax_speed, self.tp, np.asarray(self.s.speed, float) * 3.6, color="#333333", lw=1.0
        )
        ax_speed.set_ylabel("speed [km/h]")
        top = float(np.nanmax(self.s.speed, initial=0.0)) * 3.6 if self.n else 0.0
        ax_speed.set_ylim(0.0, max(10.0, 1.15 * top))
        ax_speed.grid(True, color="#dddddd", lw=0.5)
        self._finish(ax_speed, self.time.label)
        return _png(fig)

    # -- (d) road profile -------------------------------------------------------
    def road(self) -> bytes:
        """The estimated road under each wheel [mm] over distance (or time)."""
        fig = Figure(figsize=(_WIDTH_IN, 7.2), layout="constrained")
        speed = np.nan_to_num(np.asarray(self.s.speed, float), nan=0.0, posinf=0.0, neginf=0.0)
        if self.n > 1:
            steps = 0.5 * (speed[1:] + speed[:-1]) * np.diff(self.t)
            distance = np.concatenate([[0.0], np.cumsum(np.clip(steps, 0.0, None))])
        else:
            distance = np.zeros(self.n)
        if self.n and distance[-1] >= 1.0:
            km = distance[-1] > 5000.0
            x = distance / 1000.0 if km else distance
            xlabel = "distance [km]" if km else "distance [m]"
            along = "over the distance travelled (∫v dt)"
        else:
            x, xlabel, along = self.tp, self.time.label, "over time (no speed in the log)"
        iri = self.summary.get("iri_m_per_km")
        iri_text = ""
        if isinstance(iri, Sequence) and len(iri) == 2:
            iri_text = "; IRI " + ", ".join(
                f"{side} {v:.2f} m/km" if isinstance(v, int | float) else f"{side} —"
                for side, v in zip(SIDE_NAMES, iri, strict=True)
            )
        self.captions["road"] = (
            f"Road profile estimated under each wheel [mm], {along}, left blue, right "
            f"vermillion{iri_text}."
        )
        if not self.n:
            return _no_data(fig, "Road profile")
        axes = fig.subplots(3, 1, sharex=True)
        road = self._estimated(self.s.road) * 1000.0
        for a, ax in enumerate(axes):
            for side in (0, 1):
                self._line(
                    ax,
                    x,
                    road[:, 2 * a + side],
                    color=_SIDE_COLOURS[side],
                    lw=0.8,
                    alpha=0.9,
                    label=SIDE_NAMES[side],
                )
            ax.set_ylabel("road [mm]")
            ax.set_title(f"{AXLE_NAMES[a]} axle group", loc="left", fontsize=10)
            ax.grid(True, color="#dddddd", lw=0.5)
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9)
        axes[-1].set_xlabel(xlabel)
        if x.size:
            axes[-1].set_xlim(float(x[0]), float(x[-1]) if x[-1] > x[0] else float(x[0]) + 1.0)
        return _png(fig)


# --------------------------------------------------------------------------- HTML

_CSS: Final = """
body { font-family: "DejaVu Sans", "Segoe UI", Helvetica, Arial, sans-serif; color: #1d1d1d;
       background: #ffffff; margin: 0; }
main { max-width: 1220px; margin: 0 auto; padding: 16px 20px 40px; }
h1 { font-size: 22px; margin: 4px 0 2px; }
h2 { font-size: 17px; margin: 26px 0 8px; border-bottom: 1px solid #cfd6dd; padding-bottom: 3px; }
h3 { font-size: 14px; margin: 14px 0 6px; color: #38444f; }
p.input { font-family: "DejaVu Sans Mono", monospace; font-size: 13px; color: #45525e;
          margin: 0 0 8px; word-break: break-all; }
.tables { display: flex; flex-wrap: wrap; gap: 18px 28px; align-items: flex-start; }
table { border-collapse: collapse; font-size: 13px; }
th, td { padding: 3px 9px; border-bottom: 1px solid #e3e7eb; text-align: left;
         vertical-align: top; }
th { background: #f0f3f6; font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tbody tr:nth-child(even) td { background: #fafbfc; }
.lv { display: inline-block; min-width: 62px; padding: 0 6px; border-radius: 3px;
      color: #ffffff; font-weight: 600; text-align: center; }
.lv0 { background: #e3e7eb; color: #1d1d1d; font-weight: 400; }
.lv1 { background: #E8B500; color: #1d1d1d; } .lv2 { background: #EF7D00; }
.lv3 { background: #C8102E; }
.flag { color: #C8102E; font-weight: 600; } .ok { color: #1b7a3a; }
figure { margin: 8px 0 18px; }
figure img { display: block; width: 100%; height: auto; border: 1px solid #e3e7eb; }
figcaption { font-size: 12.5px; color: #45525e; margin-top: 4px; line-height: 1.4; }
p.note { font-size: 12.5px; color: #45525e; }
"""

_Fmt = Callable[[Any], str]


def _num(digits: int, unit: str = "") -> _Fmt:
    """A formatter of a number with ``digits`` decimals and an optional unit."""

    def fmt(value: Any) -> str:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return "—" if value is None else html.escape(str(value))
        text = f"{value:,.{digits}f}".replace(",", " ")
        return f"{text} {unit}".rstrip()

    return fmt


def _duration(value: Any) -> str:
    """Seconds as ``1 234.5 s (0:20:34)``."""
    if not isinstance(value, int | float):
        return "—"
    whole = round(value)
    return f"{value:,.1f} s ({whole // 3600}:{whole % 3600 // 60:02d}:{whole % 60:02d})".replace(
        ",", " "
    )


def _cells(values: Any, fmt: _Fmt, count: int) -> str:
    """``count`` numeric cells of ``values`` (a list), ``—`` where missing."""
    seq = list(values) if isinstance(values, Sequence) and not isinstance(values, str) else []
    seq += [None] * (count - len(seq))
    return "".join(f'<td class="num">{fmt(v)}</td>' for v in seq[:count])


def _level_badge(level: Any) -> str:
    """A warning level as a coloured badge with its name."""
    if isinstance(level, int) and 0 <= level < len(LEVEL_NAMES):
        return f'<span class="lv lv{level}">{LEVEL_NAMES[level]}</span>'
    return html.escape(str(level))


def _generic(value: Any) -> str:
    """Any summary value as text: numbers to 4 significant digits, containers as JSON."""
    if value is None:
        return "—"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, Mapping | list):
        return html.escape(json.dumps(value, separators=(", ", ": ")))
    return html.escape(str(value))


def _table(rows: Sequence[tuple[str, str]], head: tuple[str, str] | None = None) -> str:
    """A two-column table of (label, value HTML) rows."""
    thead = f"<thead><tr><th>{head[0]}</th><th>{head[1]}</th></tr></thead>" if head else ""
    body = "".join(f'<tr><th>{k}</th><td class="num">{v}</td></tr>' for k, v in rows)
    return f"<table>{thead}<tbody>{body}</tbody></table>"


class _Consumed(dict[str, Any]):
    """The summary, remembering which keys the page has shown (the rest go to 'other')."""

    def __init__(self, summary: Mapping[str, Any]) -> None:
        super().__init__(summary)
        self.shown: set[str] = set()

    def take(self, key: str) -> Any:
        self.shown.add(key)
        return self.get(key)


def _drive_table(s: _Consumed, thresholds: tuple[float, float, float]) -> str:
    rows: list[tuple[str, str]] = [
        ("duration", _duration(s.take("duration_s"))),
        ("frames (bad)", f"{_num(0)(s.take('frames'))} ({_num(0)(s.take('bad_frames'))})"),
        ("max |LTR|", _num(3)(s.take("max_abs_ltr"))),
        (
            "thresholds |LTR|",
            " / ".join(f"{v:.2f}" for v in thresholds) + " (caution / warning / critical)",
        ),
        ("warnings", str(len(s.take("warnings") or []))),
    ]
    overload = s.take("overload")
    if isinstance(overload, list) and overload:
        flags = ", ".join(html.escape(str(o)) for o in overload)
        rows.append(("overload", f'<span class="flag">{flags}</span>'))
    elif isinstance(overload, list):
        rows.append(("overload", '<span class="ok">none</span>'))
    rows.append(("gross weight (est.)", _num(0, "kg")(s.take("gross_kg"))))
    iri = s.take("iri_m_per_km")
    if isinstance(iri, Sequence) and len(iri) == 2:
        rows.append(("IRI left / right", " / ".join(_num(2)(v) for v in iri) + " m/km"))
    else:
        rows.append(("IRI", "— (profile too short or no speed)"))
    for key, label, fmt in (
        ("elapsed_s", "analysis time", _num(2, "s")),
        ("realtime_factor", "real-time factor", _num(0, "×")),
    ):
        if key in s:
            rows.append((label, fmt(s.take(key))))
    return "<div><h3>Drive</h3>" + _table(rows) + "</div>"


def _levels_table(s: _Consumed) -> str:
    til = s.take("time_in_level_s")
    if not isinstance(til, Mapping):
        return ""
    total = sum(v for v in til.values() if isinstance(v, int | float)) or 1.0
    body = ""
    for lv in range(len(LEVEL_NAMES)):
        secs = til.get(str(lv))
        share = 100.0 * secs / total if isinstance(secs, int | float) else None
        body += (
            f'<tr><th>{_level_badge(lv)}</th><td class="num">{_num(1, "s")(secs)}</td>'
            f'<td class="num">{_num(1, "%")(share)}</td></tr>'
        )
    return (
        "<div><h3>Time in level</h3><table><thead><tr><th>level</th><th>time</th>"
        f"<th>share</th></tr></thead><tbody>{body}</tbody></table></div>"
    )


def _wheel_table(s: _Consumed) -> str:
    head = "".join(f"<th>{w}</th>" for w in WHEEL_NAMES)
    body = ""
    for key, label, fmt in (
        ("wheel_load_mean_kn", "mean load [kN]", _num(2)),
        ("dlc", "dynamic load coefficient [-]", _num(3)),
        ("road_stress_factor", "road stress factor [-]", _num(3)),
    ):
        if key in s:
            body += f"<tr><th>{label}</th>{_cells(s.take(key), fmt, 6)}</tr>"
    axles = s.take("axle_load_static_kg")
    axle_body = "".join(f"<th>{a}</th>" for a in AXLE_NAMES)
    axle_table = (
        "<div><h3>Onboard weighing: static axle loads</h3><table><thead><tr><th></th>"
        f"{axle_body}</tr></thead><tbody><tr><th>load [kg]</th>"
        f"{_cells(axles, _num(0), 3)}</tr></tbody></table></div>"
    )
    return (
        "<div><h3>Per wheel</h3><table><thead><tr><th></th>"
        f"{head}</tr></thead><tbody>{body}</tbody></table></div>" + axle_table
    )


def _accuracy_table(s: _Consumed) -> str:
    acc = s.take("accuracy")
    if not isinstance(acc, Mapping):
        return ""
    known: dict[str, tuple[str, _Fmt]] = {
        "fn_nrmse_max": ("F<sub>n</sub> NRMSE, worst wheel (live)", _pct),
        "smoothed_fn_nrmse_max": ("F<sub>n</sub> NRMSE, worst wheel (smoothed)", _pct),
        "ltr_rmse": ("LTR RMSE [-]", _num(4)),
        "lead_time_s": ("warning lead time", _num(2, "s")),
        "false_alarms": ("false alarms", _num(0)),
    }
    rows = [(label, fmt(acc.get(k))) for k, (label, fmt) in known.items() if k in acc]
    per_wheel = ""
    for key, label in (("fn_nrmse", "live"), ("smoothed_fn_nrmse", "smoothed")):
        if isinstance(acc.get(key), Sequence):
            per_wheel += f"<tr><th>F<sub>n</sub> NRMSE {label}</th>{_cells(acc[key], _pct, 6)}</tr>"
    rows += [
        (html.escape(k), _generic(v))
        for k, v in acc.items()
        if k not in known and k not in ("fn_nrmse", "smoothed_fn_nrmse")
    ]
    wheel_table = ""
    if per_wheel:
        head = "".join(f"<th>{w}</th>" for w in WHEEL_NAMES)
        wheel_table = (
            f"<table><thead><tr><th></th>{head}</tr></thead><tbody>{per_wheel}</tbody></table>"
        )
    return (
        "<div><h3>Accuracy against the simulator's truth</h3>"
        + _table(rows)
        + wheel_table
        + '<p class="note">NRMSE: RMS error of each wheel load over its static load, after the '
        "observer's convergence time.</p></div>"
    )


def _pct(value: Any) -> str:
    """A fraction as a percentage with two decimals."""
    return _num(2, "%")(100.0 * value) if isinstance(value, int | float) else _num(2)(value)


def _warnings_table(warnings: Any) -> str:
    items = [w for w in warnings or [] if isinstance(w, Mapping)]
    if not items:
        return '<p class="note">No warning was raised in this drive.</p>'
    rows = []
    for i, w in enumerate(items[:_MAX_WARNING_ROWS], start=1):
        start, end = w.get("t_start"), w.get("t_end")
        numeric = isinstance(start, int | float) and isinstance(end, int | float)
        length = end - start if numeric else None
        rows.append(
            f'<tr><td class="num">{i}</td><td class="num">{_num(2, "s")(start)}</td>'
            f'<td class="num">{_num(2, "s")(end)}</td><td class="num">{_num(2, "s")(length)}</td>'
            f"<td>{_level_badge(w.get('level'))}</td><td>{_axle_label(w.get('axle'))}</td></tr>"
        )
    more = ""
    if len(items) > _MAX_WARNING_ROWS:
        more = (
            f'<p class="note">… and {len(items) - _MAX_WARNING_ROWS} more warnings '
            "(all of them in summary.json).</p>"
        )
    return (
        "<table><thead><tr><th>#</th><th>start</th><th>end</th><th>duration</th>"
        f"<th>level</th><th>axle</th></tr></thead><tbody>{''.join(rows)}</tbody></table>{more}"
    )


def _figure(name: str, title: str, png: bytes, caption: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<h2 id="{name}">{title}</h2><figure><img src="data:image/png;base64,{data}" '
        f'alt="{html.escape(title)}"><figcaption>{caption}</figcaption></figure>'
    )


def _html_page(
    summary: Mapping[str, Any],
    pngs: Mapping[str, bytes],
    captions: Mapping[str, str],
    thresholds: tuple[float, float, float],
) -> str:
    """The self-contained report page."""
    s = _Consumed(summary)
    name = html.escape(str(s.take("input") or "drive"))
    head_tables = _drive_table(s, thresholds) + _levels_table(s) + _accuracy_table(s)
    warnings = s.take("warnings")
    wheel_tables = _wheel_table(s)
    other = [(html.escape(k), _generic(v)) for k, v in s.items() if k not in s.shown]
    other_html = f"<h2>Other figures</h2>{_table(other)}" if other else ""
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>Drive report — {name}</title><style>{_CSS}</style></head><body><main>"
        f'<h1>Rollover warning — drive report</h1><p class="input">{name}</p>'
        f'<h2>Summary</h2><div class="tables">{head_tables}</div>'
        + _figure("ltr", "Load transfer ratio and warnings", pngs["ltr"], captions["ltr"])
        + f"<h2>Warnings</h2>{_warnings_table(warnings)}"
        + _figure("wheel_loads", "Wheel loads", pngs["wheel_loads"], captions["wheel_loads"])
        + f'<div class="tables">{wheel_tables}</div>'
        + _figure("roll", "Roll angle and speed", pngs["roll"], captions["roll"])
        + _figure("road", "Estimated road profile", pngs["road"], captions["road"])
        + other_html
        + "</main></body></html>\n"
    )
