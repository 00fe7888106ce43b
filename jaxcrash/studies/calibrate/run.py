"""`jaxcrash calibrate`: fit chosen model parameters to measured peak values and time
histories, and write the results.

The run is three steps: the config is read and checked (`jaxcrash.studies.calibrate.config`,
before any solve or output), the parameters fitted (`jaxcrash.studies.calibrate.fit`), and the
outputs written from the fit's result (`jaxcrash.studies.calibrate.report`: `fit.json`,
`fit.md`, `loss.png` and `history_<i>.png` per history target).
"""

from __future__ import annotations

from pathlib import Path

from jaxcrash._output import check_out_folder
from jaxcrash.studies.calibrate.config import CalibrationConfig
from jaxcrash.studies.calibrate.fit import CalibrationResult, fit
from jaxcrash.studies.calibrate.report import write_outputs


def calibrate(config_path, out, progress=None) -> tuple[CalibrationResult, list[Path]]:
    """Load, fit and write: what `jaxcrash calibrate --config FILE --out DIR` does; returns
    the result and the files written. `OutputError` before any work where `out` is not a
    usable folder, `ConfigError` for an invalid config, `jaxcrash.SimulationError` where the
    fit fails; `progress(message)` is told what happens."""
    check_out_folder(out)
    config = CalibrationConfig.from_file(config_path)
    result = fit(config, progress=progress)
    return result, write_outputs(result, out)
