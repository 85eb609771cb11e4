"""``rollover run``: the onboard service on a python-can interface, until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

from service.errors import ConfigError
from service.estimation.estimator import ESTIMATORS
from service.onboard.recorder import Recorder
from service.onboard.runtime import RolloverService, ServiceConfig, open_link
from service.onboard.scheduling import policy_name
from service.onboard.warmup import warm_up
from service.vehicle_file import load_vehicle_file

from . import options
from .live_view import figure

HELP = "run the onboard rollover warning service on a CAN bus"

log = logging.getLogger(__name__)

RECORD_BUDGET_MB = 2048.0
"""Default size budget of a --record directory [MB]; the oldest drives go first."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``run``."""
    p.add_argument("--interface", help="python-can interface (socketcan, virtual, pcan, ...)")
    p.add_argument("--channel", help="channel (can0, vcan0, a virtual bus name, ...)")
    p.add_argument("--bitrate", type=options.bitrate, help="bit rate [bit/s], if settable")
    p.add_argument(
        "--record",
        type=Path,
        help="drive log: a .mcap file, or a directory for timestamped drives (size budget); "
        "a recording that fails raises a DTC, the service runs on",
    )
    p.add_argument(
        "--record-budget-mb",
        type=options.megabytes,
        default=RECORD_BUDGET_MB,
        help="size budget of a --record directory [MB], held during a drive too (oldest "
        "drives removed first, a drive split in parts of half the budget)",
    )
    p.add_argument("--vehicle", help="vehicle TOML file (default: the packaged 40 t vehicle)")
    p.add_argument(
        "--estimator", choices=sorted(ESTIMATORS), default="smo", help="estimator (default smo)"
    )
    p.add_argument(
        "--source-address",
        type=options.source_address,
        default=0x2A,
        help="preferred J1939 source address (default 0x2A)",
    )
    options.add_input_address(
        p,
        "accept an input from this source address instead of the DBC's (e.g. VDC2=0x0C); its "
        "PGN from any other address is foreign and raises DTC 'two senders'",
    )
    p.add_argument(
        "--foxglove", metavar="[HOST:]PORT", help="stream the topics live over Foxglove WebSocket"
    )
    p.add_argument(
        "--foxglove-origin",
        metavar="HOST_OR_ORIGIN,...",
        help="--foxglove: browser origins allowed to connect, hosts (any port) or origins, "
        "or * (default: localhost, 127.0.0.1, ::1)",
    )
    p.add_argument(
        "--duration", type=options.seconds, help="stop after this long [s] (default: until SIGTERM)"
    )
    p.add_argument(
        "--speedup",
        type=options.speedup,
        default=1.0,
        help="sensor seconds per wall second, for a drive replayed slower or faster than real "
        "time (match the simulator's --speedup); default 1",
    )
    p.add_argument(
        "--warm-up",
        action="store_true",
        help="compile the numeric kernels (numba cache) and exit; for ExecStartPre=",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> dict[str, Any] | None:
    """Open the bus, run the service until a signal (or --duration), report."""
    if args.warm_up:
        warm_up()
        return None
    if not args.interface or not args.channel:
        raise ConfigError("--interface IF and --channel CH are required")
    vehicle = load_vehicle_file(args.vehicle)
    publisher = None
    if args.foxglove is not None:
        from service.onboard.foxglove_live import (
            DEFAULT_ORIGINS,
            FoxgloveLive,
            parse_endpoint,
            parse_origins,
        )

        host, port = parse_endpoint(args.foxglove)
        origins = DEFAULT_ORIGINS
        if args.foxglove_origin is not None:
            origins = parse_origins(args.foxglove_origin)
        publisher = FoxgloveLive(host, port, origins)
        log.info("Foxglove WebSocket on ws://%s:%d", host, publisher.port)
    from service.onboard.notify import SystemdNotifier

    notifier = SystemdNotifier()
    wd = notifier.watchdog_interval_s()
    warm_up()  # the kernels before the bus: no first cycle pays their loading
    log.info("CPU scheduling: %s", policy_name())
    link = open_link(args.interface, args.channel, args.bitrate)
    recorder = None
    if args.record is not None:  # a recorder that fails is logged and the service runs on
        recorder = Recorder(args.record, budget_bytes=args.record_budget_mb * 1e6)
        if not recorder.failed:
            log.info("recording to %s", recorder.path)
    config = ServiceConfig(
        estimator=args.estimator,
        source_address=args.source_address,
        input_addresses=args.input_address,
        watchdog_s=None if wd is None else wd / 2,
        speedup=args.speedup,
    )
    service = RolloverService(
        link, vehicle, config, recorder=recorder, publisher=publisher, notifier=notifier
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        # nothing but the flag: a log write interrupted by the signal would raise
        # "reentrant call" from a logging call here, and the stop would be lost
        received.append(signum)
        stop.set()

    received: list[int] = []
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    until = time.monotonic() + args.duration if args.duration else float("inf")
    try:
        summary = service.run(stop, until_mono=until)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        if received:
            log.info("%s: stopped", signal.Signals(received[0]).name)
        link.close()
        if recorder is not None:
            recorder.close()
        if publisher is not None:
            publisher.close()
    if recorder is not None:
        summary["log"] = str(recorder.path)
        summary["recording_error"] = None if recorder.error is None else str(recorder.error)
    if not args.json:
        log.info(
            "stopped: %d cycles, %d frames in, %d out, %d dropped, latency p99 %s ms",
            summary["cycles"],
            summary["frames_rx"],
            summary["frames_tx"],
            summary["dropped"],
            figure(summary["latency_ms_p99"], ".2f"),
        )
    return summary
