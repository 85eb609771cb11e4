"""``rollover eval``: every scenario × every estimator against the simulator's truth."""

from __future__ import annotations

import argparse
from typing import Any

from service.errors import ConfigError
from service.estimation.estimator import ESTIMATORS
from service.vehicle_file import load_vehicle_file

from . import options

HELP = "estimation accuracy suite: scenarios x estimators (smo, ukf, naive) vs ground truth"


def _names(text: str | None, known: list[str], what: str) -> list[str] | None:
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ConfigError(f"no {what} named in {text!r}")
    for n in names:
        if n not in known:
            raise ConfigError(f"unknown {what} '{n}' (known: {', '.join(known)})")
    return names


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``eval``."""
    p.add_argument("--scenarios", help="comma-separated scenario names (default: all)")
    p.add_argument(
        "--estimators",
        "--estimator",
        dest="estimators",
        help="comma-separated: smo,kf,ukf,naive (default: all)",
    )
    p.add_argument("--seed", type=options.seed, default=1, help="road and sensor seed")
    p.add_argument("--quick", action="store_true", help="cap every run at 60 s")
    p.add_argument("--no-robustness", action="store_true", help="skip the mismatch table")
    p.add_argument(
        "--sensor-rates",
        type=options.rates,
        metavar="HZ,...",
        help="also run the sensor-rate study (SMO, ideal sensors) at these rates,"
        " e.g. 100,250,500,1000 (divisors of 2000)",
    )
    p.add_argument(
        "--floor-study",
        action="store_true",
        help="also fit the floor with other FIR lengths and regressor sets"
        " (the rough-road scenarios among --scenarios)",
    )
    p.add_argument(
        "--vehicle",
        help="vehicle TOML file, with its [observer] table (default: the packaged 40 t vehicle)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the suite and print the table."""
    from sim.evaluation import (  # the simulator: lazily
        evaluate,
        floor_studies,
        robustness,
        summary,
    )
    from sim.rate_study import STUDY_SCENARIOS, check_rates, sensor_rate_study
    from sim.scenarios import SCENARIOS

    scenarios = _names(args.scenarios, list(SCENARIOS), "scenario")
    estimators = _names(args.estimators, list(ESTIMATORS), "estimator")
    if args.sensor_rates is not None:
        check_rates(args.sensor_rates)
    vehicle = load_vehicle_file(args.vehicle)
    common = {"seed": args.seed, "vehicle": vehicle}
    rows = evaluate(scenarios, estimators, quick=args.quick, **common)
    robust = (
        []
        if args.no_robustness
        else robustness(estimators=estimators or ("smo",), quick=args.quick, **common)
    )
    study = (
        []
        if args.sensor_rates is None
        else sensor_rate_study(scenarios or STUDY_SCENARIOS, args.sensor_rates, **common)
    )
    floors = floor_studies(scenarios, quick=args.quick, **common) if args.floor_study else []
    out = {
        "scenarios": [r.to_json() for r in rows],
        "summary": summary(rows),
        "robustness": robust,
        "sensor_rates": study,
        "floor_study": floors,
    }
    if not args.json:
        _print_rows(rows)
        _print_read_against_floor(rows)
        _print_warnings(rows)
        if robust:
            print(
                f"\n{'mismatch':16s} {'scenario':20s} {'est':6s} {'Fn NRMSE max':>12s} "
                f"{'LTR RMSE':>9s} {'band |LTR|>=.5':>14s} {'invalid':>8s}"
            )
            for r in robust:
                high = r["ltr_band_axle_rmse_high_max"]
                print(
                    f"{r['case']:16s} {r['name']:20s} {r['estimator']:6s} "
                    f"{100 * r['fn_nrmse_max']:11.2f}% {r['ltr_rmse']:9.4f} "
                    f"{'-' if high is None else f'{high:.4f}':>14s} "
                    f"{100 * r['invalid_fraction']:7.2f}%"
                )
        if floors:
            print(f"\n{'floor study':20s} {'taps':>4s} {'regressors':26s} {'Fn NRMSE max':>12s}")
            for r in floors:
                print(
                    f"{r['name']:20s} {r['taps']:4d} {r['features']:26s} "
                    f"{100 * r['fn_floor_max']:11.2f}%"
                )
        if study:
            print(f"\n{'sensor rate':12s} {'scenario':20s} {'plant':8s} {'SMO Fn NRMSE max':>16s}")
            for r in study:
                print(
                    f"{r['rate_hz']:9.0f} Hz {r['name']:20s} {r['plant']:8s} "
                    f"{100 * r['fn_nrmse_max']:15.2f}%"
                )
    return out


