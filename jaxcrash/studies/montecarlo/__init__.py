"""Monte Carlo over speeds, voltages and parameters from a TOML config: resumable, chunked to
Parquet, split over processes (schema and outputs: docs/montecarlo.md)."""

from jaxcrash.studies.montecarlo.config import MonteCarloConfig as MonteCarloConfig
from jaxcrash.studies.montecarlo.run import run as run
