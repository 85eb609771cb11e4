"""The import layers (pyproject's ``[tool.importlinter]``) name every module: a module
added to ``service/`` and left out of the contracts' lists would escape them."""

from __future__ import annotations

import pkgutil
import tomllib
from pathlib import Path

import service

PYPROJECT = Path(__file__).parents[1] / "pyproject.toml"


def test_the_truck_contracts_list_every_module_but_the_commands() -> None:
    contracts = tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]["contracts"]
    modules = {f"service.{m.name}" for m in pkgutil.iter_modules(service.__path__)}
    listed = [
        set(c["source_modules"]) - {"sim"}
        for c in contracts
        if c["type"] == "forbidden" and c["forbidden_modules"] in (["sim"], ["service.cli"])
    ]
    assert len(listed) == 2
    for names in listed:
        assert names == modules - {"service.cli"}, sorted(names ^ (modules - {"service.cli"}))
