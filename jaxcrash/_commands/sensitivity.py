"""`jaxcrash sensitivity`: one metric's value, its gradient with respect to every parameter
and the elasticities, printed as a table or JSON, optionally drawn as a tornado plot
(`jaxcrash.studies.sensitivity`).

The study differentiates the default scenario's duration and initial coil state only
(t_end = 0.3 s, u(0) = 0): --t-end and --preenergised are refused with other values.
"""

from __future__ import annotations

from jaxcrash._commands.arguments import (
    PLOT_SUFFIXES,
    UsageError,
    add_scenario_arguments,
    check_output_file,
    scenario,
)
from jaxcrash._units import KMH

HELP = "gradient and elasticities of one metric with respect to every parameter"
DESCRIPTION = (
    "The metric's value, its exact AD gradient with respect to every parameter of every "
    "group (SI units) and the normalised elasticities d ln(metric) / d ln(parameter), "
    "largest first. Metric names as in samples.parquet of `jaxcrash montecarlo`, e.g. "
    "deceleration_ms2_M4, displacement_m_M4, force_N_mr, max_crush_m."
)


def add_arguments(parser) -> None:
    """The scenario arguments, then --metric, --json and --plot."""
    add_scenario_arguments(parser)
    parser.add_argument(
        "--metric", required=True, metavar="NAME", help="the metric to differentiate"
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help='print {"metric", "value", "gradient", "elasticity"} as JSON',
    )
    parser.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw a tornado plot of the elasticities (.png, .pdf or .svg)",
    )


def handle(args) -> int:
    """Check the arguments, differentiate, draw and print (an undefined value is `null` in
    JSON); exit code 0."""
    from jaxcrash.studies.sensitivity import plot_tornado, sensitivity

    if args.plot:
        check_output_file("--plot", args.plot, PLOT_SUFFIXES)
    model, speed_kmh, voltage, t_end = scenario(args)
    if t_end != 0.3 or args.preenergised:
        raise UsageError("sensitivity uses t_end = 0.3 s and u(0) = 0: drop --t-end/--preenergised")
    result = sensitivity(model, speed_kmh * KMH, voltage, args.metric)
    if args.plot:
        plot_tornado(result, args.plot)
    if args.json:
        from jaxcrash._output import strict_dumps

        print(strict_dumps(result, indent=2))  # an undefined value (NaN) is null
        return 0
    print(
        f"jaxcrash sensitivity: {args.metric} = {result['value']:.6g} ({model.name} model, "
        f"{speed_kmh:g} km/h" + (f", {voltage:g} V)" if model.name == "proposed" else ")")
    )
    print(f"{'parameter':<20}{'elasticity':>12}{'gradient':>16}")
    for name, e in result["elasticity"].items():
        print(f"{name:<20}{e:>12.4g}{result['gradient'][name]:>16.4g}")
    return 0
