"""Command line interface: `jaxcrash simulate | report | reproduce ...`.

Bad input (a non-numeric or non-physical value, an unknown model or parameter) prints one line
to stderr naming the value and what is allowed, and exits with code 2; a failed solve prints one
line and exits with code 1. No traceback is shown for either.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import os
import sys
import threading

from jaxcrash._engine.api import CRASH_METRICS_POINTS as METRIC_POINTS
from jaxcrash._bounds import MAX_POINTS, MAX_POINTS_WHY
from jaxcrash._model.crash_metrics import t_end_range
from jaxcrash._engine.inputs import MAX_SPEED_KMH
from jaxcrash._jsonout import strict_dumps

G = 9.80665  # standard gravity [m/s^2], for decelerations shown in g
KMH = 1.0 / 3.6  # m/s per km/h

_MODELS = ("base", "proposed")
T_END_RANGE = t_end_range(METRIC_POINTS)  # (lowest, highest) --t-end [s]


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2, no usage dump
        raise UsageError(message)


def _parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or "." not in name:
        raise UsageError(
            f"--param {text!r} is invalid: expected group.name=value, e.g. absorber.c3=30000"
        )
    try:
        number = float(value)
    except ValueError:
        raise UsageError(
            f"--param {name}={value!r} is invalid: the value must be a number"
        ) from None
    return name.strip(), number


def _parse_speed_kmh(text: str) -> float:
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


def _parse_t_end(text: str) -> float:
    """--t-end [s] within the crash metrics' range on their default grid (0.05-3.6 s)."""
    t_end = _number("--t-end", text)
    lo, hi = T_END_RANGE
    if not (math.isfinite(t_end) and lo <= t_end < hi):
        raise UsageError(
            f"--t-end {text} is invalid: must satisfy {lo:g} s <= T < {hi:g} s (the crash "
            f"metrics' grid of {METRIC_POINTS} points must hold the 50 ms ASI window and "
            "resolve the 3 ms clip)"
        )
    return t_end


def _parse_n_points(text: str) -> int:
    """--n-points: a whole number within 2-MAX_POINTS."""
    n = _number("--n-points", text)
    if not (math.isfinite(n) and n.is_integer() and 2 <= n <= MAX_POINTS):
        raise UsageError(
            f"--n-points {text} is invalid: must be a whole number within 2-{MAX_POINTS:,} "
            f"({MAX_POINTS_WHY})"
        )
    return int(n)


PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def _check_output_file(flag: str, path: str, suffixes: tuple[str, ...] | None = None) -> None:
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


