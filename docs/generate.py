"""Write docs/results.md from the JSON outputs of ``rollover eval`` and ``rollover bench``.

The figures in docs/ are generated, never pasted: this script runs the two commands
(or takes a JSON output saved from them), keeps each output in ``docs/data/`` in an
envelope that says how, where and when it was made, and renders the tables of
``docs/results.md`` from those envelopes alone.

    python docs/generate.py run                   # eval and bench, then render
    python docs/generate.py run --only bench      # one of them again, then render
    python docs/generate.py run --eval-args "--quick" --bench-args "--quick"
    python docs/generate.py add eval out/eval.json --args "--quick"   # a saved output
    python docs/generate.py render                # the page again from docs/data/

Run it with the project's interpreter (``.venv/bin/python docs/generate.py ...``):
``run`` calls ``python -m service.cli`` with the same interpreter. Only the standard
library is used, so the page can be rendered anywhere from the saved envelopes.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim.bench import machine as bench_machine

DOCS = Path(__file__).resolve().parent
TOP = DOCS.parent
DATA = DOCS / "data"
RESULTS = DOCS / "results.md"
KINDS = ("eval", "bench")

Envelope = dict[str, Any]
Row = dict[str, Any]

ESTIMATOR_NAMES = {"smo": "SMO", "kf": "KF", "ukf": "UKF", "naive": "naive"}

BENCH_KEYS: dict[str, str] = {
    "observer_step_us": "SMO, one 10 ms cycle of a sensed lane change (median) [µs]",
    "kf_step_us": "road-state Kalman filter baseline (kf), same passes [µs]",
    "observer_noise_aware_step_us": "the noise-aware form (now the estimator kf), same passes [µs]",
    "ukf_step_us": "filterpy UKF baseline, same cycles, same run [µs]",
    "naive_step_us": "naive estimate, same cycles [µs]",
    "ukf_vs_observer": "UKF cost over SMO cost, same run [-]",
    "decision_us": "what follows the estimator (TTR and warning), one cycle [µs]",
    "pipeline_us": "the pipeline's step: estimator + TTR + warning, one cycle [µs]",
    "chain_cycle_us": "the whole live chain, frames in to warning decided, one cycle, the TTR "
    "model not run (goal ≤ 10) [µs]",
    "ttr_model_cycle_us": "the same in the cycles that run the TTR model [µs]",
    "ttr_model_share": "share of the ramp turn's cycles that run the TTR model [-]",
    "decode_frames_per_s": "live parser, one frame at a time, checks included [1/s]",
    "cantools_decode_frames_per_s": "plain cantools Message.decode, same frames [1/s]",
    "decode_vs_cantools": "live parser speed over cantools' [-]",
    "batch_decode_frames_per_s": "numpy batch decoder (the bench's baseline) [1/s]",
    "batch_vs_cantools": "batch decoder speed over cantools' [-]",
    "n_frames": "frames in the decode benchmarks [-]",
    "sim_realtime_factor": "simulator end to end, 1 h normal-mix to a finished MCAP [-]",
    "plant_realtime_factor": "the plant alone, no sinks [-]",
    "sim_hour_s": "wall time of the simulator per simulated hour [s]",
    "sim_log_mb_per_hour": "size of the simulator's drive log per hour [MB]",
    "sim_log_read_truth_msgs_per_s": "/truth read back through analysis's bulk path [1/s]",
    "max_sustained_fps": "service over the virtual bus, every cycle complete [frames/s]",
    "dropped": "frames dropped at that rate [-]",
    "latency_ms_p50": "trigger frame's bus stamp to RolloverWarning sent, median [ms]",
    "latency_ms_p99": "the same, 99th percentile (goal ≤ 1 ms) [ms]",
    "latency_ms_p99_at_max_fps": "the same at the highest sustained rate [ms]",
    "latency_ms_p99_contended": "the same with a CPU-bound process on every core, the loop at "
    "the unit's nice -10 (goal ≤ 2 ms) [ms]",
    "contended_scheduling": "what the loop ran under in that measurement",
    "latency_ms_p99_contended_normal": "the same at nice 0 [ms]",
    "latency_ms_p99_contended_fifo": "the same under SCHED_FIFO (not used: priority "
    "inversion on the interpreter lock) [ms]",
    "processing_ms_p50": "the service's own share, frame taken to warning sent [ms]",
    "processing_ms_p99": "the same, 99th percentile [ms]",
    "service_rss_mb": "peak RSS of the service on replayed frames, recording (goal ≤ 150) [MB]",
    "analyze_realtime_factor": "analyze of a 1 h drive (MCAP), one process [-]",
    "analyze_candump_realtime_factor": "the same drive from candump [-]",
    "analyze_python_realtime_factor": "the service's Python objects as the chain, 5 min drive [-]",
    "analyze_compiled_vs_python": "compiled chain's speed over the Python chain's [-]",
    "analyze_drive_s": "length of the analysed drive [s]",
    "analyze_parse_us": "analyze per 10 ms cycle: frames → cycles [µs]",
    "analyze_pipeline_us": "analyze per 10 ms cycle: SMO, TTR, warning [µs]",
    "read_raw_fps": "reading the MCAP raw-frame channel [frames/s]",
    "read_json_fps": "reading /can/tx, one JSON message a frame [frames/s]",
    "read_candump_fps": "reading candump with the fast reader [frames/s]",
    "read_python_can_fps": "reading candump with python-can's LogReader [frames/s]",
    "analyze_peak_rss_mb": "peak RSS of analyze, 1 h drive (goal ≤ 300) [MB]",
    "analyze_series_peak_rss_mb": "the same keeping the series for --report [MB]",
    "fleet_workers": "worker processes of the fleet benchmark [-]",
    "fleet_speedup": "fleet analysis, the workers' throughput over one process's [-]",
}
"""What the known keys of ``bench --json`` measure (CLI.md and sim/bench.py); any
other key is listed too, without a description."""


def commit() -> str | None:
    """The checkout's commit, with ``+dirty`` for uncommitted changes (None outside git)."""
    try:
        rev = subprocess.run(
            ["git", "-C", str(TOP), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(TOP), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return rev + ("+dirty" if dirty else "")


def envelope(
    kind: str,
    args: Sequence[str],
    output: dict[str, Any],
    *,
    date: str,
    elapsed_s: float | None,
    load: float | None = None,
    rev: str | None = None,
) -> Envelope:
    """One output with how (command), where (machine, commit, the load average when it
    started: other work on the machine shows in every timing) and when it was made."""
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r}: expected one of {KINDS}")
    if not isinstance(output.get("scenarios" if kind == "eval" else "machine"), list | str):
        raise ValueError(f"not the JSON of `rollover {kind} --json`")
    return {
        "command": shlex.join(["rollover", kind, "--json", *args]),
        "date": date,
        "machine": output.get("machine") if kind == "bench" else bench_machine(),
        "commit": rev or commit(),
        "elapsed_s": elapsed_s,
        "load_1min": load,
        "output": output,
    }


def run_command(kind: str, args: Sequence[str]) -> Envelope:
    """Run ``rollover KIND --json ARGS`` with this interpreter and wrap its output."""
    date = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    load = os.getloadavg()[0]
    rev = commit()  # the code the run starts with (a change during the run would show)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", kind, "--json", *args],
        cwd=TOP,
        stdout=subprocess.PIPE,
        check=True,
    )
    return envelope(
        kind,
        args,
        json.loads(proc.stdout),
        date=date,
        elapsed_s=time.perf_counter() - t0,
        load=load,
        rev=rev,
    )


