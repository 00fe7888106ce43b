"""The subcommands of `jaxcrash`, one module each, listed in `COMMANDS` in their help order.

Each module holds `HELP` (its line in `jaxcrash --help`), `DESCRIPTION` (the top of
`jaxcrash NAME --help`), `add_arguments(parser)` (its arguments, on an argparse parser whose
`error` raises `arguments.UsageError`) and `handle(args) -> int` (runs it, returns the exit
code). A handler raises `arguments.UsageError`, `ValueError` or `OSError` for bad input,
`jaxcrash.SimulationError` or `jaxcrash._output.IncompleteRunError` when a solve or a run
fails; `jaxcrash.cli` turns each into one line and an exit code.

Importing a command module imports neither the studies nor anything beyond what the help
texts need: each handler imports its study (and the engine's solvers) when it runs, so
`jaxcrash --help` loads no study, and `jaxcrash simulate` only the plotting of one with
--plot.
"""

from jaxcrash._commands import (
    calibrate,
    gsa,
    montecarlo,
    optimize,
    report,
    reproduce,
    sensitivity,
    simulate,
)

COMMANDS = {
    "simulate": simulate,
    "reproduce": reproduce,
    "report": report,
    "montecarlo": montecarlo,
    "sensitivity": sensitivity,
    "calibrate": calibrate,
    "gsa": gsa,
    "optimize": optimize,
}
