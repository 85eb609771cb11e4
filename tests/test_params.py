"""The parameter file: default figures, validation with one clear error."""

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from service.config import MAX_FILE_BYTES, Bounds, check_fields, table_to_dataclass
from service.errors import ConfigError
from service.vehicle.derived import derived_figures
from service.vehicle.params import load_vehicle, vehicle_from_dict, vehicle_to_dict
from service.vehicle_file import load_vehicle_file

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
        (lambda d: d.update(Ix=-3.0), r"key 'Ix' must be in \[100, 1e\+06\]"),
        (lambda d: d.update(h_cg="tall"), "key 'h_cg' must be a number"),
        (lambda d: d["axles"][0].update(mu_kg=8000.0), "'axles[0].mu_kg' must be below"),
        (lambda d: d["plant"].update(ct=[1.0, 2.0]), "key 'plant.ct' must be a list of 3"),
        (lambda d: d.update(h_rc=3.0), "'h_cg' must exceed 'h_rc'"),
        (lambda d: d["axles"].pop(), "'axles' must hold 3"),
        (lambda d: d.update(flux=1), "unknown key 'flux'"),
    ],
)
def test_bad_parameters_name_the_key(edit, message):
    data = _raw()
    edit(data)
    with pytest.raises(ConfigError, match=message if "\\" in message else re.escape(message)) as e:
        vehicle_from_dict(data, "my.toml")
    assert str(e.value).startswith("my.toml: ") and "\n" not in str(e.value)


def test_bad_toml_syntax_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("g = = 9.81\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_vehicle(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_vehicle(tmp_path / "absent.toml")


def _value(x: object) -> str:
    return f'"{x}"' if isinstance(x, str) else repr(list(x) if isinstance(x, tuple) else x)


def _dump_toml(data: dict) -> str:
    """The few TOML shapes of a vehicle file: scalars, [[axles]], [plant]."""
    lines = [f"{k} = {_value(v)}" for k, v in data.items() if k not in ("axles", "plant")]
    for axle in data["axles"]:
        lines += ["[[axles]]", *(f"{k} = {_value(v)}" for k, v in axle.items())]
    lines += ["[plant]", *(f"{k} = {_value(v)}" for k, v in data["plant"].items())]
    return "\n".join(lines) + "\n"


def test_file_round_trip(tmp_path):
    """vehicle_to_dict -> TOML -> load_vehicle gives the same parameter set (the file
    written from the loaded vehicle, not the packaged text loaded twice)."""
    v = load_vehicle()
    data = vehicle_to_dict(v)
    del data["source"]
    data["axles"][1]["ks"] = 0.45e6  # a changed value must travel too
    p = tmp_path / "v.toml"
    p.write_text(_dump_toml(data), encoding="utf-8")
    back = load_vehicle(p)
    assert back.axles[1].ks == 0.45e6
    assert back.axles[0] == v.axles[0] and back.axles[2] == v.axles[2]
    assert back.plant == v.plant
    assert (back.g, back.Ix, back.h_cg, back.h_rc, back.r_w) == (v.g, v.Ix, v.h_cg, v.h_rc, v.r_w)
    again = vehicle_to_dict(back)
    del again["source"]
    assert again == data


def _one_line(exc: pytest.ExceptionInfo, src: str) -> str:
    msg = str(exc.value)
    assert msg.startswith(f"{src}: ") and "\n" not in msg
    return msg


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (DEFAULT.read_bytes().replace(b"# Default vehicle", b"# V\xe9hicule", 1), "not UTF-8"),
        (bytes(range(256)) * 4, "not UTF-8"),
        (b"\x00" * (MAX_FILE_BYTES + 1), "larger than"),
    ],
    ids=["latin-1-comment", "binary", "huge"],
)
def test_a_file_that_is_not_utf8_text_names_the_file(tmp_path, content, message):
    p = tmp_path / "bad.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=message) as e:
        load_vehicle(p)
    _one_line(e, str(p))


