"""docs/generate.py (results.md from the JSON outputs of eval and bench) and the links
of the README and docs/.

The fixtures in tests/data/ are real outputs: ``rollover eval --scenarios
ramp-turn,lane-change --estimators smo,naive --quick --json`` and ``rollover bench
--json`` (the run behind docs/results.md), saved unchanged."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

TOP = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"


def _generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("docs_generate", TOP / "docs" / "generate.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


gen = _generator()


def _json(name: str) -> dict[str, Any]:
    out: dict[str, Any] = json.loads((DATA / name).read_text(encoding="utf-8"))
    return out


def _table(page: str, heading: str) -> list[list[str]]:
    """The rows (header first) of the first Markdown table after ``heading``."""
    after = page.split(heading, 1)[1]
    rows = []
    for line in after.split("\n")[1:]:
        if line.startswith("|"):
            if not line.startswith("|---"):
                cells = re.split(r"(?<!\\)\|", line.strip()[1:-1])
                rows.append([c.strip().replace("\\|", "|") for c in cells])
        elif rows:
            break
    return rows


@pytest.fixture(scope="module")
def envelopes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The fixtures wrapped by the generator's own command line, and the page it wrote."""
    data = tmp_path_factory.mktemp("data")
    page = data / "results.md"
    args = "--scenarios ramp-turn,lane-change --estimators smo,naive --quick"
    gen.main(
        [
            "--data",
            str(data),
            "--out",
            str(page),
            "add",
            "eval",
            str(DATA / "eval_small.json"),
            "--args",
            args,
            "--date",
            "2026-12-22 12:00 UTC",
        ]
    )
    gen.main(
        [
            "--data",
            str(data),
            "--out",
            str(page),
            "add",
            "bench",
            str(DATA / "bench.json"),
            "--elapsed-s",
            "120",
        ]
    )
    return data, page


def test_envelopes_say_how_where_and_when(envelopes: tuple[Path, Path]) -> None:
    data, _ = envelopes
    ev = json.loads((data / "eval.json").read_text())
    assert ev["command"] == (
        "rollover eval --json --scenarios ramp-turn,lane-change --estimators smo,naive --quick"
    )
    assert ev["date"] == "2026-12-22 12:00 UTC"
    assert "cores, Python" in ev["machine"]
    assert ev["output"] == _json("eval_small.json")
    bench = json.loads((data / "bench.json").read_text())
    assert bench["machine"] == _json("bench.json")["machine"]
    assert bench["elapsed_s"] == 120


def test_accuracy_tables_carry_every_run(envelopes: tuple[Path, Path]) -> None:
    _, page = envelopes
    text = page.read_text()
    out = _json("eval_small.json")
    cell = {(r["name"], r["estimator"]): r for r in out["scenarios"]}
    fn = _table(text, "### Worst-wheel Fn NRMSE")
    assert fn[0] == ["scenario", "SMO", "naive"]
    assert {row[0] for row in fn[1:]} == {"ramp-turn", "lane-change"}
    for name, smo, naive in fn[1:]:
        assert smo == f"{100 * cell[name, 'smo']['fn_nrmse_max']:.2f} %"
        assert naive == f"{100 * cell[name, 'naive']['fn_nrmse_max']:.2f} %"
    ltr = _table(text, "### Vehicle LTR RMSE, convergence, false alarms")
    for row in ltr[1:]:
        assert row[1] == f"{cell[row[0], 'smo']['ltr_rmse']:.4f}"
        falses = sum(cell[row[0], e]["false_alarms"] for e in ("smo", "naive"))
        assert row[-1] == str(falses)
    # only the ramp turn rolls: one row of lead times, with the oracle's
    leads = _table(text, "### Lead times [s]")
    assert [row[0] for row in leads[1:]] == ["ramp-turn"]
    r = cell["ramp-turn", "smo"]
    assert leads[1][1] == f"{r['lead_time_s']:.2f}"
    assert leads[1][3] == f"{r['lead_time_oracle_s']:.2f} / {r['lead_time_oracle_band_s']:.2f}"
    summary = _table(text, "### Summary per estimator")
    worst = next(row for row in summary if row[0] == "worst Fn NRMSE")
    assert worst[1] == f"{100 * out['summary']['smo']['fn_nrmse_max']:.2f} %"


