"""`jaxcrash report`: one crash's report written into --out (`jaxcrash.studies.crash_report`)."""

from __future__ import annotations

from jaxcrash._commands.arguments import add_scenario_arguments, scenario

HELP = "write one crash's report (Markdown, JSON, PNG plots)"
DESCRIPTION = (
    "Write one crash's report into DIR: report.md and report.json (peaks, "
    "crash-engineering metrics, energy per element) and PNG plots of the kinematics, "
    "the stage forces and the energy breakdown over time."
)


def add_arguments(parser) -> None:
    """The scenario arguments and --out DIR."""
    add_scenario_arguments(parser)
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")


def handle(args) -> int:
    """Check the scenario, write the report, print the files written; exit code 0."""
    from jaxcrash.studies.crash_report import crash_report

    model, speed_kmh, voltage, t_end = scenario(args)
    written = crash_report(
        model, speed_kmh, voltage, args.out, t_end=t_end, preenergised=args.preenergised
    )
    print(f"wrote {len(written)} files to {args.out}: " + ", ".join(p.name for p in written))
    return 0
