"""Many drives at once: a process pool on this machine, or a Dask cluster.

Each drive is analysed in a worker process of its own by
:func:`analyze_summary` (the summary only: the per-cycle series stays in the
worker), so N workers give up to N× one worker's throughput (the drives are
independent; the cost is the per-cycle chain). With ``scheduler`` set, the
drives go to a ``dask.distributed`` cluster instead (``Client(scheduler)``,
one task per drive); the results, hence the fleet summary, are the same.
Results come back in the order of the inputs.

A drive that is bad input (any :class:`~service.errors.RolloverError` of its own: a
damaged or foreign file) is skipped, on every path, and listed with its reason in
:attr:`FleetAnalysis.skipped`, each with one warning naming the file, so one junk file
never costs the fleet; when not one drive could be analysed the run is bad input.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from service.analysis.drive import analyze_drive
from service.analysis.weighing import WeightLimits
from service.errors import ConfigError, LogError, RolloverError
from service.vehicle.params import Vehicle

log = logging.getLogger(__name__)

DASK_TIMEOUT_S = 10.0
"""How long to wait for the Dask scheduler to answer [s]."""


@dataclass
class FleetAnalysis:
    """drives: the summaries of the drives analysed, in the order of the inputs;
    skipped: the bad ones, ``{"input": path, "reason": the error's line}``, in order."""

    drives: list[dict[str, Any]]
    skipped: list[dict[str, str]]


def analyze_summary(
    path: Path,
    vehicle: Vehicle,
    estimator: str,
    limits: WeightLimits | None,
    input_addresses: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The summary of one drive (what a worker returns)."""
    return analyze_drive(
        path,
        vehicle=vehicle,
        estimator=estimator,
        keep_series=False,
        limits=limits,
        input_addresses=input_addresses,
    ).summary


def default_workers() -> int:
    """The cores this process may run on [-]."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def analyze_many(
    paths: Sequence[Path],
    *,
    vehicle: Vehicle,
    estimator: str = "smo",
    limits: WeightLimits | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    input_addresses: Mapping[str, int] | None = None,
) -> FleetAnalysis:
    """The summaries of ``paths``, in order: on a Dask cluster at ``scheduler``
    (``tcp://host:8786``) if given, else on ``workers`` processes (default: the cores).
    A bad drive is skipped (module docstring).

    Raises :class:`LogError` when not one drive could be analysed (naming the first bad
    file), :class:`ConfigError` for an unreachable scheduler.
    """
    if scheduler is not None:
        return _on_dask(paths, scheduler, vehicle, estimator, limits, input_addresses)
    n = min(workers or default_workers(), len(paths))
    if n <= 1:
        args = (vehicle, estimator, limits, input_addresses)
        return _collect(paths, (partial(analyze_summary, p, *args) for p in paths))
    with ProcessPoolExecutor(max_workers=n) as pool:
        futures = [
            pool.submit(analyze_summary, p, vehicle, estimator, limits, input_addresses)
            for p in paths
        ]
        return _collect(paths, (f.result for f in futures))


def _collect(
    paths: Sequence[Path], results: Iterable[Callable[[], dict[str, Any]]]
) -> FleetAnalysis:
    """Each drive's summary (``results``: one call per path, in order, that returns it or
    raises its error); the bad drives skipped and warned about once the fleet has a good
    one, or :class:`LogError` when none is."""
    drives: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    for path, result in zip(paths, results, strict=True):
        try:
            drives.append(result())
        except RolloverError as exc:
            skipped.append({"input": str(path), "reason": str(exc)})
    if not drives:
        first = skipped[0]["reason"] if skipped else "no inputs"
        raise LogError(f"none of {len(paths)} drives could be analysed; the first: {first}")
    for s in skipped:
        log.warning("%s: skipped, bad input (%s)", s["input"], s["reason"])
    return FleetAnalysis(drives, skipped)


def _on_dask(
    paths: Sequence[Path],
    scheduler: str,
    vehicle: Vehicle,
    estimator: str,
    limits: WeightLimits | None,
    input_addresses: Mapping[str, int] | None,
) -> FleetAnalysis:
    from distributed import Client  # only for a cluster: a heavy import

    try:
        client = Client(scheduler, timeout=DASK_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"Dask scheduler {scheduler}: cannot connect ({exc})") from exc
    with client:
        log.info("analyze: %d drives on the Dask cluster at %s", len(paths), scheduler)
        futures = client.map(
            analyze_summary,
            list(paths),
            vehicle=vehicle,
            estimator=estimator,
            limits=limits,
            input_addresses=input_addresses,
            pure=False,
        )
        return _collect(paths, (f.result for f in futures))
