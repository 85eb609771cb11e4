"""Tests of sim.road: ISO 8608 synthesis, tracks' coherence, events, CSV profiles."""

from __future__ import annotations

import itertools
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import RoadError
from sim.road import (
    ISO8608_GD_N0,
    MEASURED_STANDIN_SEED,
    Bump,
    CompositeRoad,
    Crossfall,
    FlatRoad,
    IsoRoad,
    MeasuredRoad,
    Pothole,
    Road,
    Step,
    iso8608_coherence,
    iso8608_road,
    measured_standin_road,
)

DATA = Path(__file__).resolve().parent.parent / "sim" / "data" / "measured_profile.csv"


def _psd_fit(road: IsoRoad, length_m: float) -> list[tuple[float, float]]:
    """(log-log slope, Gd(n0) [m^3]) per track from a Welch PSD over 0.02..2 cycle/m.

    The Welch points are averaged in 20 logarithmic bins first so that every
    decade weighs the same in the fit; Gd(n0) is the geometric mean of
    P(n)·(n/n0)² over the bins (slope fixed at −2, as ISO 8608 classifies).
    """
    x = np.arange(0.0, length_m, road.dx)
    f, p = scipy.signal.welch(road.elevation(x), fs=1.0 / road.dx, nperseg=2**15, axis=-1)
    edges = np.geomspace(0.02, 2.0, 21)
    out = []
    for track in range(2):
        nb, pb = [], []
        for lo, hi in itertools.pairwise(edges):
            sel = (f >= lo) & (f < hi)
            nb.append(f[sel].mean())
            pb.append(p[track, sel].mean())
        n_bins, p_bins = np.array(nb), np.array(pb)
        slope = np.polyfit(np.log10(n_bins), np.log10(p_bins), 1)[0]
        gd = float(np.exp(np.mean(np.log(p_bins * (n_bins / 0.1) ** 2))))
        out.append((float(slope), gd))
    return out


# ------------------------------------------------------------------ ISO 8608


@pytest.mark.parametrize("road_class", ["A", "C", "E", "H"])
def test_iso_psd_slope_and_level(road_class: str) -> None:
    road = iso8608_road(road_class, 20_000.0, seed=11)
    mean = ISO8608_GD_N0[road_class]
    for slope, gd in _psd_fit(road, 20_000.0):
        assert slope == pytest.approx(-2.0, abs=0.2)
        assert mean / 2 <= gd <= mean * 2  # ISO 8608 class limits
        # Much tighter than the class: over seeds the fit scatters by ~1 % (the
        # amplitudes are deterministic, only leakage and phases vary), while a
        # factor-2 error in the PSD would sit exactly on a class limit.
        assert gd == pytest.approx(mean, rel=0.05)


def test_gd_override_and_exact_class_scaling() -> None:
    c = iso8608_road("C", 2_000.0, seed=5)
    d = iso8608_road("D", 2_000.0, seed=5)
    # Same phases, 4x the PSD: exactly twice the elevation.
    np.testing.assert_allclose(d.grid_elevation, 2.0 * c.grid_elevation, rtol=1e-12, atol=1e-15)
    custom = iso8608_road("A", 20_000.0, seed=2, gd_n0=100e-6)
    for _, gd in _psd_fit(custom, 20_000.0):
        assert gd == pytest.approx(100e-6, rel=0.05)


