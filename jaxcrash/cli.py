"""Command line interface: `jaxcrash simulate | report | reproduce ...`.

This module builds the parser from the subcommands of `jaxcrash._commands` (each one's
arguments beside its handler there), dispatches to the handler and maps its errors to exit
codes. Bad input (a non-numeric or non-physical value, an unknown model or parameter, an
invalid config or output path) prints one line to stderr naming the value and what is
allowed, and exits with code 2; a failed solve or an incomplete run prints one line and exits
with code 1. No traceback is shown for either.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading

from jaxcrash._commands import COMMANDS
from jaxcrash._commands.arguments import T_END_RANGE as T_END_RANGE  # the --t-end range [s]
from jaxcrash._commands.arguments import UsageError
from jaxcrash._toml import ConfigError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2, no usage dump
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    """The `jaxcrash` parser: one subparser per entry of `COMMANDS`, in its order."""
    parser = _Parser(
        prog="jaxcrash",
        description=(
            "Simulate a vehicle frontal crash into a rigid barrier: the 4-DOF Dodge Neon base "
            "model, or the same car with a four-stage absorber (bumper, MR absorber, spring, "
            "piston-cylinder). Units: speeds in km/h at the command line (m/s in the Python "
            "API), voltages in V, times in s, displacements in m, decelerations in m/s^2 "
            "(also shown in g), forces in N, energies in J."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, command in COMMANDS.items():
        subparser = sub.add_parser(name, help=command.HELP, description=command.DESCRIPTION)
        command.add_arguments(subparser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse `argv` (default: `sys.argv[1:]`), run the command and return its exit code: 0
    done, 2 bad input (or no command: the help is printed), 1 a failed solve or incomplete
    run, 130 interrupted. Any other exception propagates."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        from jaxcrash._runtime import setting_error

        if setting_error is not None:
            raise UsageError(setting_error)
        return COMMANDS[args.command].handle(args)
    except (UsageError, ConfigError, ValueError) as error:
        print(f"jaxcrash: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(
            f"jaxcrash: error: cannot write {error.filename!r}: {error.strerror}", file=sys.stderr
        )
        return 2
    except KeyboardInterrupt:
        print("jaxcrash: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # a failed solve, reported without a traceback
        from jaxcrash._engine.api import SimulationError
        from jaxcrash._output import IncompleteRunError

        if isinstance(error, (SimulationError, IncompleteRunError)):
            print(f"jaxcrash: error: {error}", file=sys.stderr)
            return 1
        raise


def run() -> None:
    """The `jaxcrash` command: `main()`, then exit without tearing the interpreter down.

    Tearing it down once JAX has run is a noticeable part of a cached `jaxcrash simulate`
    (`docs/decisions/0012-start-up.md`), and clearing JAX's caches and backends first does
    not shorten it. Every file a command writes
    is closed when it returns, so once the output streams and logging are flushed, nothing is
    lost by ending the process at once. Where another Python thread is still running, or the
    command ended by an exception (help, an unexpected error), the exit is the usual one."""
    code = main()
    others = [t for t in threading.enumerate() if t is not threading.main_thread()]
    if any(not t.daemon for t in others):
        sys.exit(code)
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


if __name__ == "__main__":
    run()
