"""Calibration: fit model parameters to peak values and time histories by gradient descent
(schema and outputs: docs/calibrate.md). `calibrate` is the whole run; `fit` and
`write_outputs` are its fitting and writing steps, for scripts that fit many configs."""

from jaxcrash.studies.calibrate.config import CalibrationConfig as CalibrationConfig
from jaxcrash.studies.calibrate.fit import CalibrationResult as CalibrationResult
from jaxcrash.studies.calibrate.fit import fit as fit
from jaxcrash.studies.calibrate.report import summary_line as summary_line
from jaxcrash.studies.calibrate.report import write_outputs as write_outputs
from jaxcrash.studies.calibrate.run import calibrate as calibrate
