"""The import layers (pyproject's ``[tool.importlinter]``) name every module: a module
or package added to ``service/`` and left out of the contracts' lists would escape them."""

from __future__ import annotations

import pkgutil
import tomllib
from pathlib import Path
from typing import Any

import service

PYPROJECT = Path(__file__).parents[1] / "pyproject.toml"
CHILDREN = {m.name for m in pkgutil.iter_modules(service.__path__)}
"""What ``service/`` holds: its modules and packages."""


def _contracts() -> list[dict[str, Any]]:
    return tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]["contracts"]


def test_the_architecture_layers_name_every_module_and_package_of_service() -> None:
    (layers,) = [c for c in _contracts() if c["type"] == "layers"]
    assert layers["containers"] == ["service"]
    named = [n.strip() for layer in layers["layers"] for n in layer.replace(":", "|").split("|")]
    assert len(named) == len(set(named)), named
    assert set(named) == CHILDREN, sorted(set(named) ^ CHILDREN)


def test_every_package_of_service_is_checked_for_import_circles() -> None:
    (acyclic,) = [c for c in _contracts() if c["type"] == "acyclic_siblings"]
    packages = {f"service.{m.name}" for m in pkgutil.iter_modules(service.__path__) if m.ispkg} | {
        "service.estimation.observer"
    }
    assert packages <= set(acyclic["ancestors"]), sorted(packages - set(acyclic["ancestors"]))


def test_the_truck_contracts_list_every_module_but_the_commands() -> None:
    modules = {f"service.{m}" for m in CHILDREN}
    listed = [
        set(c["source_modules"]) - {"sim"}
        for c in _contracts()
        if c["type"] == "forbidden" and c["forbidden_modules"] in (["sim"], ["service.cli"])
    ]
    assert len(listed) == 2
    for names in listed:
        assert names == modules - {"service.cli"}, sorted(names ^ (modules - {"service.cli"}))
