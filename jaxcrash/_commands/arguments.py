"""Argument parsing shared by the subcommands: numbers, the crash scenario, output files.

Every check raises `UsageError` with one line naming the flag, the value given and what is
allowed; `jaxcrash.cli` prints it and exits with code 2. The checks run before any work, so
a rejected command writes nothing. The limits come from the engine (`MAX_SPEED_KMH`, the
crash metrics' `t_end` range on their grid of `METRIC_POINTS` points), so the command line
and the Python API refuse the same values.

Nothing here imports the studies; the model classes are imported when a scenario is built.
"""

from __future__ import annotations

import math
import os

from jaxcrash._engine.api import CRASH_METRICS_POINTS as METRIC_POINTS
from jaxcrash._engine.inputs import MAX_SPEED_KMH
from jaxcrash._model.crash_metrics import t_end_range

MODELS = ("base", "proposed")  # the --model choices
T_END_RANGE = t_end_range(METRIC_POINTS)  # (lowest, highest) --t-end [s]
PLOT_SUFFIXES = (".png", ".pdf", ".svg")  # file types a --plot may be written as


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit code 2."""


def number(flag: str, text: str) -> float:
    """`text` as a float (NaN and infinities included: range checks are the caller's);
    `UsageError` naming `flag` where it is not a number."""
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{flag} {text!r} is not a number") from None


def whole(flag: str, text, minimum: int) -> int:
    """`text` as an int of at least `minimum`; `UsageError` naming `flag` otherwise (a float
    text such as "2.0" included)."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UsageError(
            f"{flag} {text!r} is invalid: must be a whole number >= {minimum}"
        ) from None
    if value < minimum:
        raise UsageError(f"{flag} {text!r} is invalid: must be a whole number >= {minimum}")
    return value


def parse_param(text: str) -> tuple[str, float]:
    """A `--param group.name=value` as (group.name, value in SI units). Whether the name is a
    parameter and the value valid for it is checked by the model (`with_params`)."""
    name, sep, value = text.partition("=")
    if not sep or "." not in name:
        raise UsageError(
            f"--param {text!r} is invalid: expected group.name=value, e.g. absorber.c3=30000"
        )
    try:
        value_si = float(value)
    except ValueError:
        raise UsageError(
            f"--param {name}={value!r} is invalid: the value must be a number"
        ) from None
    return name.strip(), value_si


def parse_speed_kmh(text: str) -> float:
    """--speed-kmh [km/h]: finite, > 0 and at most `MAX_SPEED_KMH` (the model's validity
    limit)."""
    try:
        speed = float(text)
    except ValueError:
        raise UsageError(
            f"--speed-kmh {text!r} is not a number: give the impact speed in km/h"
        ) from None
    if not (math.isfinite(speed) and 0 < speed <= MAX_SPEED_KMH):
        raise UsageError(
            f"--speed-kmh {text} is invalid: must be > 0 and at most {MAX_SPEED_KMH:g} km/h "
            "(the model's validity limit)"
        )
    return speed


def parse_t_end(text: str) -> float:
    """--t-end [s] within `T_END_RANGE`, the crash metrics' range on their default grid:
    lowest <= t_end < highest."""
    t_end = number("--t-end", text)
    lo, hi = T_END_RANGE
    if not (math.isfinite(t_end) and lo <= t_end < hi):
        raise UsageError(
            f"--t-end {text} is invalid: must satisfy {lo:g} s <= T < {hi:g} s (the crash "
            f"metrics' grid of {METRIC_POINTS} points must hold the 50 ms ASI window and "
            "resolve the 3 ms clip)"
        )
    return t_end


def check_output_file(flag: str, path: str, suffixes: tuple[str, ...] | None = None) -> None:
    """An output file a command will write: not a folder, in a folder that exists, and (for a
    plot) ending in one of `suffixes`; else one `UsageError` line, before any work."""
    if os.path.isdir(path):
        raise UsageError(f"{flag} {path!r} is a folder: give a file name")
    if suffixes is not None and os.path.splitext(path)[1].lower() not in suffixes:
        raise UsageError(
            f"{flag} {path!r} is invalid: the file name must end in {', '.join(suffixes)}"
        )
    folder = os.path.dirname(path) or "."
    if not os.path.isdir(folder):
        raise UsageError(f"{flag} {path!r} is invalid: folder {folder!r} does not exist")


def add_config_arguments(parser, what: str) -> None:
    """--config FILE.toml (its help is `what`) and --out DIR of the config-driven commands."""
    parser.add_argument("--config", required=True, metavar="FILE.toml", help=what)
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")


def add_scenario_arguments(parser) -> None:
    """The arguments of one crash (read back by `scenario`): --model, --speed-kmh, --voltage,
    --param, --t-end and --preenergised. Numbers stay text until `scenario` checks them."""
    parser.add_argument(
        "--model",
        default="proposed",
        choices=MODELS,
        help="base: the car alone; proposed: with the four-stage MR system (default)",
    )
    parser.add_argument(
        "--speed-kmh",
        required=True,
        metavar="S",
        help=f"impact speed into the rigid barrier [km/h], > 0 and at most {MAX_SPEED_KMH:g} "
        "(the model's validity limit; the paper simulates 35-85)",
    )
    parser.add_argument(
        "--voltage",
        default="0",
        metavar="V",
        help="applied MR voltage [V], within 0-2.5 V (ignored by the base model; default 0)",
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="group.name=value",
        help="override a parameter in SI units, e.g. absorber.c3=30000 or "
        "vehicle.M4=95 (repeatable; groups: vehicle, mr, absorber; mr.voltage_max may be "
        "lowered, not raised above 2.5 V)",
    )
    parser.add_argument(
        "--t-end",
        default="0.3",
        metavar="T",
        help=f"simulated duration [s], {T_END_RANGE[0]:g} <= T < {T_END_RANGE[1]:g}: the crash "
        f"metrics' {METRIC_POINTS}-point grid must hold the 50 ms ASI window and resolve the "
        "3 ms clip (default 0.3)",
    )
    parser.add_argument(
        "--preenergised",
        action="store_true",
        help="start the MR coil at the applied voltage (u(0) = V) instead of u(0) = 0",
    )


def build_model(name: str, params: list[str]):
    """The model `name` ("base" or "proposed") with the `--param` overrides applied. An
    unknown or invalid parameter is a `ValueError` of the model (exit code 2)."""
    from jaxcrash._model.models import BaseModel, ProposedModel

    model = BaseModel() if name == "base" else ProposedModel()
    changes = dict(parse_param(p) for p in params)
    return model.with_params(changes) if changes else model


def scenario(args):
    """(model, speed [km/h], voltage [V], t_end [s]) from the scenario arguments, checked: the
    voltage must be finite and, where the model has a voltage range, within it."""
    speed_kmh = parse_speed_kmh(args.speed_kmh)
    voltage = number("--voltage", args.voltage)
    t_end = parse_t_end(args.t_end)
    model = build_model(args.model, args.param)
    if model.voltage_range is not None and math.isfinite(voltage):
        lo, hi = model.voltage_range
        if not lo <= voltage <= hi:
            raise UsageError(f"--voltage {args.voltage} is invalid: must be within {lo:g}-{hi:g} V")
    elif not math.isfinite(voltage):
        raise UsageError(f"--voltage {args.voltage} is invalid: must be a finite number [V]")
    return model, speed_kmh, voltage, t_end