@pytest.mark.parametrize("n_test", [0.02, 0.05, 0.1, 0.3])
def test_left_right_coherence(n_test: float) -> None:
    """Coherency Re(S_lr)/sqrt(S_ll·S_rr), pooled over the Welch bins in n/1.25..n·1.25.

    Tolerance 0.05 (absolute): the estimate averages cos ψ_k over the lines in
    the band (~360 lines at 0.02 cycle/m, ~10 000 at 0.3 cycle/m on 40 km);
    std(cos ψ) ≤ 0.5, so the standard error is ≤ 0.03 at the lowest
    frequency and ~0.01 above (observed over six seeds: ≤ 0.024).
    """
    road = iso8608_road("C", 40_000.0, seed=3, coherence_nc=0.05)
    x = np.arange(0.0, 40_000.0, road.dx)
    h = road.elevation(x)
    f, pxy = scipy.signal.csd(h[0], h[1], fs=1.0 / road.dx, nperseg=2**14)
    _, p = scipy.signal.welch(h, fs=1.0 / road.dx, nperseg=2**14, axis=-1)
    band = (f >= n_test / 1.25) & (f <= n_test * 1.25)
    estimate = pxy[band].real.sum() / math.sqrt(p[0, band].sum() * p[1, band].sum())
    weights = p[0, band]
    expected = float((iso8608_coherence(f[band], 0.05) * weights).sum() / weights.sum())
    assert estimate == pytest.approx(expected, abs=0.05)
    # and the bare formula at the centre is close to the pooled expectation
    assert float(iso8608_coherence(n_test, 0.05)) == pytest.approx(expected, abs=0.03)


def test_coherence_limits() -> None:
    same = iso8608_road("B", 1_000.0, seed=1, coherence_nc=math.inf)
    np.testing.assert_array_equal(same.grid_elevation[0], same.grid_elevation[1])
    indep = iso8608_road("B", 40_000.0, seed=1, coherence_nc=0.0)
    h = indep.elevation(np.arange(0.0, 40_000.0, indep.dx))
    f, pxy = scipy.signal.csd(h[0], h[1], fs=20.0, nperseg=2**14)
    _, p = scipy.signal.welch(h, fs=20.0, nperseg=2**14, axis=-1)
    band = (f >= 0.02) & (f <= 2.0)
    assert abs(pxy[band].real.sum() / math.sqrt(p[0, band].sum() * p[1, band].sum())) < 0.05


def test_fft_is_the_sum_of_sinusoids() -> None:
    road = iso8608_road("C", 300.0, seed=9)
    n, a, phl, phr = road.sinusoids()
    assert n.min() >= 0.01 and n.max() <= 3.0
    np.testing.assert_allclose(np.diff(n), 1.0 / road.length_m, rtol=1e-9)
    np.testing.assert_allclose(a, np.sqrt(2 * 256e-6 * (n / 0.1) ** -2 / road.length_m))

    def direct(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        arg = 2 * np.pi * n[:, None] * x[None, :]
        h = np.array([(a[:, None] * np.cos(arg + ph[:, None])).sum(0) for ph in (phl, phr)])
        s = np.array(
            [
                (-2 * np.pi * n[:, None] * a[:, None] * np.sin(arg + ph[:, None])).sum(0)
                for ph in (phl, phr)
            ]
        )
        return h, s

    xg = road.grid_x[::37]
    hg, sg = direct(xg)
    e, s = road.elevation_and_slope(xg)
    np.testing.assert_allclose(e, hg, atol=1e-12)
    np.testing.assert_allclose(s, sg, atol=1e-10)
    xr = np.random.default_rng(0).uniform(0.0, road.length_m, 400)
    hr, sr = direct(xr)
    e, s = road.elevation_and_slope(xr)
    # between grid points: cubic Hermite error, well below 1e-3 of the signal
    assert np.abs(e - hr).max() < 1e-3 * hr.std()
    assert np.abs(s - sr).max() < 1e-2 * sr.std()


def test_seeds() -> None:
    a = iso8608_road("B", 5_000.0, seed=42)
    b = iso8608_road("B", 5_000.0, seed=42)
    c = iso8608_road("B", 5_000.0, seed=43)
    np.testing.assert_array_equal(a.grid_elevation, b.grid_elevation)
    diff = np.abs(a.grid_elevation - c.grid_elevation)
    assert diff.max() > 3 * a.grid_elevation.std()
    assert np.corrcoef(a.grid_elevation[0], c.grid_elevation[0])[0, 1] < 0.3


def test_long_road_builds() -> None:
    """An hour at 25 m/s: 90 km at 0.05 m, 1.8 M samples per track (its speed is part
    of `rollover bench`'s simulation figure, not asserted here)."""
    road = iso8608_road("C", 90_000.0, seed=1)
    assert road.length_m >= 90_000.0
    assert road.grid_elevation.shape[1] >= 1_800_000
    assert np.isfinite(road.elevation(np.array([0.0, 45_000.0, 89_999.0]))).all()


def test_domain_raise_and_wrap() -> None:
    road = iso8608_road("C", 1_000.0, seed=4)
    length = road.length_m
    road.elevation([0.0, length])  # both ends are on the road
    with pytest.raises(RoadError, match="outside the road"):
        road.elevation([length + 0.01])
    with pytest.raises(RoadError, match="outside the road"):
        road.slope(-1.0)
    wrapped = iso8608_road("C", 1_000.0, seed=4, beyond="wrap")
    x = np.linspace(-50.0, 50.0, 1001)
    np.testing.assert_allclose(wrapped.elevation(x + length), wrapped.elevation(x), atol=1e-12)
    np.testing.assert_allclose(wrapped.slope(x + 3 * length), wrapped.slope(x), atol=1e-9)
    np.testing.assert_allclose(wrapped.elevation(x[x >= 0]), road.elevation(x[x >= 0]))
    # seamless: the numerical derivative across the seam is the analytic slope
    h = 1e-4
    seam = (wrapped.elevation([length + h]) - wrapped.elevation([length - h])) / (2 * h)
    np.testing.assert_allclose(seam, wrapped.slope([length]), rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"road_class": "Z"}, "unknown ISO 8608 road class"),
        ({"length_m": -1.0}, "length"),
        ({"n_max": 20.0}, "n_max"),
        ({"n_min": 0.0}, "n_min"),
        ({"gd_n0": -1.0}, "Gd"),
        ({"coherence_nc": -0.1}, "coherence"),
        ({"beyond": "clamp"}, "beyond"),
    ],
)
def test_iso_bad_arguments(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"road_class": "C", "length_m": 100.0, "seed": 1}
    args.update(kwargs)
    with pytest.raises(RoadError, match=match):
        iso8608_road(**args)  # type: ignore[arg-type]