def _print_rows(rows: list[Any]) -> None:
    print(
        f"{'scenario':20s} {'est':6s} {'Fn NRMSE max':>12s} {'LTR RMSE':>9s} "
        f"{'conv s':>7s} {'lead s':>7s} {'oracle s':>13s} {'false':>5s} {'max|LTR|':>8s} "
        f"{'us/step':>8s}"
    )
    for r in rows:
        conv = "-" if r.convergence_s is None else f"{r.convergence_s:.2f}"
        lead = "-" if r.lead_time_s is None else f"{r.lead_time_s:.2f}"
        # a perfect estimate's lead: raw / in the rollover band
        oracle = "/".join(
            "-" if x is None else f"{x:.2f}"
            for x in (r.lead_time_oracle_s, r.lead_time_oracle_band_s)
        )
        print(
            f"{r.name:20s} {r.estimator:6s} {100 * r.fn_nrmse_max:11.2f}% "
            f"{r.ltr_rmse:9.4f} {conv:>7s} {lead:>7s} {oracle:>13s} {r.false_alarms:5d} "
            f"{r.max_abs_ltr_true:8.3f} {r.step_us:8.1f}"
        )


def _print_warnings(rows: list[Any]) -> None:
    """The warnings as a user judges them: per level the lead against the band oracle
    (0 ideal, negative later), the entries into Warning or above (W+), the nuisance
    ones per hour (Warning or above; Caution or above apart), the time at each level."""
    print(
        f"\n{'scenario':20s} {'est':6s} {'vs oracle C/W/Cr s':>20s} {'W+':>4s} {'nuis/h':>7s} "
        f"{'caut/h':>7s} {'time C/W/Cr s':>20s}"
    )
    for r in rows:
        versus = "/".join(_ratio(r.lead_vs_band_oracle_s.get(n), 2) for n in _LEVELS)
        time_in = "/".join(f"{r.time_in_level_s.get(n, 0.0):.1f}" for n in _LEVELS)
        print(
            f"{r.name:20s} {r.estimator:6s} {versus:>20s} {r.warning_entries:4d} "
            f"{r.nuisance_per_h:7.1f} "
            f"{r.caution_nuisance_per_h:7.1f} {time_in:>20s}"
        )


_LEVELS = ("caution", "warning", "critical")


def _percent(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}%"


def _ratio(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _print_read_against_floor(rows: list[Any]) -> None:
    """The figures beyond the NRMSE: against σ(Fn), at output time, the floor, the
    rollover band (2 Hz) of the vehicle LTR and the worst axle group's."""
    print(
        f"\n{'scenario':20s} {'est':6s} {'err/sigma':>9s} {'Fn@output':>9s} {'floor':>7s} "
        f"{'x floor':>7s} {'LTR 2Hz':>8s} {'axle 2Hz':>8s} {'axle |LTR|>=.5':>14s}"
    )
    for r in rows:
        high = [x for x in r.ltr_band_axle_rmse_high if x is not None]
        print(
            f"{r.name:20s} {r.estimator:6s} {_ratio(r.fn_rel_sigma_max):>9s} "
            f"{_percent(r.fn_nrmse_output_max):>9s} {_percent(r.fn_floor_max):>7s} "
            f"{_ratio(r.floor_ratio, 2):>7s} "
            f"{r.ltr_band_rmse:8.4f} {max(r.ltr_band_axle_rmse):8.4f} "
            f"{f'{max(high):.4f}' if high else '-':>14s}"
        )
