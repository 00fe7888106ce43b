"""The paper's Tables 4-8 rebuilt from peak metrics, as tidy rows beside the published values.

Every row has the columns `COLUMNS`: `quantity` (e.g. `displacement_M1`, `force_mr`),
`model` (`base`, `proposed`, or `proposed_vs_base` for a reduction), `speed_kmh`, `voltage`
[V] (empty for the base model, which has no MR absorber), `value` and its `unit` (SI),
`paper_value` (empty where the paper gives none) and `deviation_pct` = 100 (value -
paper_value) / paper_value. Reductions are `(base - proposed) / base` in percent (an increase
is negative). The proposed model is taken at 2.5 V where the paper's table has one voltage.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from jaxcrash._output import atomic_write_csv, markdown_table
from jaxcrash.studies.reproduce import paper

COLUMNS = (
    "quantity",
    "model",
    "speed_kmh",
    "voltage",
    "value",
    "unit",
    "paper_value",
    "deviation_pct",
)
TABLE_VOLTAGE = 2.5  # the voltage of the paper's single-voltage tables (4, 5, 6)
TABLE_TITLES = {
    4: "Peak displacement of M1-M3, base and proposed (2.5 V)",
    5: "Occupant cabin (M4): peak displacement and deceleration, their times, and reductions",
    6: "Peak stage forces of one absorber system at 2.5 V",
    7: "Peak MR force and its time, voltages x speeds",
    8: "MR energy: the paper's definition and the work done on one absorber",
}


class PaperGrid:
    """Peak metrics of the paper's scenarios: `base` (len(SPEEDS_KMH),) and `proposed`
    (len(SPEEDS_KMH) * len(VOLTAGES),), speed-major (lane = i_speed * n_voltages + i_voltage),
    as `Peaks` with a batch axis."""

    def __init__(self, base, proposed, speeds_kmh=paper.SPEEDS_KMH, voltages=paper.VOLTAGES):
        self.base, self.proposed = base, proposed
        self.speeds_kmh, self.voltages = tuple(speeds_kmh), tuple(voltages)

    def lane(self, i_speed: int, voltage: float) -> int:
        """The lane of `proposed` at the i-th speed and `voltage` (one of `voltages`)."""
        return i_speed * len(self.voltages) + self.voltages.index(voltage)


def _row(quantity, model, speed, voltage, value, unit, paper_value=None) -> dict:
    value = float(value)
    deviation = None
    if paper_value is not None:
        deviation = 100.0 * (value - paper_value) / paper_value
    return {
        "quantity": quantity,
        "model": model,
        "speed_kmh": float(speed),
        "voltage": "" if voltage is None else float(voltage),
        "value": value,
        "unit": unit,
        "paper_value": "" if paper_value is None else float(paper_value),
        "deviation_pct": "" if deviation is None else deviation,
    }


def table4(grid: PaperGrid) -> list[dict]:
    """Peak displacements of M1-M3, base and proposed model, at every speed."""
    rows = []
    for mass in range(3):
        label = f"M{mass + 1}"
        for model in ("base", "proposed"):
            published = paper.TABLE4_M[(label, model)]
            for i, speed in enumerate(grid.speeds_kmh):
                p, voltage = peaks_at(grid, model, i)
                value = p.displacement_m[mass]
                rows.append(
                    _row(
                        f"displacement_{label}",
                        model,
                        speed,
                        voltage,
                        value,
                        "m",
                        _published(published, grid, i),
                    )
                )
    return rows


def _published(values, grid, i_speed):
    """The paper's value at the grid's i-th speed, where the paper gives that speed."""
    speed = grid.speeds_kmh[i_speed]
    if speed in paper.SPEEDS_KMH:
        return values[paper.SPEEDS_KMH.index(speed)]
    return None


def peaks_at(grid: PaperGrid, model: str, i_speed: int):
    """(the `Peaks` of one scenario, its voltage [V] or None) of the single-voltage tables:
    `model` "base" or "proposed" (at `TABLE_VOLTAGE`) at the grid's i-th speed."""
    if model == "base":
        return _index(grid.base, i_speed), None
    return _index(grid.proposed, grid.lane(i_speed, TABLE_VOLTAGE)), TABLE_VOLTAGE


def _index(peaks, lane):
    return jax.tree.map(lambda leaf: np.asarray(leaf)[lane], peaks)


def _statement(key):
    return next(s for s in paper.STATEMENTS if s.key == key)


def _range_value(key, grid, i_speed):
    """A stated low-high range read as the values at the lowest and highest speed."""
    low, high = _statement(key).values
    if grid.speeds_kmh[i_speed] == paper.SPEEDS_KMH[0]:
        return low
    if grid.speeds_kmh[i_speed] == paper.SPEEDS_KMH[-1]:
        return high
    return None


