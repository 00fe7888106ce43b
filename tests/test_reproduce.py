"""`jaxcrash reproduce` and `jaxcrash report`: every file is written, the tables are the
peak metrics of direct `jaxcrash.peaks` calls, and every deviation above 1 % is explained."""

from __future__ import annotations

import csv
import json

import jax
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES
from jaxcrash.cli import main
from jaxcrash.studies.reproduce import paper, tables

KMH = 1.0 / 3.6


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--out", str(out)]) == 0
    return out


def read_table(folder, number):
    with open(folder / "tables" / f"table{number}.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == tables.COLUMNS
        return list(reader)


def test_every_file_is_written(reproduced):
    for n in range(4, 9):
        assert (reproduced / "tables" / f"table{n}.csv").stat().st_size > 0
        assert (reproduced / "tables" / f"table{n}.md").read_text().startswith(f"# Table {n}")
    for n in range(11, 20):
        png = (reproduced / "figures" / f"fig{n}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert (reproduced / "report.md").stat().st_size > 5_000


def _find(rows, quantity, model, speed, voltage=""):
    matches = [
        r
        for r in rows
        if r["quantity"] == quantity
        and r["model"] == model
        and float(r["speed_kmh"]) == speed
        and (
            r["voltage"] == voltage == ""
            or (voltage != "" and r["voltage"] != "" and float(r["voltage"]) == voltage)
        )
    ]
    assert len(matches) == 1, (quantity, model, speed, voltage, matches)
    return matches[0]


PER_MASS = {
    "displacement": "displacement_m",
    "displacement_time": "displacement_time_s",
    "deceleration": "deceleration_ms2",
    "deceleration_time": "deceleration_time_s",
}


def _direct(quantity, p):
    """The peak metric a table row names, from a direct `jaxcrash.peaks` result."""
    name, _, mass = quantity.rpartition("_M")
    if mass.isdigit():
        return getattr(p, PER_MASS[name])[int(mass) - 1]
    if quantity.endswith("_time"):
        return p.force_time_s[quantity.removeprefix("force_").removesuffix("_time")]
    if quantity.startswith("force_"):
        return p.force_N[quantity.removeprefix("force_")]
    return {"mr_energy_paper": p.mr_energy_paper_J, "mr_work": p.mr_work_J}[quantity]


def test_every_table_value_equals_direct_peaks_calls(reproduced):
    """Every value of Tables 4-8 (reductions: from the two values they compare) equals the
    peak metric of a direct `jaxcrash.peaks` call on the same batch of scenarios."""
    speeds = np.asarray(paper.SPEEDS_KMH) * KMH
    grid_s, grid_v = (a.ravel() for a in np.meshgrid(speeds, paper.VOLTAGES, indexing="ij"))
    base = jc.peaks(jc.BaseModel(), speeds)
    proposed = jc.peaks(jc.ProposedModel(), grid_s, grid_v)
    checked = 0
    for number in range(4, 9):
        for row in read_table(reproduced, number):
            if row["model"] == "proposed_vs_base":
                continue
            i = paper.SPEEDS_KMH.index(float(row["speed_kmh"]))
            if row["model"] == "base":
                lane, batch = i, base
            else:
                lane = i * len(paper.VOLTAGES) + paper.VOLTAGES.index(float(row["voltage"]))
                batch = proposed
            one = jax.tree.map(lambda leaf, lane=lane: np.asarray(leaf)[lane], batch)
            want = float(_direct(row["quantity"], one))
            assert float(row["value"]) == pytest.approx(want, rel=1e-9, abs=1e-12), row
            checked += 1
    assert checked == 24 + 32 + 16 + 48 + 48


def test_reductions_and_paper_columns(reproduced):
    rows = read_table(reproduced, 5)
    b = _find(rows, "deceleration_M4", "base", 85.0)
    p = _find(rows, "deceleration_M4", "proposed", 85.0, 2.5)
    r = _find(rows, "deceleration_M4_reduction", "proposed_vs_base", 85.0, 2.5)
    expected = 100 * (float(b["value"]) - float(p["value"])) / float(b["value"])
    assert float(r["value"]) == pytest.approx(expected, rel=1e-9)
    assert float(r["paper_value"]) == 30.53
    assert float(r["deviation_pct"]) == pytest.approx(100 * (expected - 30.53) / 30.53, rel=1e-7)
    table4 = read_table(reproduced, 4)
    assert len(table4) == 3 * 2 * 4 and all(r["paper_value"] != "" for r in table4)
    assert _find(table4, "displacement_M2", "base", 35.0)["paper_value"] == "0.594"
    table7 = read_table(reproduced, 7)
    assert len(table7) == 2 * len(paper.SPEEDS_KMH) * len(paper.VOLTAGES)
    assert _find(table7, "force_mr", "proposed", 45.0, 1.0)["paper_value"] == ""


def test_table6_bumper_force_is_the_published_value(reproduced):
    """F1 peaks at impact at c V0 / 2: the printed Table 6 to its last digit."""
    rows = read_table(reproduced, 6)
    for speed, kn in zip(paper.SPEEDS_KMH, paper.TABLE6_N["bumper"]):
        row = _find(rows, "force_bumper", "proposed", speed, 2.5)
        assert round(float(row["value"]) / 1e3, 2) == pytest.approx(kn / 1e3, abs=1e-9)
        assert abs(float(row["deviation_pct"])) < 0.005


def test_report_explains_every_deviation(reproduced):
    report = (reproduced / "report.md").read_text()
    for statement in paper.STATEMENTS:
        assert statement.text in report
    assert "not explained" not in report and "no explanation found" not in report
    for heading in (
        "## Where the energy goes",
        "## What reduces the occupant's peak deceleration",
        "## Crash-engineering metrics",
        "## Known inconsistencies of the paper",
    ):
        assert heading in report
    assert "is the element that reduces the occupant's peak deceleration" in report


def test_energy_breakdown_closes(reproduced):
    """Every row of the breakdown sums to the initial kinetic energy (the balance closes)."""
    report = (reproduced / "report.md").read_text()
    sums = [line for line in report.splitlines() if line.startswith("| sum |")]
    assert len(sums) == 2
    for line in sums:
        values = [float(c) for c in line.strip("|").split("|")[2:] if c.strip()]
        np.testing.assert_allclose(values, 100.0, atol=1e-3)


def test_crash_report_command(tmp_path, capsys):
    out = tmp_path / "one"
    assert (
        main(
            [
                "report",
                "--model",
                "proposed",
                "--speed-kmh",
                "56",
                "--voltage",
                "2.5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    for name in ("report.md", "report.json", "kinematics.png", "forces.png", "energy.png"):
        assert (out / name).stat().st_size > 0
    doc = json.loads((out / "report.json").read_text())
    assert set(doc["crash_metrics"]) == set(CRASH_METRIC_NAMES)
    # The report's peaks and metrics come from one solve (`peaks_and_crash_metrics`), whose
    # steps land on the metrics' grid: exactly that solve's, and `peaks`' to its accuracy.
    direct, metrics = jc.peaks_and_crash_metrics(jc.ProposedModel(), 56 * KMH, 2.5)
    assert doc["peaks"]["deceleration_ms2"][3] == pytest.approx(
        float(direct.deceleration_ms2[3]), rel=1e-12
    )
    assert doc["crash_metrics"]["asi"] == pytest.approx(float(metrics.asi), rel=1e-12)
    alone = jc.peaks(jc.ProposedModel(), 56 * KMH, 2.5)
    assert doc["peaks"]["deceleration_ms2"][3] == pytest.approx(
        float(alone.deceleration_ms2[3]), rel=1e-4
    )
    total = sum(doc["energy_J_at_t_end"].values())
    assert total == pytest.approx(doc["initial_kinetic_energy_J"], rel=1e-4)
    assert main(["report", "--speed-kmh", "fast", "--out", str(out)]) == 2
    assert "--speed-kmh 'fast' is not a number" in capsys.readouterr().err
