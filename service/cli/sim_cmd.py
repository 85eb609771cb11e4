"""``rollover sim``: simulate a scenario and write its drive log."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from service.errors import ConfigError
from service.params import load_vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario

HELP = "simulate a scenario offline and write the drive log (MCAP)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``sim``."""
    p.add_argument("--scenario", help="scenario name (see 'rollover scenarios')")
    p.add_argument("--duration", type=float, help="simulated time [s] (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0, help="random seed (road, sensors)")
    p.add_argument("--out", type=Path, help="drive log to write (.mcap)")
    p.add_argument("--vehicle", help="vehicle TOML file (default: the packaged 40 t vehicle)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Build the scenario, simulate it, write the log, report."""
    if args.scenario is None or args.out is None:
        raise ConfigError("--scenario NAME and --out FILE.mcap are required")
    scenario = get_scenario(args.scenario)
    vehicle = load_vehicle(args.vehicle)
    summary = write_drive(scenario.build(args.seed, args.duration), vehicle, Path(args.out))
    if not args.json:
        print(f"{summary.scenario}: {summary.simulated_s:.1f} s in {summary.elapsed_s:.2f} s "
              f"({summary.realtime_factor:.0f}x real time), max |LTR| "
              f"{summary.max_abs_ltr:.3f}, rolled over: {summary.rolled_over} -> {summary.out}")
    return summary.to_json()