def save(env: Envelope, kind: str, data: Path = DATA) -> Path:
    data.mkdir(parents=True, exist_ok=True)
    path = data / f"{kind}.json"
    path.write_text(json.dumps(env, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    return path


def load(kind: str, data: Path = DATA) -> Envelope | None:
    path = data / f"{kind}.json"
    if not path.exists():
        return None
    env: Envelope = json.loads(path.read_text(encoding="utf-8"))
    return env


# ---------------------------------------------------------------- formatting


def pct(x: float | None, places: int = 2) -> str:
    """A fraction as a percentage; – for a missing figure."""
    return "–" if x is None else f"{100 * x:.{places}f} %"


def num(x: float | None, places: int = 4) -> str:
    return "–" if x is None else f"{x:.{places}f}"


def worst(values: Iterable[float | None] | None) -> float | None:
    """The largest defined value of a list (None if none is)."""
    defined = [v for v in values or () if v is not None]
    return max(defined) if defined else None


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A Markdown table (a ``|`` inside a cell escaped)."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return [line(header), "|" + "---|" * len(header), *(line(r) for r in rows)]


def value(x: Any) -> str:
    """A bench figure: three significant digits, thousands separated."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return str(x)
    if isinstance(x, int) or (float(x).is_integer() and abs(x) >= 1000):
        return f"{int(x):,}".replace(",", " ")
    if abs(x) >= 100:
        return f"{x:,.0f}".replace(",", " ")
    return f"{x:.3g}"


# ---------------------------------------------------------------- the eval's tables


def _by_scenario(rows: list[Row]) -> tuple[list[str], list[str], dict[tuple[str, str], Row]]:
    names: list[str] = []
    ests: list[str] = []
    cell: dict[tuple[str, str], Row] = {}
    for r in rows:
        if r["name"] not in names:
            names.append(r["name"])
        if r["estimator"] not in ests:
            ests.append(r["estimator"])
        cell[r["name"], r["estimator"]] = r
    ests.sort(key=lambda e: list(ESTIMATOR_NAMES).index(e) if e in ESTIMATOR_NAMES else 99)
    return names, ests, cell


def _cells(
    names: list[str], ests: list[str], cell: dict[tuple[str, str], Row], fmt: Callable[[Row], str]
) -> list[list[str]]:
    return [[n] + [fmt(cell[n, e]) if (n, e) in cell else "–" for e in ests] for n in names]


def eval_section(env: Envelope) -> list[str]:
    out: dict[str, Any] = env["output"]
    rows: list[Row] = out["scenarios"]
    names, ests, cell = _by_scenario(rows)
    label = [ESTIMATOR_NAMES.get(e, e) for e in ests]
    lines = [
        "## Accuracy (`rollover eval`)",
        "",
        *provenance(env),
        "",
        "Every run goes the service's way (sensor samples → CAN frames → the live parser →",
        "one measurement a cycle). **Fn**: worst-wheel RMS wheel-load error after the first",
        "second, over the static load. **LTR**: RMSE of the vehicle LTR. **conv**: time",
        "from a wrong start until the loads stay within 1 % of Fc. **lead**: first Warning",
        "before the first |LTR_true| ≥ 0.99; **oracle**: the same warning rule on the true",
        "LTR (raw / in the 2 Hz rollover band). The metrics are defined in",
        "[estimation.md](estimation.md#how-eval-scores).",
        "",
        "### Worst-wheel Fn NRMSE",
        "",
        *table(["scenario", *label], _cells(names, ests, cell, lambda r: pct(r["fn_nrmse_max"]))),
        "",
        "### Vehicle LTR RMSE, convergence, false alarms",
        "",
        *table(
            [
                "scenario",
                *(f"{x} LTR" for x in label),
                *(f"{x} conv s" for x in label),
                "false alarms",
            ],
            (
                [n]
                + [num(cell[n, e]["ltr_rmse"]) if (n, e) in cell else "–" for e in ests]
                + [num(cell[n, e].get("convergence_s"), 2) if (n, e) in cell else "–" for e in ests]
                + [str(sum(cell[n, e]["false_alarms"] for e in ests if (n, e) in cell))]
                for n in names
            ),
        ),
        "",
    ]
    leads = [n for n in names if any(cell.get((n, e), {}).get("lead_time_s") for e in ests)]
    if leads:
        lines += [
            "### Lead times [s]",
            "",
            *table(
                ["scenario", *label, "oracle (raw / band)"],
                (
                    [n]
                    + [num(cell[n, e]["lead_time_s"], 2) if (n, e) in cell else "–" for e in ests]
                    + [_oracle(next(cell[n, e] for e in ests if (n, e) in cell))]
                    for n in leads
                ),
            ),
            "",
        ]
    lines += _floor_table(names, ests, cell)
    lines += _summary_table(out["summary"])
    lines += _cost_table(names, ests, cell, label)
    lines += _warnings_table(names, ests, cell)
    robust = out.get("robustness") or []
    lines += _robustness_table([r for r in robust if r.get("off", "estimator") == "estimator"])
    lines += _load_table([r for r in robust if r.get("off") == "plant"])
    lines += _rates_table(out.get("sensor_rates") or [])
    lines += _floor_study_table(out.get("floor_study") or [])
    return lines


def _oracle(r: Row) -> str:
    raw, band = r.get("lead_time_oracle_s"), r.get("lead_time_oracle_band_s")
    return f"{num(raw, 2)} / {num(band, 2)}"


def _floor_table(names: list[str], ests: list[str], cell: dict[tuple[str, str], Row]) -> list[str]:
    """Against the floor and in the rollover band (the SMO; other estimators' ratios)."""
    main = "smo" if "smo" in ests else ests[0]
    order = [main, *(e for e in ests if e != main)]
    rows = []
    for n in names:
        if (n, main) not in cell:
            continue
        r = cell[n, main]
        ratios = [num(cell[n, e].get("floor_ratio"), 2) if (n, e) in cell else "–" for e in order]
        high = worst(r.get("ltr_band_axle_rmse_high"))
        rows.append(
            [
                n,
                pct(r.get("fn_floor_max")),
                *ratios,
                num(r.get("fn_rel_sigma_max"), 2),
                pct(r.get("fn_nrmse_output_max")),
                num(r.get("ltr_band_rmse")),
                num(worst(r.get("ltr_band_axle_rmse")), 3)
                + ("" if high is None else f" ({num(high, 3)} at ≥ 0.5)"),
            ]
        )
    if not rows:
        return []
    m = ESTIMATOR_NAMES.get(main, main)
    return [
        f"### Against the floor and in the rollover band ({m})",
        "",
        "**floor**: the best linear causal FIR of each wheel load from its axle group's own",
        "100 Hz bus samples, fitted on two other seeds (rough-road scenarios only).",
        "**err/σ**: error RMS over σ(Fn). **at output**: the estimate against the truth",
        "at t + 5 ms. **band**: the LTR through the same causal 2 Hz filter on truth and",
        "estimate (vehicle; worst axle group, and while the filtered true |LTR| ≥ 0.5).",
        "",
        *table(
            [
                "scenario",
                "floor",
                *(f"{ESTIMATOR_NAMES.get(e, e)} / floor" for e in order),
                f"err/σ {m}",
                f"Fn at output {m}",
                f"LTR band {m}",
                f"band per axle {m}",
            ],
            rows,
        ),
        "",
    ]


def _summary_table(summary: dict[str, dict[str, Any]]) -> list[str]:
    ests = [e for e in ESTIMATOR_NAMES if e in summary] + [
        e for e in summary if e not in ESTIMATOR_NAMES
    ]
    figures = [
        ("worst Fn NRMSE", "fn_nrmse_max", pct),
        ("worst error / σ(Fn)", "fn_rel_sigma_max", lambda x: num(x, 2)),
        ("worst Fn NRMSE at output time", "fn_nrmse_output_max", pct),
        ("worst ratio to the floor", "floor_ratio_max", lambda x: num(x, 2)),
        ("worst LTR RMSE", "ltr_rmse_max", num),
        ("worst LTR band RMSE (vehicle)", "ltr_band_rmse_max", num),
        ("worst LTR band RMSE (axle group)", "ltr_band_axle_rmse_max", num),
        ("the same while |LTR| ≥ 0.5", "ltr_band_axle_rmse_high_max", num),
        ("false alarms", "false_alarms", lambda x: str(x)),
        ("slowest convergence [s]", "convergence_s_max", lambda x: num(x, 2)),
        ("median step [µs]", "step_us_median", lambda x: num(x, 1)),
        ("worst invalid share", "invalid_fraction_max", pct),
        ("nuisance Warning+ entries per hour", "nuisance_per_h", lambda x: num(x, 1)),
        ("nuisance Caution+ entries per hour", "caution_nuisance_per_h", lambda x: num(x, 1)),
    ]
    # figures an older output does not have are left out, not shown empty
    figures = [f for f in figures if any(f[1] in summary[e] for e in ests)]
    return [
        "### Summary per estimator (over every scenario above)",
        "",
        *table(
            ["figure", *(ESTIMATOR_NAMES.get(e, e) for e in ests)],
            ([label, *(fmt(summary[e].get(key)) for e in ests)] for label, key, fmt in figures),
        ),
        "",
    ]


def _cost_table(
    names: list[str], ests: list[str], cell: dict[tuple[str, str], Row], label: list[str]
) -> list[str]:
    if not any("chain_us" in r for r in cell.values()):
        return []
    return [
        "### Cost per 10 ms cycle in these runs [µs]",
        "",
        "Median over each run, estimator alone / the whole chain (estimator, TTR, warning);",
        "eval runs are not benchmarks (`rollover bench` below times them alone).",
        "",
        *table(
            ["scenario", *label],
            _cells(
                names,
                ests,
                cell,
                lambda r: f"{num(r.get('step_us'), 1)} / {num(r.get('chain_us'), 1)}",
            ),
        ),
        "",
    ]


LEVELS = ("caution", "warning", "critical")


def _warnings_table(
    names: list[str], ests: list[str], cell: dict[tuple[str, str], Row]
) -> list[str]:
    """The warnings as a user judges them (outputs that have the figures)."""
    if not any("lead_vs_band_oracle_s" in r for r in cell.values()):
        return []

    def levels(r: Row, key: str, places: int) -> str:
        got = r.get(key) or {}
        return " / ".join(num(got.get(n), places) for n in LEVELS)

    rows = [
        [
            n,
            ESTIMATOR_NAMES.get(e, e),
            levels(r, "lead_vs_band_oracle_s", 2),
            f"{num(r.get('nuisance_per_h'), 1)} ({r.get('nuisance_entries', '–')})",
            f"{num(r.get('caution_nuisance_per_h'), 1)} ({r.get('caution_nuisance_entries', '–')})",
            levels(r, "time_in_level_s", 1),
        ]
        for n in names
        for e in ests
        if (r := cell.get((n, e))) is not None
    ]
    return [
        "### Warnings as a user judges them",
        "",
        "**vs band oracle**: each level's first entry before the lift-off less the band",
        "oracle's (the filtered true LTR crossing the level's threshold): 0 ideal,",
        "negative = later. **nuisance**: entries into Warning or above while the filtered",
        "true |LTR| stays below 0.6 through the episode, per hour (count); **Caution**:",
        "the same into Caution or above, below 0.4. **time**: seconds at each level.",
        "",
        *table(
            [
                "scenario",
                "estimator",
                "vs band oracle C / W / Cr [s]",
                "nuisance /h",
                "Caution nuisance /h",
                "time C / W / Cr [s]",
            ],
            rows,
        ),
        "",
    ]


def _load_table(rows: list[Row]) -> list[str]:
    """The load rows of the mismatch table: the plant loaded otherwise."""
    if not rows:
        return []
    names: list[str] = list(dict.fromkeys(r["name"] for r in rows))
    keys: list[tuple[str, str]] = list(dict.fromkeys((r["case"], r["estimator"]) for r in rows))
    cell = {(r["case"], r["estimator"], r["name"]): r for r in rows}

    def line(case: str, est: str) -> list[str]:
        mine = [cell[case, est, n] for n in names if (case, est, n) in cell]
        first = mine[0]
        return [
            case,
            f"{first['plant_gross_kg'] / 1000:.1f} t, {first['plant_h_cg_m']:.2f} m",
            ESTIMATOR_NAMES.get(est, est),
            " / ".join(
                pct(_finite(cell[case, est, n]["fn_nrmse_max"]), 1)
                if (case, est, n) in cell
                else "–"
                for n in names
            ),
            num(worst(_finite(r["ltr_rmse"]) for r in mine)),
            num(worst(r.get("ltr_band_axle_rmse_high_max") for r in mine)),
            " / ".join(pct(r.get("invalid_fraction"), 1) for r in mine),
        ]

    return [
        "### Load cases (the plant loaded otherwise, the estimator the file's full-load truck)",
        "",
        *table(
            [
                "plant",
                "gross, h_cg",
                "estimator",
                "Fn NRMSE: " + " / ".join(names),
                "worst LTR RMSE",
                "worst axle band while |LTR| ≥ 0.5",
                "invalid share: " + " / ".join(names),
            ],
            (line(c, e) for c, e in keys),
        ),
        "",
    ]


def _finite(x: float | None) -> float | None:
    """A figure, None when NaN (a run whose estimate went invalid has no NRMSE)."""
    return None if x is None or x != x else x


def _robustness_table(rows: list[Row]) -> list[str]:
    if not rows:
        return []
    names: list[str] = list(dict.fromkeys(r["name"] for r in rows))
    keys: list[tuple[str, str]] = list(dict.fromkeys((r["case"], r["estimator"]) for r in rows))
    cell = {(r["case"], r["estimator"], r["name"]): r for r in rows}

    def line(case: str, est: str) -> list[str]:
        mine = [cell[case, est, n] for n in names if (case, est, n) in cell]
        return [
            case,
            ESTIMATOR_NAMES.get(est, est),
            " / ".join(
                pct(cell[case, est, n]["fn_nrmse_max"], 1) if (case, est, n) in cell else "–"
                for n in names
            ),
            num(worst(r["ltr_rmse"] for r in mine)),
            num(worst(r.get("ltr_band_axle_rmse_high_max") for r in mine)),
        ] + ([pct(worst(r.get("invalid_fraction") for r in mine), 1)] if invalid else [])

    invalid = any("invalid_fraction" in r for r in rows)
    return [
        "### Parameter mismatch (the estimator's parameters off, the plant true)",
        "",
        *table(
            [
                "estimator's parameters",
                "estimator",
                "Fn NRMSE: " + " / ".join(names),
                "worst LTR RMSE",
                "worst axle band while |LTR| ≥ 0.5",
                *(["worst invalid share"] if invalid else []),
            ],
            (line(c, e) for c, e in keys),
        ),
        "",
    ]


def _rates_table(rows: list[Row]) -> list[str]:
    if not rows:
        return []
    names: list[str] = list(dict.fromkeys(r["name"] for r in rows))
    rates: list[float] = sorted({r["rate_hz"] for r in rows})
    cell = {(r["rate_hz"], r["name"], r["plant"]): r["fn_nrmse_max"] for r in rows}

    def both(rate: float, n: str) -> str:
        return (
            " / ".join(
                pct(cell.get((rate, n, p)), 1)
                for p in ("refined", "nominal")
                if (rate, n, p) in cell
            )
            or "–"
        )

    return [
        "### Sensor-rate study (SMO, ideal measurements; refined / nominal plant)",
        "",
        *table(["rate", *names], ([f"{r:g} Hz", *(both(r, n) for n in names)] for r in rates)),
        "",
    ]


def _floor_study_table(rows: list[Row]) -> list[str]:
    if not rows:
        return []
    return [
        "### Floor study (FIR length and regressors)",
        "",
        *table(
            ["scenario", "taps", "regressors", "floor Fn NRMSE"],
            ([r["name"], str(r["taps"]), r["features"], pct(r["fn_floor_max"])] for r in rows),
        ),
        "",
    ]


# ---------------------------------------------------------------- the bench's table


def bench_section(env: Envelope) -> list[str]:
    out: dict[str, Any] = env["output"]
    keys = [k for k in BENCH_KEYS if k in out] + sorted(
        k for k in out if k not in BENCH_KEYS and k != "machine"
    )
    return [
        "## Performance (`rollover bench`)",
        "",
        *provenance(env),
        "",
        "Speeds are measured here, never asserted in tests; a ratio is against a baseline",
        "measured in the same run. Repeated runs vary by about ±30 %, and more on a busy",
        "machine: read the figures with the machine and the date.",
        "",
        *table(
            ["figure", "value", "what it measures"],
            ([f"`{k}`", value(out[k]), BENCH_KEYS.get(k, "")] for k in keys),
        ),
        "",
    ]


def provenance(env: Envelope) -> list[str]:
    elapsed, load = env.get("elapsed_s"), env.get("load_1min")
    took = "" if elapsed is None else f", {elapsed / 60:.1f} min"
    took += "" if load is None else f", load average {load:.1f} at the start"
    return [
        f"`{env['command']}` on {env.get('date', '?')}, commit {env.get('commit') or '?'}"
        f"{took}; machine: {env.get('machine') or '?'}."
    ]


def render(eval_env: Envelope | None, bench_env: Envelope | None) -> str:
    """The whole page from the two envelopes (either may be missing)."""
    lines = [
        "# Results",
        "",
        "<!-- Generated by docs/generate.py from docs/data/*.json; do not edit by hand. -->",
        "",
        "Generated from the JSON outputs kept in [`data/`](data/) by",
        "[`generate.py`](generate.py); regenerate with",
        "`.venv/bin/python docs/generate.py run` (both, about 11 minutes on 2 cores) or",
        "`run --only bench` / `--only eval`. The dated studies that need more than these",
        "two commands are in [studies.md](studies.md).",
        "",
    ]
    if eval_env is not None:
        lines += eval_section(eval_env)
    if bench_env is not None:
        lines += bench_section(bench_env)
    if eval_env is None and bench_env is None:
        lines += ["No outputs in docs/data/ yet.", ""]
    return "\n".join(lines).rstrip() + "\n"


def write(data: Path = DATA, out: Path = RESULTS) -> Path:
    out.write_text(render(load("eval", data), load("bench", data)), encoding="utf-8")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=DATA, help="where the envelopes live")
    p.add_argument("--out", type=Path, default=RESULTS, help="the page to write")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run eval and bench (or --only one), then render")
    r.add_argument("--only", choices=KINDS)
    r.add_argument("--eval-args", default="", help="extra options of rollover eval")
    r.add_argument("--bench-args", default="", help="extra options of rollover bench")
    a = sub.add_parser("add", help="wrap a saved `--json` output, then render")
    a.add_argument("kind", choices=KINDS)
    a.add_argument("file", type=Path)
    a.add_argument("--args", default="", help="the options it was run with, besides --json")
    a.add_argument("--date", help="when it was run (default: the file's time)")
    a.add_argument("--elapsed-s", type=float, help="how long it took")
    a.add_argument("--load", type=float, help="the 1-minute load average when it started")
    sub.add_parser("render", help="the page again from the saved envelopes")
    args = p.parse_args(argv)
    if args.cmd == "run":
        for kind in (args.only,) if args.only else KINDS:
            extra = shlex.split(args.eval_args if kind == "eval" else args.bench_args)
            print(f"generate: rollover {kind} --json {shlex.join(extra)}", file=sys.stderr)
            save(run_command(kind, extra), kind, args.data)
    elif args.cmd == "add":
        date = args.date or dt.datetime.fromtimestamp(args.file.stat().st_mtime, dt.UTC).strftime(
            "%Y-%m-%d %H:%M UTC"
        )
        output = json.loads(args.file.read_text(encoding="utf-8"))
        env = envelope(
            args.kind,
            shlex.split(args.args),
            output,
            date=date,
            elapsed_s=args.elapsed_s,
            load=args.load,
        )
        save(env, args.kind, args.data)
    print(write(args.data, args.out), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
