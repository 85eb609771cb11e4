"""``rollover analyze``: recorded drives through the service's chain, one or a fleet."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
from pathlib import Path
from typing import Any

from service.errors import ConfigError
from service.estimation.estimator import ESTIMATORS
from service.vehicle_file import load_vehicle_file

from . import options
from .live_view import figure

log = logging.getLogger(__name__)

HELP = "log analysis of recorded drives (MCAP, candump, ASC, BLF, TRC, CSV, ...), one or a fleet"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``analyze``."""
    p.add_argument("inputs", nargs="+", type=Path, metavar="INPUT", help="log files or directories")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--report", type=Path, metavar="DIR", help="write the report (one input)")
    p.add_argument("--export", type=Path, metavar="FILE", help="write the estimates (one input)")
    p.add_argument("--estimator", default="smo", choices=list(ESTIMATORS), help="estimator")
    p.add_argument("--vehicle", help="vehicle TOML file (default: the packaged 40 t vehicle)")
    p.add_argument("--workers", type=options.workers, help="worker processes (default: the cores)")
    p.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler, e.g. tcp://host:8786")
    options.add_input_address(
        p,
        "the source address an input was taken from, as the service ran with (rollover run "
        "--input-address; default the DBC's)",
    )
    p.add_argument(
        "--weight-limits",
        metavar="KG,KG,KG,KG",
        help="overload limits steer,drive,trailer,gross [kg] (default EU 96/53/EC: "
        "10000,11500,24000,40000)",
    )


def _writer(module: str, name: str) -> Any:
    """``service.analysis.<module>.<name>``, or ConfigError when it is not installed."""
    try:
        return getattr(importlib.import_module(f"service.analysis.{module}"), name)
    except (ImportError, AttributeError):
        raise ConfigError(f"{module} not available (service/analysis/{module}.py)") from None


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Analyse the inputs; one drive's summary, or ``{"drives": [...], "fleet": {...}}``."""
    from service.analysis.drive import analyze_drive
    from service.analysis.fleet import analyze_many
    from service.analysis.readers import find_logs
    from service.analysis.summary import fleet_summary
    from service.analysis.weighing import WeightLimits

    vehicle = load_vehicle_file(args.vehicle)
    limits = WeightLimits.parse(args.weight_limits) if args.weight_limits else WeightLimits()
    paths = find_logs(args.inputs)
    if (args.report or args.export) and len(paths) != 1:
        raise ConfigError(f"--report and --export take one drive, got {len(paths)} logs")
    if len(paths) == 1 and args.scheduler is None:
        report = _writer("report", "write_report") if args.report else None
        export = _writer("export", "write_export") if args.export else None
        analysis = analyze_drive(
            paths[0],
            vehicle=vehicle,
            estimator=args.estimator,
            progress=True,
            keep_series=bool(report or export),
            limits=limits,
            input_addresses=args.input_address,
        )
        if report is not None:
            log.info("report: %s", report(analysis, args.report))
        if export is not None:
            log.info("export: %s", export(analysis, args.export))
        out = analysis.summary
        if not args.json:
            _print_drive(out)
        return out
    started = time.perf_counter()
    fleet_run = analyze_many(
        paths,
        vehicle=vehicle,
        estimator=args.estimator,
        limits=limits,
        workers=args.workers,
        scheduler=args.scheduler,
        input_addresses=args.input_address,
    )
    drives = fleet_run.drives
    fleet = fleet_summary(drives, fleet_run.skipped)
    fleet["elapsed_s"] = time.perf_counter() - started
    fleet["realtime_factor"] = sum(d["duration_s"] for d in drives) / fleet["elapsed_s"]
    if not args.json:
        for d in drives:
            _print_drive(d)
        sys.stdout.write(
            f"fleet: {fleet['drives']} drives, {fleet['duration_h']:.2f} h, "
            f"{fleet['distance_km']:.1f} km, {fleet['warnings']} warnings, "
            f"{fleet['skipped']} skipped as bad input\n"
        )
    return {"drives": drives, "fleet": fleet}


def _print_drive(d: dict[str, Any]) -> None:
    """A few lines for a terminal."""
    acc = d["accuracy"]
    lines = [
        f"{d['input']}: {d['duration_s']:.1f} s, {d['frames']} frames ({d['bad_frames']} bad), "
        f"max |LTR| {figure(d['max_abs_ltr'], '.3f')}, {len(d['warnings'])} warnings, "
        f"gross {figure(d['gross_kg'], '.0f')} kg {' '.join(d['overload'])}",
    ]
    if acc is not None:
        lines.append(f"  Fn NRMSE max {acc['fn_nrmse_max']:.3f}, LTR RMSE {acc['ltr_rmse']:.3f}")
    sys.stdout.write("\n".join(lines) + "\n")