# ------------------------------------------------------------- slope vs elevation


def _numerical_slope(road: Road, x: np.ndarray, h: float = 1e-5) -> np.ndarray:
    return (road.elevation(x + h) - road.elevation(x - h)) / (2 * h)


def test_slope_matches_numerical_derivative_iso() -> None:
    road = iso8608_road("D", 500.0, seed=8)
    x = np.random.default_rng(1).uniform(1.0, 499.0, 2000)
    num = _numerical_slope(road, x)
    np.testing.assert_allclose(road.slope(x), num, atol=1e-6 * np.abs(num).max())


def test_slope_matches_numerical_derivative_measured() -> None:
    rng = np.random.default_rng(2)
    d = np.cumsum(rng.uniform(0.05, 0.2, 500))
    road = MeasuredRoad(d, rng.normal(0, 0.01, 500), rng.normal(0, 0.01, 500))
    mid = 0.5 * (d[1:] + d[:-1])  # inside the linear segments
    np.testing.assert_allclose(road.slope(mid), _numerical_slope(road, mid), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(road.elevation(d), road.samples, atol=1e-15)


@pytest.mark.parametrize(
    "event",
    [
        Bump(10.0, 0.8, 0.05),
        Pothole(10.0, 0.6, 0.04, edge=0.05, side="left"),
        Step(10.0, -0.03, ramp=0.1, side="right"),
        Crossfall(10.0, 20.0, 0.1, side="left"),
    ],
    ids=["bump", "pothole", "step", "crossfall"],
)
def test_event_slopes(event: Road) -> None:
    x = np.linspace(5.0, 35.0, 30_001) + 1.234e-4  # off the kinks of the ramps
    np.testing.assert_allclose(
        event.slope(x), _numerical_slope(event, x, 1e-6), atol=1e-6 * np.abs(event.slope(x)).max()
    )


# ------------------------------------------------------------------- events


def test_bump() -> None:
    b = Bump(100.0, 2.0, 0.04, side="left")
    assert b.extent == (100.0, 102.0)
    h = b.elevation([99.9, 100.0, 101.0, 102.0, 102.1])
    np.testing.assert_allclose(h[0], [0.0, 0.0, 0.04, 0.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(h[1], 0.0)
    x = np.linspace(95, 107, 12_001)
    e = b.elevation(x)
    assert e[0].max() == pytest.approx(0.04)
    assert x[np.argmax(e[0])] == pytest.approx(101.0, abs=1e-3)
    inside = (x > 100.0) & (x < 102.0)
    assert (e[0, inside] > 0).all() and (e[0, ~inside] == 0).all()


def test_pothole() -> None:
    p = Pothole(50.0, 0.5, 0.06, edge=0.03, side="right")
    x = np.linspace(49.0, 51.0, 20_001)
    e = p.elevation(x)
    np.testing.assert_array_equal(e[0], 0.0)
    assert e[1].min() == pytest.approx(-0.06)
    assert (e[1] <= 0).all()
    bottom = (x >= 50.03) & (x <= 50.47)
    np.testing.assert_allclose(e[1, bottom], -0.06)
    outside = (x < 50.0) | (x > 50.5)
    assert (e[1, outside] == 0).all()
    assert (e[1, (x > 50.0) & (x < 50.5)] < 0).all()
    with pytest.raises(RoadError, match="edges"):
        Pothole(0.0, 0.05, 0.02, edge=0.03)


def test_step() -> None:
    s = Step(20.0, 0.025, ramp=0.08)
    e = s.elevation([19.0, 20.0, 20.04, 20.08, 30.0, 1e6])
    np.testing.assert_allclose(e[0], [0.0, 0.0, 0.0125, 0.025, 0.025, 0.025], atol=1e-15)
    np.testing.assert_array_equal(e[0], e[1])
    down = Step(0.0, -0.01, side="left").elevation([1.0])
    np.testing.assert_allclose(down[:, 0], [-0.01, 0.0])


def test_crossfall() -> None:
    c = Crossfall(0.0, 50.0, 0.1, side="left")
    e, s = c.elevation_and_slope([-1.0, 25.0, 50.0, 500.0])
    np.testing.assert_allclose(e[0], [0.0, 0.05, 0.1, 0.1])
    np.testing.assert_array_equal(e[1], 0.0)
    np.testing.assert_allclose(s[0], [0.0, 0.002, 0.0, 0.0])
    # 3 degrees, right side lower (theta > 0), over a 2 m track
    right = Crossfall.from_angle(0.0, 30.0, math.radians(3.0), 2.0, side="right")
    h = right.elevation([100.0])
    assert h[0, 0] == 0.0 and h[1, 0] == pytest.approx(-2.0 * math.tan(math.radians(3.0)))
    assert math.atan((h[0, 0] - h[1, 0]) / 2.0) == pytest.approx(math.radians(3.0))
    left = Crossfall.from_angle(0.0, 30.0, math.radians(3.0), 2.0, side="left")
    assert left.elevation([100.0])[0, 0] == pytest.approx(-h[1, 0])
    with pytest.raises(RoadError, match="left' or 'right"):
        Crossfall(0.0, 10.0, 0.1, side="both")


@pytest.mark.parametrize(
    "make",
    [
        lambda: Bump(0.0, -1.0, 0.1),
        lambda: Bump(0.0, 1.0, 0.1, side="middle"),  # type: ignore[arg-type]
        lambda: Pothole(0.0, 1.0, -0.05),
        lambda: Step(0.0, 0.01, ramp=0.0),
        lambda: Crossfall(math.nan, 10.0, 0.1, side="left"),
    ],
)
def test_bad_events(make: object) -> None:
    with pytest.raises(RoadError):
        make()  # type: ignore[operator]


# ---------------------------------------------------------------- composite


def test_composite_adds() -> None:
    iso = iso8608_road("B", 500.0, seed=7)
    bump = Bump(100.0, 1.0, 0.05, side="left")
    cross = Crossfall(200.0, 10.0, -0.04, side="right")
    x = np.linspace(0.0, 400.0, 4001)
    total = iso + bump + cross
    assert isinstance(total, CompositeRoad) and len(total.parts) == 3  # flattened
    for got, parts in (
        (total.elevation(x), [r.elevation(x) for r in (iso, bump, cross)]),
        (total.slope(x), [r.slope(x) for r in (iso, bump, cross)]),
    ):
        np.testing.assert_allclose(got, sum(parts), atol=1e-15)
    np.testing.assert_array_equal(sum([iso, bump, cross]).elevation(x), total.elevation(x))
    np.testing.assert_array_equal(CompositeRoad([iso, bump, cross]).slope(x), total.slope(x))
    assert total.x_start == 0.0 and total.x_end == iso.length_m
    with pytest.raises(RoadError, match="outside"):
        total.elevation([iso.length_m + 1.0])
    with pytest.raises(TypeError):
        _ = iso + 1.0  # type: ignore[operator]


def test_flat_road_and_x_checks() -> None:
    flat = FlatRoad()
    e, s = flat.elevation_and_slope(np.linspace(-1e5, 1e5, 11))
    assert e.shape == s.shape == (2, 11)
    assert not e.any() and not s.any()
    assert flat.elevation(3.0).shape == (2, 1)
    assert flat.elevation([]).shape == (2, 0)
    with pytest.raises(RoadError, match="1-D"):
        flat.elevation(np.zeros((2, 2)))
    with pytest.raises(RoadError, match="finite"):
        flat.slope([0.0, math.nan])


# ---------------------------------------------------------------------- CSV


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_csv_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    d = np.arange(0.0, 100.0, 0.1)
    original = MeasuredRoad(d, rng.normal(0, 0.01, d.size), rng.normal(0, 0.01, d.size))
    path = tmp_path / "profile.csv"
    original.to_csv(path, comments=["written by the test", "", "mm, 0.1 mm"])
    back = MeasuredRoad.from_csv(path)
    np.testing.assert_allclose(back.distance, d, atol=5e-5)
    np.testing.assert_allclose(back.samples, original.samples, atol=0.05e-3 + 1e-12)
    assert "profile.csv" in back.name


def test_csv_without_header_with_comments(tmp_path: Path) -> None:
    path = _write(
        tmp_path / "apl.csv",
        "# APL run 3\n\n0.0, 1.0, -2.0  # start\n  0.5,2.0,-1.5\n# a comment\n1.0,3.5,0\n",
    )
    road = MeasuredRoad.from_csv(path)
    np.testing.assert_allclose(road.distance, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(road.samples, [[1e-3, 2e-3, 3.5e-3], [-2e-3, -1.5e-3, 0.0]])
    np.testing.assert_allclose(road.elevation([0.25])[:, 0], [1.5e-3, -1.75e-3])
    ws = _write(tmp_path / "ws.txt", "d l r\n0 1 2\n1 2 3\n")
    assert MeasuredRoad.from_csv(ws, delimiter=None).samples.shape == (2, 2)


@pytest.mark.parametrize(
    ("bad_row", "match"),
    [
        ("0.3,abc,1.0", "not a number"),
        ("0.3,1.0", "expected 3 columns"),
        ("0.3,1.0,2.0,4.0", "expected 3 columns"),
        ("0.2,1.0,2.0", "does not increase"),
        ("0.1,1.0,2.0", "does not increase"),
        ("0.3,nan,2.0", "non-finite"),
        ("0.3,,2.0", "not a number"),
    ],
    ids=[
        "non-numeric",
        "two-columns",
        "four-columns",
        "equal-distance",
        "decreasing",
        "nan",
        "empty-field",
    ],
)
def test_csv_bad_rows_name_file_and_line(tmp_path: Path, bad_row: str, match: str) -> None:
    path = _write(
        tmp_path / "bad.csv",
        f"# header comment\ndistance_m,left_mm,right_mm\n0.0,1,2\n0.1,1,2\n0.2,1,2\n{bad_row}\n"
        "0.4,1,2\n",
    )
    with pytest.raises(RoadError, match=match) as info:
        MeasuredRoad.from_csv(path)
    assert "bad.csv, line 6" in str(info.value)


def test_csv_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(RoadError, match="cannot read road profile"):
        MeasuredRoad.from_csv(tmp_path / "missing.csv")
    with pytest.raises(RoadError, match="at least 2 samples"):
        MeasuredRoad.from_csv(_write(tmp_path / "one.csv", "distance,l,r\n0,1,2\n"))
    with pytest.raises(RoadError, match="line 1: header has 2 columns"):
        MeasuredRoad.from_csv(_write(tmp_path / "hdr.csv", "distance,left\n0,1,2\n1,1,2\n"))
    with pytest.raises(RoadError, match="line 3: not a number"):
        MeasuredRoad.from_csv(_write(tmp_path / "hdr2.csv", "d,l,r\n0,1,2\nx,y,z\n"))


@settings(max_examples=40, deadline=None)
@given(
    steps=st.lists(st.floats(0.001, 10.0), min_size=2, max_size=50),
    values=st.data(),
)
def test_csv_round_trip_property(steps: list[float], values: st.DataObject) -> None:
    d = np.round(np.cumsum(steps), 3)
    d = d[np.concatenate([[True], np.diff(d) > 0])]
    if d.size < 2:
        return
    mm = st.floats(-500.0, 500.0, allow_nan=False)
    left = np.array(values.draw(st.lists(mm, min_size=d.size, max_size=d.size)))
    right = np.array(values.draw(st.lists(mm, min_size=d.size, max_size=d.size)))
    road = MeasuredRoad(d, left * 1e-3, right * 1e-3)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.csv"
        road.to_csv(path, mm_decimals=3)
        back = MeasuredRoad.from_csv(path)
    np.testing.assert_allclose(back.distance, d, atol=1e-9)
    np.testing.assert_allclose(back.samples, road.samples, atol=0.5e-6 + 1e-12)


# ------------------------------------------------------- the stand-in data file


def test_standin_file_is_what_its_header_says() -> None:
    head = DATA.read_text(encoding="utf-8")[:2000]
    assert "SYNTHETIC" in head and "NOT measured data" in head
    assert f"seed={MEASURED_STANDIN_SEED}" in head
    assert DATA.stat().st_size < 2_000_000
    road = MeasuredRoad.from_csv(DATA)
    assert road.x_start == 0.0 and road.length_m >= 2_000.0
    assert np.diff(road.distance).max() <= 0.1 + 1e-9
    # the header's claim that the profile wraps without a jump
    np.testing.assert_allclose(road.samples[:, -1], road.samples[:, 0], atol=0.051e-3)
    # Regenerating with the documented function reproduces the file (0.1 mm rounding).
    regenerated = measured_standin_road(MEASURED_STANDIN_SEED)
    np.testing.assert_allclose(regenerated.distance, road.distance, atol=1e-9)
    np.testing.assert_allclose(regenerated.samples, road.samples, atol=0.051e-3)


def test_standin_features() -> None:
    """The file minus its ISO part is exactly the documented rut, bridge and patch."""
    road = MeasuredRoad.from_csv(DATA)
    iso = IsoRoad("B", 2500.0, MEASURED_STANDIN_SEED, gd_n0=128e-6, dx=0.1, coherence_nc=0.05)
    x = road.distance
    feat = road.samples - iso.elevation(x)
    tol = 0.051e-3

    def at(x0: float) -> np.ndarray:
        return feat[:, round(x0 / 0.1)]

    np.testing.assert_allclose(at(100.0), [0.0, 0.0], atol=tol)
    np.testing.assert_allclose(at(600.0), [0.0, -0.008], atol=tol)  # rut, right track
    np.testing.assert_allclose(at(1000.0), [0.0, 0.0], atol=tol)
    np.testing.assert_allclose(at(1192.5), [-0.015, -0.015], atol=tol)  # settlement dip
    np.testing.assert_allclose(at(1200.1), [-0.010, -0.010], atol=tol)  # joint gap
    np.testing.assert_allclose(at(1218.0), [0.005, 0.005], atol=tol)  # deck
    np.testing.assert_allclose(at(1652.0), [0.0, 0.006], atol=tol)  # patch, right track
    np.testing.assert_allclose(at(2000.0), [0.0, 0.0], atol=tol)