def test_mismatch_table_has_a_row_per_case(envelopes: tuple[Path, Path]) -> None:
    _, page = envelopes
    rows = _json("eval_small.json")["robustness"]
    assert rows, "the fixture was run with the mismatch table"
    table = _table(page.read_text(), "### Parameter mismatch")
    cases = {(r["case"], r["estimator"]) for r in rows}
    assert len(table) - 1 == len(cases)
    first = rows[0]
    line = next(t for t in table[1:] if t[0] == first["case"] and t[1] == "SMO")
    assert f"{100 * first['fn_nrmse_max']:.1f} %" in line[2]


def test_bench_table_lists_every_figure(envelopes: tuple[Path, Path]) -> None:
    _, page = envelopes
    out = _json("bench.json")
    text = page.read_text()
    assert out["machine"] in text
    rows = {row[0].strip("`"): row[1] for row in _table(text, "## Performance")[1:]}
    assert set(rows) == set(out) - {"machine"}
    for key, v in rows.items():
        assert v == gen.value(out[key])


def test_a_wrong_output_is_refused() -> None:
    with pytest.raises(ValueError, match="rollover eval"):
        gen.envelope("eval", [], _json("bench.json"), date="d", elapsed_s=None)
    with pytest.raises(ValueError, match="rollover bench"):
        gen.envelope("bench", [], _json("eval_small.json"), date="d", elapsed_s=None)


def test_results_md_is_what_the_saved_outputs_give() -> None:
    """docs/results.md is generated: editing it by hand, or changing docs/data/ without
    rendering, fails here (`python docs/generate.py render` mends it)."""
    page = (TOP / "docs" / "results.md").read_text(encoding="utf-8")
    assert page == gen.render(gen.load("eval"), gen.load("bench"))
    assert "## Accuracy" in page and "## Performance" in page


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def test_links_of_the_readme_and_docs_resolve() -> None:
    pages = [TOP / "README.md", *sorted((TOP / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                broken.append(f"{page.name}: {target}")
            elif anchor and dest.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", dest.read_text(encoding="utf-8"), re.M)
                if anchor not in {_slug(h) for h in headings}:
                    broken.append(f"{page.name}: {target}")
    assert not broken, broken


def test_readme_is_short() -> None:
    assert len((TOP / "README.md").read_text(encoding="utf-8").splitlines()) <= 250


def test_load_rows_and_warnings_get_their_own_tables() -> None:
    """An output with the load rows (off = plant) and the per-level warning figures:
    the load rows leave the mismatch table for their own, with the plant's gross mass,
    CoG height and invalid share; the warnings table shows each level's lead against
    the band oracle and the nuisances; an invalid run's NaN NRMSE shows as –."""
    base = {"fn_nrmse_max": 0.05, "ltr_rmse": 0.02, "ltr_band_axle_rmse_high_max": None}
    robust = [
        {
            **base,
            "case": "Ms +20%",
            "off": "estimator",
            "name": "lane-change",
            "estimator": "smo",
            "invalid_fraction": 0.0,
        },
        {
            **base,
            "case": "load empty",
            "off": "plant",
            "name": "lane-change",
            "estimator": "smo",
            "plant_gross_kg": 15000.0,
            "plant_h_cg_m": 1.2,
            "invalid_fraction": 0.771,
            "fn_nrmse_max": float("nan"),
        },
    ]
    row = {
        "name": "ramp-turn",
        "estimator": "smo",
        "lead_vs_band_oracle_s": {"caution": 0.07, "warning": -0.36, "critical": None},
        "nuisance_per_h": 0.0,
        "nuisance_entries": 0,
        "caution_nuisance_per_h": 80.0,
        "caution_nuisance_entries": 1,
        "time_in_level_s": {"caution": 5.3, "warning": 4.4, "critical": 6.4},
    }
    names, ests, cell = gen._by_scenario([row])
    page = "\n".join(
        gen._warnings_table(names, ests, cell)
        + gen._robustness_table([r for r in robust if r["off"] == "estimator"])
        + gen._load_table([r for r in robust if r["off"] == "plant"])
    )
    warn = _table(page, "### Warnings as a user judges them")
    assert warn[1][2] == "0.07 / -0.36 / –" and warn[1][4] == "80.0 (1)"
    mismatch = _table(page, "### Parameter mismatch")
    assert [r[0] for r in mismatch[1:]] == ["Ms +20%"] and mismatch[0][-1] == "worst invalid share"
    load = _table(page, "### Load cases")
    assert load[1][:4] == ["load empty", "15.0 t, 1.20 m", "SMO", "–"]
    assert load[1][-1] == "77.1 %"
