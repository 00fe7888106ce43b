"""`jaxcrash optimize`: the absorber and MR voltage design of a TOML config, optimised over its
crash speeds under its limits (`jaxcrash.studies.optimize`; schema: docs/optimize.md)."""

from __future__ import annotations

import sys

from jaxcrash._commands.arguments import add_config_arguments

HELP = "optimise the absorber (k2, k3, c3) and the MR voltage or its control law"
DESCRIPTION = (
    "Choose absorber parameters and the MR voltage (fixed, one per crash speed, a "
    "time schedule or a state-feedback law, bounded to the MR range) to minimise the "
    "occupant's mean peak deceleration or 3 ms clip over the config's crash speeds, "
    "with limits on crush and strokes (augmented Lagrangian, optax). Writes "
    "design.json, design.md, convergence.png, per_speed.png (and voltage.png) into "
    "DIR. Schema in docs/optimize.md."
)


def add_arguments(parser) -> None:
    """--config FILE.toml and --out DIR."""
    add_config_arguments(parser, "the design config")


def handle(args) -> int:
    """Read the config, optimise (progress on stderr), print the outcome line; exit code 0."""
    from jaxcrash.studies.optimize import OptimizeConfig, optimize

    config = OptimizeConfig.from_file(args.config)
    summary = optimize(
        config, args.out, progress=lambda m: print(f"jaxcrash optimize: {m}", file=sys.stderr)
    )
    print(
        f"jaxcrash optimize: objective {summary['objective_ratio']:.4f} of the paper's design "
        f"({summary['improvement_pct']:.2f} % better), constraints "
        f"{'met' if summary['feasible'] else 'NOT met'}; results in {args.out} "
        "(design.json, design.md, plots)"
    )
    return 0
