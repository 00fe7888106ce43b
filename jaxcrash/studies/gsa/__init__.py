"""Global sensitivity: Sobol' indices (SALib) beside gradient-based DGSM bounds, from a TOML
config (`GSAConfig`, `run_gsa`, `summary_line`; schema and outputs: docs/gsa.md)."""

from jaxcrash.studies.gsa.config import GSAConfig as GSAConfig
from jaxcrash.studies.gsa.report import summary_line as summary_line
from jaxcrash.studies.gsa.run import run_gsa as run_gsa
