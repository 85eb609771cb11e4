"""``rollover demo``: the simulator and the service on one CAN bus, with a live view.

Where SocketCAN ``vcan0`` exists and is up, the simulator runs as its own process
(``rollover sim --live``) and the service in this one, over the kernel's bus;
otherwise both run in this process on python-can's ``virtual`` bus (threads). The
service records its drive log; the simulator records the truth and the warnings it
saw, from which the lead time before the lift-off comes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from service.errors import ConfigError
from service.estimation.warning import WarningConfig
from service.onboard.recorder import Recorder
from service.onboard.runtime import LiveView, RolloverService, ServiceConfig, open_link
from service.onboard.warmup import warm_up
from service.vehicle_file import load_vehicle_file

from . import options
from .live_view import PlainView, figure, logs_through, render

HELP = "the simulator and the service on one CAN bus, with a live view and a summary"

log = logging.getLogger(__name__)

VCAN = "vcan0"
SETTLE_S = 0.5
"""The service runs this long before the simulator starts (address claim: 250 ms) and
after it ends (the last warnings go out) [s]."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``demo``."""
    p.add_argument("--scenario", default="ramp-turn", help="scenario (default ramp-turn)")
    p.add_argument(
        "--duration", type=options.seconds, help="simulated time [s] (default: the scenario's)"
    )
    p.add_argument("--seed", type=options.seed, default=0, help="random seed (road, sensors)")
    p.add_argument(
        "--speedup", type=options.speedup, default=1.0, help="simulated s per wall s (default 1)"
    )
    p.add_argument("--out", type=Path, default=Path("out"), help="folder for the drive logs")
    p.add_argument(
        "--bus",
        choices=("auto", "virtual", "vcan0"),
        default="auto",
        help="auto: vcan0 when it exists and is up, else python-can's virtual bus",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def vcan_up(name: str = VCAN) -> bool:
    """True when the network interface ``name`` exists and is administratively up."""
    try:
        flags = int(Path(f"/sys/class/net/{name}/flags").read_text(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)


def _sim_process(args: argparse.Namespace, out: Path) -> subprocess.Popen[str]:
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "sim",
        "--live",
        "--interface",
        "socketcan",
        "--channel",
        VCAN,
        "--scenario",
        args.scenario,
        "--seed",
        str(args.seed),
        "--speedup",
        str(args.speedup),
        "--out",
        str(out),
        "--json",
    ]
    if args.duration:
        cmd += ["--duration", str(args.duration)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the demo; return the summary (CLI.md ``demo --json``)."""
    if args.bus == "vcan0" and not vcan_up():
        raise ConfigError("--bus vcan0: interface vcan0 does not exist or is down")
    use_vcan = args.bus == "vcan0" or (args.bus == "auto" and vcan_up())
    bus_name = VCAN if use_vcan else "virtual"
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot create folder ({exc.strerror})") from exc
    svc_log, sim_log = args.out / "demo.mcap", args.out / "demo-sim.mcap"
    log.info("bus: %s (%s)", bus_name, "two processes" if use_vcan else "one process, threads")
    import can

    from sim.scenarios import get_scenario

    get_scenario(args.scenario).build(args.seed, args.duration)  # bad input: exit 2 first
    vehicle = load_vehicle_file()
    warm_up()
    bands = WarningConfig.from_vehicle(vehicle)
    channel = VCAN if use_vcan else f"rollover-demo-{os.getpid()}"
    link = open_link("socketcan" if use_vcan else "virtual", channel, None)
    recorder = Recorder(svc_log)
    latest: list[LiveView] = [LiveView()]

    def on_cycle(view: LiveView) -> None:
        latest[0] = view

    service = RolloverService(
        link, vehicle, ServiceConfig(speedup=args.speedup), recorder=recorder, on_cycle=on_cycle
    )
    sim = sim_bus = None
    if not use_vcan:
        from sim.live import LiveSimulator

        sim_bus = can.Bus(interface="virtual", channel=channel)
        try:
            sim = LiveSimulator(
                sim_bus,
                args.scenario,
                duration_s=args.duration,
                seed=args.seed,
                speedup=args.speedup,
                out=sim_log,
            )
        except Exception:
            sim_bus.shutdown()
            link.close()
            recorder.close()
            raise
    stop_service, stop_sim = threading.Event(), threading.Event()
    svc_result: dict[str, Any] = {}
    svc_thread = threading.Thread(
        target=lambda: svc_result.update(service.run(stop_service)), name="service"
    )
    t_start = time.monotonic()
    svc_thread.start()
    time.sleep(SETTLE_S)
    sim_summary: dict[str, Any] = {}
    proc = None
    sim_thread = None
    if use_vcan:
        proc = _sim_process(args, sim_log)
    else:
        assert sim is not None and sim_bus is not None

        def run_sim() -> None:
            try:
                sim.run(stop_sim)
                sim_summary.update(sim.summary().to_json())
            finally:
                sim_bus.shutdown()

        sim_thread = threading.Thread(target=run_sim, name="simulator")
        sim_thread.start()

    def sim_running() -> bool:
        if proc is not None:
            return proc.poll() is None
        return sim_thread is not None and sim_thread.is_alive()

    header = f"{args.scenario} on {bus_name}"
    try:
        _show(latest, sim_running, bands, header)
    except KeyboardInterrupt:
        stop_sim.set()
        if proc is not None:
            proc.terminate()
    finally:
        if sim_thread is not None:
            sim_thread.join()
        if proc is not None:
            out, _ = proc.communicate(timeout=30)
            if proc.returncode != 0:
                log.error("the simulator process exited with %d", proc.returncode)
            elif out.strip():
                sim_summary.update(json.loads(out.strip().splitlines()[-1]))
        time.sleep(SETTLE_S)
        stop_service.set()
        svc_thread.join()
        link.close()
        recorder.close()
    if not svc_result:
        raise RuntimeError("the service thread ended without a summary (see the log)")
    summary = {
        "duration_s": time.monotonic() - t_start,
        "frames_rx": svc_result["frames_rx"],
        "frames_tx": svc_result["frames_tx"],
        "dropped": svc_result["dropped"],
        "bus": bus_name,
        "latency_ms_p50": svc_result["latency_ms_p50"],
        "latency_ms_p99": svc_result["latency_ms_p99"],
        "max_abs_ltr": svc_result["max_abs_ltr"],
        "warnings": _sim_times(svc_result["warnings"], service.stats.first_frame_t),
        "e2e_errors": svc_result["e2e_errors"],
        "lead_time_s": sim_summary.get("lead_time_s"),
        "lead_time_by_level": sim_summary.get("lead_time_by_level"),
        "t_liftoff": sim_summary.get("t_liftoff"),
        "log": str(svc_log),
        "sim_log": str(sim_log),
    }
    if not args.json:
        _print_summary(summary)
    return summary


def _sim_times(warnings: list[dict[str, Any]], t0: float | None) -> list[dict[str, Any]]:
    """The service's level changes with ``t`` from its first received frame [s] (the
    service runs on the sensors' timebase, so that is the simulator's clock)."""
    t0 = t0 if t0 is not None else 0.0
    return [{**w, "t": round(w["t"] - t0, 3)} for w in warnings]


def _show(latest: list[LiveView], running: Any, bands: WarningConfig, header: str) -> None:
    """The live view until the simulator ends: rich on a terminal, plain lines otherwise."""
    if sys.stdout.isatty():
        from rich.console import Console
        from rich.live import Live

        console = Console()
        view = render(latest[0], bands, header)
        with logs_through(console), Live(view, console=console, refresh_per_second=10) as lv:
            while running():
                lv.update(render(latest[0], bands, header))
                time.sleep(0.1)
            lv.update(render(latest[0], bands, header))
    else:
        plain = PlainView(sys.stderr)
        while running():
            plain.update(latest[0])
            time.sleep(0.05)


def _print_summary(s: dict[str, Any]) -> None:
    print(
        f"bus {s['bus']}: {s['frames_rx']} frames in, {s['frames_tx']} out, "
        f"{s['dropped']} dropped, {s['e2e_errors']} E2E errors"
    )
    print(
        f"latency trigger frame -> RolloverWarning: p50 {figure(s['latency_ms_p50'], '.2f')} ms, "
        f"p99 {figure(s['latency_ms_p99'], '.2f')} ms"
    )
    print(f"max |LTR| {s['max_abs_ltr']:.3f}")
    firsts = {}
    for w in s["warnings"]:
        firsts.setdefault(w["name"], w["t"])
    reached = ", ".join(f"{name} at {t:.2f} s" for name, t in firsts.items() if name != "None")
    print(f"levels reached: {reached or 'none'} ({len(s['warnings'])} level changes)")
    if s["t_liftoff"] is not None:
        print(f"simulated lift-off at t = {s['t_liftoff']:.2f} s (sim time)")
    for level, lead in (s.get("lead_time_by_level") or {}).items():
        print(f"  lead time of {level}: {'—' if lead is None else f'{lead:.2f} s'}")
    print(f"drive log: {s['log']} (service), {s['sim_log']} (simulator, truth)")