def test_dev_zero_is_read_bounded():
    """/dev/zero never ends: it is refused as a device, before any read."""
    if not Path("/dev/zero").exists():
        pytest.skip("no /dev/zero")
    with pytest.raises(ConfigError, match="not a regular file") as e:
        load_vehicle("/dev/zero")
    _one_line(e, "/dev/zero")


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["axles"][2].update(load_kg=1e12), "axles[2].load_kg"),
        (lambda d: d.update(h_cg=1e6), "h_cg"),
        (lambda d: d["axles"][0].update(track_m=1e-9), "axles[0].track_m"),
        (lambda d: d.update(r_w=2.5), "r_w"),
        (lambda d: d["axles"][1].update(ks=1e300), "axles[1].ks"),
        (lambda d: d.update(g=98.1), "g"),
        (lambda d: d["plant"].update(rebound_ratio=1e9), "plant.rebound_ratio"),
    ],
    ids=["load-1e12-kg", "h_cg-1e6", "track-1nm", "wheel-above-cog", "ks-1e300", "g", "ratio"],
)
def test_physically_absurd_vehicles_are_refused(edit, key):
    data = _raw()
    edit(data)
    with pytest.raises(ConfigError, match=re.escape(f"'{key}'")) as e:
        vehicle_from_dict(data, "my.toml")
    _one_line(e, "my.toml")


def test_roll_stiffness_must_exceed_the_overturning_rate():
    """Σ Kφ_j > Ms·g·h_r: a tall CoG on soft springs (each value plausible alone) is
    statically unstable in roll and refused; the default vehicle clears it 7-fold."""
    v = load_vehicle()
    margin = sum(v.roll_stiffness) / (v.Ms * v.g * v.h_r)
    assert 5 < margin < 10
    data = _raw()
    data["h_cg"] = 3.9
    for a in data["axles"]:
        a.update(ks=2e4, karb=0.0)
    with pytest.raises(ConfigError, match=r"roll stiffness .* not above Ms\*g\*h_r") as e:
        vehicle_from_dict(data, "my.toml")
    _one_line(e, "my.toml")


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ("[observer]\nh1 = [1.0, -1.0, 1.0]", "observer.h1[1]"),
        ("[warning]\ncaution_ltr = 2.0", "warning.caution_ltr"),
        ("[warning.ttr]\nhorizon_s = -1.0", "warning.ttr.horizon_s"),
        ("[ukf]\nalpha = 3.0", "ukf.alpha"),
        ("[ukf]\nsubsteps = 2.5", "ukf.substeps"),
    ],
)
def test_every_table_is_validated_on_load(tmp_path, table, key):
    """``rollover params`` loads the file only (:func:`service.vehicle_file.
    load_vehicle_file`, as every command does): each owned table fails there already."""
    text = DEFAULT.read_text(encoding="utf-8")
    name = table.split("]")[0] + "]"
    start = text.index("\n" + name + "\n")
    end = text.find("\n[", start + 1)
    text = text[:start] + "\n" + table + "\n" + (text[end:] if end > 0 else "")
    p = tmp_path / "v.toml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=re.escape(f"'{key}'")) as e:
        load_vehicle_file(p)
    _one_line(e, str(p))


def test_table_to_dataclass_rules():
    """The one table validator: defaults, kinds from the defaults, unknown keys."""

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        gain: float = 1.0
        steps: int = 2
        flag: bool = True
        trio: tuple[float, float, float] = (1.0, 2.0, 3.0)

        def __post_init__(self) -> None:
            check_fields(self, "t.", {"steps": Bounds(1, 9)}, item_names=("a", "b", "c"))

    assert table_to_dataclass(Cfg, {}, "t.") == Cfg()
    assert table_to_dataclass(Cfg, {"trio": [4, 5, 6]}, "t.").trio == (4, 5, 6)
    for table, message in [
        ({"gain": 0.0}, "key 't.gain' must be > 0"),
        ({"steps": 2.0}, "key 't.steps' must be an integer"),
        ({"steps": 10}, r"key 't.steps' must be in \[1, 9\]"),
        ({"flag": 1}, "key 't.flag' must be true or false"),
        ({"trio": [1.0, 2.0]}, r"key 't.trio' must be a list of 3 numbers \(a, b, c\)"),
        ({"trio": [1.0, -2.0, 3.0]}, r"key 't.trio\[1\]' \(b\) must be > 0"),
        ({"gian": 1.0}, "f.toml: unknown key 't.gian'"),
    ]:
        with pytest.raises(ConfigError, match=message):
            table_to_dataclass(Cfg, table, "t.", "f.toml")
    with pytest.raises(ConfigError, match=r"f\.toml: key 't' must be a table"):
        table_to_dataclass(Cfg, [1], "t.", "f.toml")
