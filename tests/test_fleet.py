"""Fleet mode: the process pool and a real local Dask cluster give the same summaries."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from service.analysis.fleet import analyze_many
from service.analysis.summary import fleet_summary
from service.errors import ConfigError, LogError
from service.vehicle.params import Vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario

VOLATILE = {"elapsed_s", "realtime_factor", "chain_us_per_cycle"}


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory, vehicle: Vehicle) -> list[Path]:
    tmp = tmp_path_factory.mktemp("fleet")
    paths = []
    for k, name in enumerate(("lane-change", "double-lane-change", "pothole")):
        path = tmp / f"{name}.log"
        write_drive(get_scenario(name).build(k, 6.0), vehicle, None, candump=path)
        paths.append(path)
    return paths


def _stable(summaries: list[dict]) -> list[dict]:
    return [{k: v for k, v in s.items() if k not in VOLATILE} for s in summaries]


@pytest.fixture(scope="module")
def junk(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Bad drives: random bytes named BLF, a candump log of prose, an MCAP cut to 10 bytes."""
    tmp = tmp_path_factory.mktemp("junk")
    (tmp / "noise.blf").write_bytes(bytes(range(256)) * 40)
    (tmp / "prose.log").write_text("not a candump line\n")
    (tmp / "cut.mcap").write_bytes(b"\x89MCAP0\r\n\x01\x00")
    return [tmp / "noise.blf", tmp / "prose.log", tmp / "cut.mcap"]


def _skipped(fleet: object) -> list[str]:
    return [Path(s["input"]).name for s in fleet.skipped]  # type: ignore[attr-defined]


@pytest.mark.slow
def test_dask_cluster_gives_the_pools_fleet_summary(
    drives: list[Path], junk: list[Path], vehicle: Vehicle
) -> None:
    """The pool, one process and a Dask cluster: the same summaries, and the same bad
    drives skipped (a junk file among the inputs)."""
    from distributed import LocalCluster

    inputs = [drives[0], junk[0], *drives[1:]]
    pool_run = analyze_many(inputs, vehicle=vehicle, workers=2)
    serial_run = analyze_many(inputs, vehicle=vehicle, workers=1)
    pool, serial = pool_run.drives, serial_run.drives
    assert _stable(pool) == _stable(serial)
    assert _skipped(pool_run) == _skipped(serial_run) == ["noise.blf"]
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        timeout=60,
        death_timeout=60,
    ) as cluster:
        dask_run = analyze_many(inputs, vehicle=vehicle, scheduler=cluster.scheduler_address)
    dask = dask_run.drives
    assert _skipped(dask_run) == ["noise.blf"]
    assert [d["input"] for d in dask] == [str(p) for p in drives]
    assert _stable(dask) == _stable(pool)
    assert fleet_summary(_stable(dask)) == fleet_summary(_stable(pool))


def test_an_unreachable_scheduler_is_bad_input(drives: list[Path], vehicle: Vehicle) -> None:
    with pytest.raises(ConfigError, match="cannot connect"):
        analyze_many(drives[:1], vehicle=vehicle, scheduler="tcp://127.0.0.1:1")


def _analyze(*args: Path | str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "analyze", *map(str, args), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_junk_file_is_skipped_counted_and_named_not_the_end_of_the_fleet(
    drives: list[Path], junk: list[Path], workers: int
) -> None:
    """One process and the pool: every bad drive skipped with one warning line naming
    it, the fleet JSON counts and lists them with the reason, exit 0."""
    out = _analyze(drives[0], *junk, drives[1], "--workers", str(workers))
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    fleet = result["fleet"]
    assert [Path(d["input"]).name for d in result["drives"]] == [drives[0].name, drives[1].name]
    assert fleet["drives"] == 2 and fleet["skipped"] == 3
    assert [Path(s["input"]).name for s in fleet["skipped_drives"]] == [p.name for p in junk]
    for s in fleet["skipped_drives"]:
        assert s["input"] in s["reason"] and "\n" not in s["reason"]
    warned = [line for line in out.stderr.splitlines() if "skipped, bad input" in line]
    assert len(warned) == 3 and all(str(p) in w for p, w in zip(junk, warned, strict=True))


def test_a_fleet_of_nothing_but_junk_is_bad_input(junk: list[Path], vehicle: Vehicle) -> None:
    """Not one drive analysed: exit 2 with one error line (how many, the first bad file)
    and no skip warnings (the readers' own warnings, such as the MCAP salvage, stay)."""
    with pytest.raises(LogError, match="none of 3 drives"):
        analyze_many(junk, vehicle=vehicle, workers=1)
    out = _analyze(*junk, "--workers", "2")
    assert out.returncode == 2 and out.stdout == ""
    [error] = [line for line in out.stderr.splitlines() if "error" in line]
    assert error.startswith("rollover analyze: error: ") and str(junk[0]) in error
    assert "skipped, bad input" not in out.stderr
