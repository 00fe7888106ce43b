"""`jaxcrash gsa`: Sobol' indices beside gradient-based DGSM bounds for the inputs of a TOML
config (`jaxcrash.studies.gsa`; schema: docs/gsa.md)."""

from __future__ import annotations

import sys

from jaxcrash._commands.arguments import add_config_arguments

HELP = "global sensitivity: Sobol' indices (SALib) beside AD-gradient DGSM bounds"
DESCRIPTION = (
    "Sample SALib's Saltelli design over the inputs the TOML config gives "
    "distributions (the montecarlo schema plus metrics = [...]; samples = the base "
    "sample N, a power of 2), run it through the batch engine, and compute Sobol' "
    "first-order and total indices with confidence intervals, and derivative-based "
    "global sensitivity measures (DGSM) from batched exact gradients with their "
    "Poincare upper bounds on the total indices. Writes indices.csv, indices.md, "
    "gsa.json, design.parquet, gradients.parquet and gsa_<metric>.png into DIR."
)


def add_arguments(parser) -> None:
    """--config FILE.toml and --out DIR."""
    add_config_arguments(parser, "the study's config")


def handle(args) -> int:
    """Read the config, run the study (progress on stderr), print the summary line; exit 0."""
    from jaxcrash.studies.gsa import GSAConfig, run_gsa, summary_line

    config = GSAConfig.from_file(args.config)
    summary = run_gsa(config, args.out, stream=sys.stderr)
    print(summary_line(summary, args.out))
    return 0
