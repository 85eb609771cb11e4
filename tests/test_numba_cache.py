"""numba's cache keyed on the package's sources (service/__init__.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import service


def _child_cache_dir(env: dict[str, str]) -> str:
    code = "import numba, service; print(numba.config.CACHE_DIR)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_the_cache_folder_is_named_by_the_sources(tmp_path: Path) -> None:
    digest = service.source_digest()
    base = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    assert _child_cache_dir(base) == str(tmp_path / "cache" / digest)
    keyed = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache" / digest)}
    assert _child_cache_dir(keyed) == str(tmp_path / "cache" / digest)  # not keyed twice
    home = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    home["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    assert _child_cache_dir(home) == str(tmp_path / "xdg" / "rollover" / "numba" / digest)


def test_any_source_change_gives_another_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A kernel's callee in another module changing (numba would keep the caller's stale
    machine code) changes the folder."""
    copy = tmp_path / "service"
    shutil.copytree(Path(service.__file__).parent, copy, ignore=shutil.ignore_patterns("*.pyc"))
    monkeypatch.setattr(service, "_PACKAGE", copy)
    before = service.source_digest()
    assert before == service.source_digest()
    observer = copy / "estimation" / "observer" / "cycle.py"
    observer.write_text(observer.read_text() + "\n# changed\n")
    assert service.source_digest() != before
    after = service.source_digest()
    params = copy / "vehicle" / "params.py"  # no kernel, but constants the kernels read (N_WHEELS)
    params.write_text(params.read_text() + "\n# changed\n")
    assert service.source_digest() != after
