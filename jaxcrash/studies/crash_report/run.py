"""`jaxcrash report`: one scenario's crash report. This module solves the crash (its peaks
and crash metrics in one solve, and its time histories); `jaxcrash.studies.crash_report.report`
writes the Markdown, JSON and PNG plots from those results."""

from __future__ import annotations

from pathlib import Path

from jaxcrash._engine.api import peaks_and_crash_metrics, simulate
from jaxcrash._output import check_out_folder
from jaxcrash._units import KMH
from jaxcrash.studies.crash_report.report import write_report

HISTORY_POINTS = 1501  # samples of the plotted time histories over [0, t_end]


def crash_report(
    model, speed_kmh: float, voltage: float, out, t_end: float = 0.3, preenergised: bool = False
) -> list[Path]:
    """Write `report.md`, `report.json`, `kinematics.png`, `forces.png` and `energy.png`
    for one crash (`model` at `speed_kmh` [km/h] and `voltage` [V], simulated over `t_end`
    [s]) into `out` (each atomically, report.md last); returns the paths. `OutputError`
    before any work where `out` is not a usable folder; the folder is created only once the
    crash is simulated (a rejected input leaves none)."""
    out = check_out_folder(out)
    speed = speed_kmh * KMH
    options = {"t_end": t_end, "preenergised": preenergised}
    p, metrics = peaks_and_crash_metrics(model, speed, voltage, **options)
    trajectory = simulate(model, speed, voltage, n_points=HISTORY_POINTS, **options)
    scenario = {
        "model": model.name,
        "speed_kmh": speed_kmh,
        "voltage": voltage if model.name == "proposed" else None,
        "t_end_s": t_end,
        "preenergised": preenergised,
    }
    return write_report(out, scenario, p, metrics, trajectory)
