"""`jaxcrash simulate`: one crash, its peaks and crash metrics printed as a table or JSON,
and optionally its time histories written as CSV and drawn.

The table shows decelerations in m/s^2 and in g; JSON and CSV are in SI units (an undefined
metric is `null` in JSON). The CSV has one column per time history, named with its unit, and
every value to 10 significant digits. `--n-points` sets the equally spaced output times of
`--csv`/`--plot` (2 to `MAX_POINTS`, since the solver steps onto every one); the peaks and
crash metrics do not depend on it.
"""

from __future__ import annotations

import math

from jaxcrash._bounds import MAX_POINTS, MAX_POINTS_WHY
from jaxcrash._commands.arguments import (
    PLOT_SUFFIXES,
    UsageError,
    add_scenario_arguments,
    check_output_file,
    number,
    scenario,
)
from jaxcrash._units import KMH, G

HELP = "simulate one crash and print its peak responses"
DESCRIPTION = (
    "Simulate one crash and print peak displacement [m] and deceleration [m/s^2 and g] "
    "of the four masses (M1 front structure, M2 engine, M3 body, M4 occupant cabin) "
    "with their times [s], the peak stage forces of one absorber system [N], the MR "
    "energies [J] and the energy-balance residual."
)


def add_arguments(parser) -> None:
    """The scenario arguments, then --json, --csv, --plot and --n-points."""
    add_scenario_arguments(parser)
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the peak and crash-engineering metrics as JSON (SI units, keys "
        "as in the model docs)",
    )
    parser.add_argument(
        "--csv",
        metavar="FILE",
        help="write the time histories (SI units in the column names) to FILE",
    )
    parser.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw displacement, velocity and deceleration of the four masses to FILE "
        "(.png, .pdf or .svg)",
    )
    parser.add_argument(
        "--n-points",
        default="601",
        metavar="N",
        help="number of equally spaced output times for --csv/--plot, a whole number "
        f"within 2-{MAX_POINTS:,}: the solver steps onto every one (default 601)",
    )


def handle(args) -> int:
    """Check every argument and output file, simulate, write and print; exit code 0."""
    from jaxcrash._engine.api import peaks_and_crash_metrics, simulate

    n_points = _parse_n_points(args.n_points)
    if args.csv:
        check_output_file("--csv", args.csv)
    if args.plot:
        check_output_file("--plot", args.plot, PLOT_SUFFIXES)
    model, speed_kmh, voltage, t_end = scenario(args)
    speed = speed_kmh * KMH
    options = dict(t_end=t_end, preenergised=args.preenergised)
    peaks, metrics = peaks_and_crash_metrics(model, speed, voltage, **options)
    if args.csv or args.plot:
        trajectory = simulate(model, speed, voltage, n_points=n_points, **options)
        if args.csv:
            _write_csv(args.csv, trajectory)
        if args.plot:
            from jaxcrash.studies.crash_report import plot_kinematics

            plot_kinematics(trajectory, args.plot, title=f"{model.name} model, {speed_kmh:g} km/h")
    if args.json:
        from jaxcrash._output import strict_dumps

        document = {**peaks.to_dict(), "crash_metrics": metrics.to_dict()}
        print(strict_dumps(document, indent=2))  # an undefined metric is null
    else:
        print(_format_table(model, speed_kmh, voltage, t_end, peaks, metrics))
    return 0


def _parse_n_points(text: str) -> int:
    """--n-points: a whole number within 2-MAX_POINTS."""
    n = number("--n-points", text)
    if not (math.isfinite(n) and n.is_integer() and 2 <= n <= MAX_POINTS):
        raise UsageError(
            f"--n-points {text} is invalid: must be a whole number within 2-{MAX_POINTS:,} "
            f"({MAX_POINTS_WHY})"
        )
    return int(n)


def _cell(value) -> str:
    """A trajectory CSV cell: 10 significant digits, -0.0 written as 0."""
    return f"{value + 0.0:.10g}"


def _write_csv(path: str, trajectory) -> None:
    """The trajectory's columns (SI units in their names) as a CSV file, written atomically."""
    from jaxcrash._output import atomic_write_csv

    columns = trajectory.columns()
    names = list(columns)
    atomic_write_csv(path, names, zip(*(columns[n] for n in names)), cell=_cell)


def _format_table(model, speed_kmh, voltage, t_end, peaks, metrics) -> str:
    """The text `jaxcrash simulate` prints: the scenario, each mass's peaks with their times,
    the peak stage forces, the MR energies, the crash metrics (an undefined one said in words)
    and the energy-balance residual."""
    from jaxcrash._model.crash_metrics import UNDEFINED_REASONS

    d = peaks.to_dict()
    lines = [
        f"jaxcrash: {model.name} model, impact at {speed_kmh:g} km/h ({speed_kmh * KMH:.4f} m/s)"
        + (f", MR voltage {voltage:g} V" if model.name == "proposed" else "")
        + f", t_end {t_end:g} s",
        "",
        f"{'mass':<6}{'peak x [m]':>12}{'at t [s]':>11}{'peak decel [m/s^2]':>20}{'[g]':>9}"
        f"{'at t [s]':>11}",
    ]
    labels = ("M1 front", "M2 engine", "M3 body", "M4 cabin")
    for i, label in enumerate(labels):
        lines.append(
            f"{label:<10}{d['displacement_m'][i]:>8.4f}{d['displacement_time_s'][i]:>11.4f}"
            f"{d['deceleration_ms2'][i]:>20.2f}{d['deceleration_ms2'][i] / G:>9.2f}"
            f"{d['deceleration_time_s'][i]:>11.5f}"
        )
    lines += ["", "peak stage force of one absorber system"]
    for stage, force in d["force_N"].items():
        lines.append(f"  {stage:<10}{force:>14.1f} N  ({force / 1000:.2f} kN)")
    if "mr_energy_paper_J" in d:
        lines += [
            "",
            "MR energy, paper's definition (max of integral F_MR dx2): "
            f"{d['mr_energy_paper_J']:.1f} J",
            f"MR net work (integral F_MR d(x2 - x1)):                   {d['mr_work_J']:.4g} J",
        ]
    lines += ["", "crash-engineering metrics (vehicle body = M3, occupant = M4)"]
    m = metrics.to_dict()

    def undefined(label, name):  # a metric undefined for this crash (NaN), said in words
        return f"  {label:<28}{'undefined':>10} ({UNDEFINED_REASONS[name]})"

    stop = (
        f"  time to stop                {m['time_to_stop_s']:>10.4f} s"
        if math.isfinite(m["time_to_stop_s"])
        else undefined("time to stop", "time_to_stop_s")
    )
    lines += [
        f"  maximum dynamic crush       {m['max_crush_m']:>10.4f} m",
        stop,
        f"  rebound velocity            {m['rebound_velocity_ms']:>10.3f} m/s",
        (
            f"  occupant 3 ms clip          {m['occupant_clip3ms_ms2']:>10.1f} m/s^2 "
            f"({m['occupant_clip3ms_ms2'] / G:.1f} g)"
        ),
        (
            f"  OLC                         {m['olc_ms2']:>10.1f} m/s^2 ({m['olc_ms2'] / G:.1f} g)"
            if math.isfinite(m["olc_ms2"])
            else undefined("OLC", "olc_ms2")
        ),
        f"  ASI (longitudinal)          {m['asi']:>10.3f}",
    ]
    lines += [
        "",
        "energy-balance residual: "
        f"{d['energy_balance_residual']:.2e} of the initial kinetic energy",
    ]
    return "\n".join(lines)
