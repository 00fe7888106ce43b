"""`jaxcrash calibrate`: fit model parameters to the targets of a TOML config
(`jaxcrash.studies.calibrate`; schema: docs/calibrate.md)."""

from __future__ import annotations

import sys

from jaxcrash._commands.arguments import add_config_arguments

HELP = "fit model parameters to peak values and time histories (TOML config)"
DESCRIPTION = (
    "Fit the parameters the TOML config names (bounded, in log space by default) to "
    "peak targets and/or time-history CSVs with optax L-BFGS; write fit.json and "
    "fit.md (fitted values with Gauss-Newton standard errors and correlations, "
    "targets against the model, loss history, cost of a gradient), loss.png and "
    "history_<i>.png into DIR. Schema in docs/calibrate.md."
)


def add_arguments(parser) -> None:
    """--config FILE.toml and --out DIR."""
    add_config_arguments(parser, "the calibration config")


def handle(args) -> int:
    """Fit (progress on stderr), write into --out, print the summary line; exit code 0."""
    from jaxcrash.studies.calibrate import calibrate, summary_line

    result, _ = calibrate(
        args.config, args.out, progress=lambda m: print(f"jaxcrash calibrate: {m}", file=sys.stderr)
    )
    print(summary_line(result, args.out))
    return 0