def _number(flag: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{flag} {text!r} is not a number") from None


def build_parser() -> argparse.ArgumentParser:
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
    sim = sub.add_parser(
        "simulate",
        help="simulate one crash and print its peak responses",
        description=(
            "Simulate one crash and print peak displacement [m] and deceleration [m/s^2 and g] "
            "of the four masses (M1 front structure, M2 engine, M3 body, M4 occupant cabin) "
            "with their times [s], the peak stage forces of one absorber system [N], the MR "
            "energies [J] and the energy-balance residual."
        ),
    )
    _scenario_arguments(sim)
    sim.add_argument(
        "--json",
        action="store_true",
        help="print the peak and crash-engineering metrics as JSON (SI units, keys "
        "as in the model docs)",
    )
    sim.add_argument(
        "--csv",
        metavar="FILE",
        help="write the time histories (SI units in the column names) to FILE",
    )
    sim.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw displacement, velocity and deceleration of the four masses to FILE "
        "(.png, .pdf or .svg)",
    )
    sim.add_argument(
        "--n-points",
        default="601",
        metavar="N",
        help="number of equally spaced output times for --csv/--plot, a whole number "
        f"within 2-{MAX_POINTS:,}: the solver steps onto every one (default 601)",
    )
    rep = sub.add_parser(
        "reproduce",
        help="regenerate the paper's Tables 4-8 and Figs. 11-19 with a deviation report",
        description=(
            "Regenerate the paper's Tables 4-8 (tidy CSV and Markdown, beside the published "
            "values), Figs. 11-19 (PNG) and report.md (every number the paper states next to "
            "ours, deviations and their causes, energy breakdown, crash metrics) under DIR."
        ),
    )
    rep.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    one = sub.add_parser(
        "report",
        help="write one crash's report (Markdown, JSON, PNG plots)",
        description=(
            "Write one crash's report into DIR: report.md and report.json (peaks, "
            "crash-engineering metrics, energy per element) and PNG plots of the kinematics, "
            "the stage forces and the energy breakdown over time."
        ),
    )
    _scenario_arguments(one)
    one.add_argument("--out", required=True, metavar="DIR", help="folder to write into")
    mc = sub.add_parser(
        "montecarlo",
        help="run a Monte Carlo study from a TOML config (resumable, several processes)",
        description=(
            "Sample speeds, voltages and any parameters as the TOML config says (schema in "
            "the README), run them through the batch engine chunk by chunk (every finished "
            "chunk is written atomically) and write samples.parquet, summary.json and plots "
            "into DIR (summary.json last). --resume continues an interrupted run, keeping its "
            "intact chunks; a DIR that holds another run is refused unless --resume or "
            "--overwrite, and one locked by a running study always is."
        ),
    )
    _config_arguments(mc, "the study's config")
    mc.add_argument(
        "--chunk-size",
        metavar="N",
        help="samples per chunk written to disk (rounded up to a multiple of 512; default 4096)",
    )
    mc.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR (its run.json must match: config, chunk size, "
        "versions): keep its intact chunks, recompute missing or damaged ones",
    )
    mc.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the Monte Carlo run already in DIR (without it, such a DIR is refused)",
    )
    mc.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="jax.distributed coordinator (process 0's address) for a run over "
        "several processes or hosts",
    )
    mc.add_argument(
        "--num-processes", metavar="N", help="processes in the run (with --coordinator)"
    )
    mc.add_argument("--process-id", metavar="I", help="this process's index, 0..N-1")
    sens = sub.add_parser(
        "sensitivity",
        help="gradient and elasticities of one metric with respect to every parameter",
        description=(
            "The metric's value, its exact AD gradient with respect to every parameter of every "
            "group (SI units) and the normalised elasticities d ln(metric) / d ln(parameter), "
            "largest first. Metric names as in samples.parquet of `jaxcrash montecarlo`, e.g. "
            "deceleration_ms2_M4, displacement_m_M4, force_N_mr, max_crush_m."
        ),
    )
    _scenario_arguments(sens)
    sens.add_argument("--metric", required=True, metavar="NAME", help="the metric to differentiate")
    sens.add_argument(
        "--json",
        action="store_true",
        help='print {"metric", "value", "gradient", "elasticity"} as JSON',
    )
    sens.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw a tornado plot of the elasticities (.png, .pdf or .svg)",
    )
    cal = sub.add_parser(
        "calibrate",
        help="fit model parameters to peak values and time histories (TOML config)",
        description=(
            "Fit the parameters the TOML config names (bounded, in log space by default) to "
            "peak targets and/or time-history CSVs with optax L-BFGS; write fit.json and "
            "fit.md (fitted values with Gauss-Newton standard errors and correlations, "
            "targets against the model, loss history, cost of a gradient), loss.png and "
            "history_<i>.png into DIR. Schema in the README (Calibration)."
        ),
    )
    _config_arguments(cal, "the calibration config")
    gsa = sub.add_parser(
        "gsa",
        help="global sensitivity: Sobol' indices (SALib) beside AD-gradient DGSM bounds",
        description=(
            "Sample SALib's Saltelli design over the inputs the TOML config gives "
            "distributions (the montecarlo schema plus metrics = [...]; samples = the base "
            "sample N, a power of 2), run it through the batch engine, and compute Sobol' "
            "first-order and total indices with confidence intervals, and derivative-based "
            "global sensitivity measures (DGSM) from batched exact gradients with their "
            "Poincare upper bounds on the total indices. Writes indices.csv, indices.md, "
            "gsa.json, design.parquet, gradients.parquet and gsa_<metric>.png into DIR."
        ),
    )
    _config_arguments(gsa, "the study's config")
    opt = sub.add_parser(
        "optimize",
        help="optimise the absorber (k2, k3, c3) and the MR voltage or its control law",
        description=(
            "Choose absorber parameters and the MR voltage (fixed, one per crash speed, a "
            "time schedule or a state-feedback law, bounded to the MR range) to minimise the "
            "occupant's mean peak deceleration or 3 ms clip over the config's crash speeds, "
            "with limits on crush and strokes (augmented Lagrangian, optax). Writes "
            "design.json, design.md, convergence.png, per_speed.png (and voltage.png) into "
            "DIR. Schema in the README (Design optimisation)."
        ),
    )
    _config_arguments(opt, "the design config")
    return parser


