"""``rollover sim``: simulate a scenario and write its drive log and/or its sensor frames.

Offline (the default) as fast as possible; ``--live`` sends the frames onto a
python-can bus in real time (or ``--speedup`` X times real time) with
:class:`sim.live.LiveSimulator` until the scenario ends or SIGTERM/SIGINT
(then the log is finished and the exit code is 0).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from service.errors import ConfigError
from service.onboard.busio import bus_factory
from service.vehicle_file import load_vehicle_file

from . import options

HELP = (
    "simulate a scenario offline and write the drive log (MCAP) and/or a candump log; "
    "--live: send its sensor frames onto a CAN bus in real time"
)

log = logging.getLogger(__name__)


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
        help="drive log to write (.mcap): /truth and the sensor frames on /can/tx "
        "(--live: also /can/rx and the received /warning levels)",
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
    p.add_argument(
        "--live",
        action="store_true",
        help="send the frames onto a CAN bus in real time (needs --interface and --channel)",
    )
    p.add_argument("--interface", help="python-can interface for --live (socketcan, virtual, …)")
    p.add_argument("--channel", help="python-can channel for --live (vcan0, can0, …)")
    p.add_argument(
        "--speedup",
        type=options.speedup,
        default=1.0,
        help="--live: sim seconds per wall-clock second (default 1)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Build the scenario, simulate it, write the log(s), report."""
    if args.live:
        return _run_live(args)
    if args.interface is not None or args.channel is not None or args.speedup != 1.0:
        raise ConfigError("--interface, --channel and --speedup need --live")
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
    from sim.offline import write_drive  # the simulator loads only for its commands
    from sim.scenarios import get_scenario
    from sim.sensors import SensorSpec

    scenario = get_scenario(args.scenario)
    vehicle = load_vehicle_file(args.vehicle)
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


def _run_live(args: argparse.Namespace) -> dict[str, Any]:
    """``sim --live``: open the bus, replay the scenario on it until its end or a signal."""
    if args.scenario is None or args.interface is None or args.channel is None:
        raise ConfigError("--live needs --scenario NAME, --interface IF and --channel CH")
    if args.candump is not None:
        raise ConfigError("--candump is offline only: record the bus with candump -L instead")
    from sim.live import LiveSimulator
    from sim.scenarios import get_scenario
    from sim.sensors import SensorSpec

    get_scenario(args.scenario)  # an unknown name fails before the bus is opened
    vehicle = load_vehicle_file(args.vehicle)
    bus = bus_factory(args.interface, args.channel)()
    stop = threading.Event()
    try:
        simulator = LiveSimulator(
            bus,
            args.scenario,
            duration_s=args.duration,
            seed=args.seed,
            speedup=args.speedup,
            out=None if args.out is None else Path(args.out),
            vehicle=vehicle,
            sensors=SensorSpec.noiseless() if args.noiseless else None,
        )
        with _stop_on_signals(stop):
            summary = simulator.run(stop)
    finally:
        bus.shutdown()
    return summary.to_json()


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Set ``stop`` on SIGTERM and SIGINT meanwhile (main thread only); restore after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