def table5(grid: PaperGrid) -> list[dict]:
    """M4's peaks and times for both models, then the reductions."""
    times = _statement("m4_peak_intrusion_time").values  # (base, proposed), every speed
    quantities = (
        ("displacement_M4", "m", lambda p: p.displacement_m[3]),
        ("displacement_time_M4", "s", lambda p: p.displacement_time_s[3]),
        ("deceleration_M4", "m/s^2", lambda p: p.deceleration_ms2[3]),
        ("deceleration_time_M4", "s", lambda p: p.deceleration_time_s[3]),
    )
    reduction_paper = {
        "displacement_M4": None,
        "displacement_time_M4": _statement("m4_peak_intrusion_time_increase").values[0],
        "deceleration_M4": _statement("m4_deceleration_reduction").values[0],
        "deceleration_time_M4": _statement("m4_peak_deceleration_time_reduction").values[0],
    }
    rows = []
    for name, unit, get in quantities:
        for k, model in enumerate(("base", "proposed")):
            for i, speed in enumerate(grid.speeds_kmh):
                p, voltage = peaks_at(grid, model, i)
                published = None
                if name == "displacement_time_M4":
                    published = times[k]
                elif name == "displacement_M4" and model == "proposed":
                    published = _range_value("piston_displacement_range", grid, i)
                rows.append(_row(name, model, speed, voltage, get(p), unit, published))
    for name, _, get in quantities:
        for i, speed in enumerate(grid.speeds_kmh):
            base = float(get(peaks_at(grid, "base", i)[0]))
            proposed = float(get(peaks_at(grid, "proposed", i)[0]))
            reduction = 100.0 * (base - proposed) / base
            rows.append(
                _row(
                    f"{name}_reduction",
                    "proposed_vs_base",
                    speed,
                    TABLE_VOLTAGE,
                    reduction,
                    "%",
                    reduction_paper[name],
                )
            )
    return rows


def table6(grid: PaperGrid) -> list[dict]:
    """Peak force of every stage of one absorber system at every speed."""
    rows = []
    for stage, published in paper.TABLE6_N.items():
        for i, speed in enumerate(grid.speeds_kmh):
            p, voltage = peaks_at(grid, "proposed", i)
            rows.append(
                _row(
                    f"force_{stage}",
                    "proposed",
                    speed,
                    voltage,
                    p.force_N[stage],
                    "N",
                    _published(published, grid, i),
                )
            )
    return rows


def _grid_statement(key_speeds, key_voltages, grid, i_speed, voltage):
    """Values the text gives for corners of the speed x voltage grid: the speed range at
    2.5 V (35 and 85 km/h) and the voltage range at 35 km/h (0 and 2.5 V)."""
    speed = grid.speeds_kmh[i_speed]
    if voltage == TABLE_VOLTAGE:
        found = _range_value(key_speeds, grid, i_speed)
        if found is not None:
            return found
    if speed == paper.SPEEDS_KMH[0] and voltage == 0.0:
        return _statement(key_voltages).values[0]
    return None


def _voltage_grid_rows(grid: PaperGrid, specs) -> list[dict]:
    """Rows over speeds x voltages of the proposed model; `specs`: (quantity, unit, metric of a
    lane's Peaks, (speed-range statement, voltage-range statement) or None)."""
    rows = []
    for i, speed in enumerate(grid.speeds_kmh):
        for voltage in grid.voltages:
            p = _index(grid.proposed, grid.lane(i, voltage))
            for quantity, unit, get, statements in specs:
                published = None
                if statements is not None:
                    published = _grid_statement(*statements, grid, i, voltage)
                rows.append(_row(quantity, "proposed", speed, voltage, get(p), unit, published))
    return rows


def table7(grid: PaperGrid) -> list[dict]:
    """Peak MR force and its time over speeds x voltages."""
    return _voltage_grid_rows(
        grid,
        (
            (
                "force_mr",
                "N",
                lambda p: p.force_N["mr"],
                ("mr_force_range_speeds", "mr_force_range_voltages"),
            ),
            ("force_mr_time", "s", lambda p: p.force_time_s["mr"], None),
        ),
    )


def table8(grid: PaperGrid) -> list[dict]:
    """MR energy (the paper's definition) and the net work on one absorber over speeds x
    voltages."""
    return _voltage_grid_rows(
        grid,
        (
            (
                "mr_energy_paper",
                "J",
                lambda p: p.mr_energy_paper_J,
                ("mr_energy_range_speeds", "mr_energy_range_voltages"),
            ),
            ("mr_work", "J", lambda p: p.mr_work_J, None),
        ),
    )


BUILDERS = {4: table4, 5: table5, 6: table6, 7: table7, 8: table8}


def write_csv(rows: list[dict], path: Path) -> None:
    """Write a table's rows as CSV (columns `COLUMNS`, floats to 10 significant digits, empty
    cells empty), atomically."""
    atomic_write_csv(path, COLUMNS, ([row[c] for c in COLUMNS] for row in rows))


def _pretty(value, digits=4) -> str:
    if value == "":
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def markdown(rows: list[dict], title: str) -> str:
    """A table's rows as a Markdown document under the heading `title` (floats to 5
    significant digits, deviations to 3)."""
    cells = [
        [_pretty(row[c], 3 if c == "deviation_pct" else 5) for c in COLUMNS] for row in rows
    ]
    numeric = [c for c in COLUMNS if c not in ("quantity", "model", "unit")]
    return "\n".join([f"# {title}", "", *markdown_table(COLUMNS, cells, numeric)]) + "\n"
