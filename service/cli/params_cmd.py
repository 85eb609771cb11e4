"""``rollover params``: the vehicle parameter set in force and its derived figures."""

from __future__ import annotations

import argparse
from typing import Any

from service.vehicle.derived import derived_figures
from service.vehicle.params import vehicle_to_dict
from service.vehicle_file import load_vehicle_file

HELP = "the vehicle parameter set and its derived figures (frequencies, roll gain, SRT)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``params``."""
    p.add_argument("--vehicle", help="vehicle TOML file (default: the packaged 40 t vehicle)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Load, validate and describe the vehicle."""
    v = load_vehicle_file(args.vehicle)
    out = vehicle_to_dict(v)
    out["derived"] = derived_figures(v)
    if not args.json:
        d = out["derived"]
        print(f"{v.name}  ({v.source})")
        print(f"  gross mass        {d['total_mass_kg']:9.0f} kg   sprung {d['Ms']:.0f} kg")
        print(f"  body bounce       {d['bounce_hz']:9.2f} Hz")
        print("  wheel hop         " + "  ".join(f"{f:.2f}" for f in d["hop_hz"]) + " Hz")
        print(f"  roll gain         {d['roll_gain_deg_per_g']:9.2f} deg/g")
        print(f"  rollover threshold{d['srt_g']:9.3f} g (SRT, {d['srt_critical_axle']} axle)")
    return out