def _config_arguments(parser, what: str) -> None:
    """--config FILE.toml and --out DIR of the config-driven commands."""
    parser.add_argument("--config", required=True, metavar="FILE.toml", help=what)
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")


def _scenario_arguments(parser) -> None:
    parser.add_argument(
        "--model",
        default="proposed",
        choices=_MODELS,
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


def _build_model(name: str, params: list[str]):
    import jaxcrash

    model = jaxcrash.BaseModel() if name == "base" else jaxcrash.ProposedModel()
    changes = dict(_parse_param(p) for p in params)
    return model.with_params(changes) if changes else model


def _format_table(model, speed_kmh, voltage, t_end, peaks, metrics) -> str:
    d = peaks.to_dict()
    lines = [
        f"jaxcrash: {model.name} model, impact at {speed_kmh:g} km/h ({speed_kmh * KMH:.4f} m/s)"
        + (f", MR voltage {voltage:g} V" if model.name == "proposed" else "")
        + f", t_end {t_end:g} s",
        "",
        f"{'mass':<6}{'peak x [m]':>12}{'at t [s]':>11}{'peak decel [m/s^2]':>20}{'[g]':>9}{'at t [s]':>11}",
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
            f"MR energy, paper's definition (max of integral F_MR dx2): {d['mr_energy_paper_J']:.1f} J",
            f"MR net work (integral F_MR d(x2 - x1)):                   {d['mr_work_J']:.4g} J",
        ]
    lines += ["", "crash-engineering metrics (vehicle body = M3, occupant = M4)"]
    m = metrics.to_dict()
    from jaxcrash._model.crash_metrics import UNDEFINED_REASONS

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
        f"energy-balance residual: {d['energy_balance_residual']:.2e} of the initial kinetic energy",
    ]
    return "\n".join(lines)


def _write_csv(path: str, trajectory) -> None:
    from jaxcrash._output import atomic_open

    columns = trajectory.columns()
    names = list(columns)
    with atomic_open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        for row in zip(*(columns[n] for n in names)):
            writer.writerow(f"{value + 0.0:.10g}" for value in row)


def _simulate(args) -> int:
    import jaxcrash

    n_points = _parse_n_points(args.n_points)
    if args.csv:
        _check_output_file("--csv", args.csv)
    if args.plot:
        _check_output_file("--plot", args.plot, PLOT_SUFFIXES)
    model, speed_kmh, voltage, t_end = _scenario(args)
    speed = speed_kmh * KMH
    options = dict(t_end=t_end, preenergised=args.preenergised)
    peaks, metrics = jaxcrash.peaks_and_crash_metrics(model, speed, voltage, **options)
    if args.csv or args.plot:
        trajectory = jaxcrash.simulate(model, speed, voltage, n_points=n_points, **options)
        if args.csv:
            _write_csv(args.csv, trajectory)
        if args.plot:
            from jaxcrash.studies.crash_report.kinematics import plot_kinematics

            plot_kinematics(trajectory, args.plot, title=f"{model.name} model, {speed_kmh:g} km/h")
    if args.json:
        document = {**peaks.to_dict(), "crash_metrics": metrics.to_dict()}
        print(strict_dumps(document, indent=2))  # an undefined metric is null
    else:
        print(_format_table(model, speed_kmh, voltage, t_end, peaks, metrics))
    return 0


def _scenario(args):
    """(model, speed [km/h], voltage [V], t_end [s]) from the common scenario arguments."""
    speed_kmh = _parse_speed_kmh(args.speed_kmh)
    voltage = _number("--voltage", args.voltage)
    t_end = _parse_t_end(args.t_end)
    model = _build_model(args.model, args.param)
    if model.voltage_range is not None and math.isfinite(voltage):
        lo, hi = model.voltage_range
        if not lo <= voltage <= hi:
            raise UsageError(f"--voltage {args.voltage} is invalid: must be within {lo:g}-{hi:g} V")
    elif not math.isfinite(voltage):
        raise UsageError(f"--voltage {args.voltage} is invalid: must be a finite number [V]")
    return model, speed_kmh, voltage, t_end


def _report(args) -> int:
    from jaxcrash.studies.crash_report.run import crash_report

    model, speed_kmh, voltage, t_end = _scenario(args)
    written = crash_report(
        model, speed_kmh, voltage, args.out, t_end=t_end, preenergised=args.preenergised
    )
    print(f"wrote {len(written)} files to {args.out}: " + ", ".join(p.name for p in written))
    return 0


