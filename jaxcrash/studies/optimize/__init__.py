"""Design optimisation of the absorber (k2, k3, c3) and of the MR voltage or its control law,
under constraints (schema and outputs: docs/optimize.md). `OptimizeConfig` is the checked
config; `optimize` runs it and writes its outputs."""

from jaxcrash.studies.optimize.config import OptimizeConfig as OptimizeConfig
from jaxcrash.studies.optimize.run import optimize as optimize
