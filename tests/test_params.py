"""The parameter file: default figures, validation with one clear error."""

import tomllib
from pathlib import Path

import pytest

from service.derived import derived_figures
from service.errors import ConfigError
from service.params import load_vehicle, vehicle_from_dict

DEFAULT = Path(__file__).parents[1] / "service" / "vehicle.toml"


def test_default_vehicle_has_the_published_properties(vehicle):
    """MODEL.md §6: bounce ~1.3 Hz, hop 9-10 Hz, roll gain ~8 deg/g, SRT ~0.4 g."""
    d = derived_figures(vehicle)
    assert vehicle.total_mass_kg == 40000 and d["Ms"] == 36100
    assert 1.1 < d["bounce_hz"] < 1.5
    assert all(8.5 < f < 11 for f in d["hop_hz"])
    assert 6 < d["roll_gain_deg_per_g"] < 11
    assert 0.3 < d["srt_g"] < 0.5  # UMTRI: loaded tractor-semitrailers 0.25-0.40 g


def _raw():
    return tomllib.loads(DEFAULT.read_text())


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["axles"][1].pop("ks"), "missing key 'axles[1].ks'"),
        (lambda d: d["axles"][0].update(kss=1.0), "unknown key 'axles[0].kss'"),
        (lambda d: d.update(Ix=-3.0), "key 'Ix' must be > 0"),
        (lambda d: d.update(h_cg="tall"), "key 'h_cg' must be a number"),
        (lambda d: d["axles"][2].update(mu_kg=30000.0), "'axles[2].mu_kg' must be below"),
        (lambda d: d["plant"].update(ct=[1.0, 2.0]), "key 'plant.ct' must be a list of 3"),
        (lambda d: d.update(h_rc=3.0), "'h_cg' must exceed 'h_rc'"),
        (lambda d: d["axles"].pop(), "'axles' must hold 3"),
        (lambda d: d.update(flux=1), "unknown key 'flux'"),
    ],
)
def test_bad_parameters_name_the_key(edit, message):
    data = _raw()
    edit(data)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")) as e:
        vehicle_from_dict(data, "my.toml")
    assert str(e.value).startswith("my.toml: ") and "\n" not in str(e.value)


def test_bad_toml_syntax_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("g = = 9.81\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_vehicle(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_vehicle(tmp_path / "absent.toml")


def test_file_round_trip(tmp_path):
    p = tmp_path / "v.toml"
    p.write_text(DEFAULT.read_text())
    assert load_vehicle(p).axles == load_vehicle().axles
