"""Shared fixtures: the default vehicle and its packed arrays."""

from pathlib import Path

import pytest

from service.params import Vehicle, load_vehicle

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def vehicle() -> Vehicle:
    """The packaged default 40 t tractor-semitrailer."""
    return load_vehicle()
