"""``rollover sim``: simulate a scenario and write its drive log and/or its sensor frames."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from service.errors import ConfigError
from service.params import load_vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario
from sim.sensors import SensorSpec

from . import options

HELP = "simulate a scenario offline and write the drive log (MCAP) and/or a candump log"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``sim``."""
    p.add_argument("--scenario", help="scenario name (see 'rollover scenarios')")
    p.add_argument(
        "--duration", type=options.seconds, help="simulated time [s] (default: the scenario's)"
    )
    p.add_argument("--seed", type=options.seed, default=0, help="random seed (road, sensors)")
    p.add_argument(
        "--out",
        type=Path,
        help="drive log to write (.mcap): /truth and the sensor frames on /can/tx",
    )
    p.add_argument(
        "--candump", type=Path, help="candump -L log to write (.log) with the same sensor frames"
    )
    p.add_argument(
        "--noiseless",
        action="store_true",
        help="perfect sensors: no noise, bias, latency or dropouts (quantisation stays)",
    )
    p.add_argument("--vehicle", help="vehicle TOML file (default: the packaged 40 t vehicle)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Build the scenario, simulate it, write the log(s), report."""
    if args.scenario is None or (args.out is None and args.candump is None):
        raise ConfigError(
            "--scenario NAME and --out FILE.mcap and/or --candump FILE.log are required"
        )
    if (
        args.out is not None
        and args.candump is not None
        and Path(args.out).resolve() == Path(args.candump).resolve()
    ):
        raise ConfigError(f"--out and --candump name the same file: {args.out}")
    scenario = get_scenario(args.scenario)
    vehicle = load_vehicle(args.vehicle)
    built = scenario.build(args.seed, args.duration)
    summary = write_drive(
        built,
        vehicle,
        None if args.out is None else Path(args.out),
        candump=None if args.candump is None else Path(args.candump),
        sensors=SensorSpec.noiseless() if args.noiseless else None,
    )
    if not args.json:
        targets = " + ".join(p for p in (summary.out, summary.candump) if p is not None)
        print(
            f"{summary.scenario}: {summary.simulated_s:.1f} s in {summary.elapsed_s:.2f} s "
            f"({summary.realtime_factor:.0f}x real time), max |LTR| "
            f"{summary.max_abs_ltr:.3f}, rolled over: {summary.rolled_over}, "
            f"{summary.frames} frames -> {targets}"
        )
    return summary.to_json()