def _reproduce(args) -> int:
    import time

    from jaxcrash.studies.reproduce.run import reproduce

    start = time.perf_counter()
    written = reproduce(
        args.out, progress=lambda m: print(f"jaxcrash reproduce: {m}", file=sys.stderr)
    )
    print(
        f"wrote {len(written)} files to {args.out} in {time.perf_counter() - start:.0f} s "
        "(tables/, figures/, report.md)"
    )
    return 0


def _whole(flag: str, text, minimum: int) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UsageError(
            f"{flag} {text!r} is invalid: must be a whole number >= {minimum}"
        ) from None
    if value < minimum:
        raise UsageError(f"{flag} {text!r} is invalid: must be a whole number >= {minimum}")
    return value


def _montecarlo(args) -> int:
    from jaxcrash.studies.montecarlo.config import MonteCarloConfig
    from jaxcrash.studies.montecarlo.run import run

    chunk = None if args.chunk_size is None else _whole("--chunk-size", args.chunk_size, 1)
    process_id, processes, barrier = 0, 1, None
    if args.coordinator or args.num_processes or args.process_id:
        if not (args.coordinator and args.num_processes and args.process_id is not None):
            raise UsageError("--coordinator, --num-processes and --process-id go together")
        processes = _whole("--num-processes", args.num_processes, 1)
        process_id = _whole("--process-id", args.process_id, 0)
        if process_id >= processes:
            raise UsageError(
                f"--process-id {process_id} is invalid: must be below --num-processes {processes}"
            )
        import jax
        from jax.experimental import multihost_utils

        jax.distributed.initialize(args.coordinator, num_processes=processes, process_id=process_id)

        def barrier():
            multihost_utils.sync_global_devices("jaxcrash montecarlo: every chunk written")

    config = MonteCarloConfig.from_file(args.config)  # after jax.distributed: it builds arrays
    summary = run(
        config,
        args.out,
        chunk_size=chunk,
        resume=args.resume,
        overwrite=args.overwrite,
        process_id=process_id,
        num_processes=processes,
        barrier=barrier,
        group=args.coordinator,
    )
    if summary is not None:
        print(
            f"jaxcrash montecarlo: {summary['done']:,} samples done, {summary['failed']:,} "
            f"failed, in {summary['wall_time_s']:.1f} s; results in {args.out} "
            "(samples.parquet, summary.json, plots)"
        )
    return 0


def _sensitivity(args) -> int:
    from jaxcrash.studies.sensitivity.run import plot_tornado, sensitivity

    if args.plot:
        _check_output_file("--plot", args.plot, PLOT_SUFFIXES)
    model, speed_kmh, voltage, t_end = _scenario(args)
    if t_end != 0.3 or args.preenergised:
        raise UsageError("sensitivity uses t_end = 0.3 s and u(0) = 0: drop --t-end/--preenergised")
    result = sensitivity(model, speed_kmh * KMH, voltage, args.metric)
    if args.plot:
        plot_tornado(result, args.plot)
    if args.json:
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


def _calibrate(args) -> int:
    from jaxcrash.studies.calibrate.run import calibrate, summary_line

    result, _ = calibrate(
        args.config, args.out, progress=lambda m: print(f"jaxcrash calibrate: {m}", file=sys.stderr)
    )
    print(summary_line(result, args.out))
    return 0


def _gsa(args) -> int:
    from jaxcrash.studies.gsa.run import GSAConfig, run_gsa, summary_line

    config = GSAConfig.from_file(args.config)
    summary = run_gsa(config, args.out, stream=sys.stderr)
    print(summary_line(summary, args.out))
    return 0


def _optimize(args) -> int:
    from jaxcrash.studies.optimize.run import OptimizeConfig, optimize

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


_COMMANDS = {
    "simulate": _simulate,
    "report": _report,
    "reproduce": _reproduce,
    "montecarlo": _montecarlo,
    "sensitivity": _sensitivity,
    "calibrate": _calibrate,
    "gsa": _gsa,
    "optimize": _optimize,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        from jaxcrash import _runtime

        if _runtime.setting_error is not None:
            raise UsageError(_runtime.setting_error)
        return _COMMANDS[args.command](args)
    except (UsageError, ValueError) as error:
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
    (measured in `benchmarks/README.md`), and clearing JAX's caches and backends first does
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
