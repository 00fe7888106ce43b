"""The outputs of a design optimisation, from its summary already computed (nothing is
simulated here): `design.md`, `convergence.png`, `per_speed.png`, `voltage.png` (a schedule
or feedback law) and `design.json`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._output import atomic_write_json, atomic_write_text, check_out_folder, markdown_table
from jaxcrash._plotting import figure, save_figure
from jaxcrash.studies.optimize.config import CONSTRAINTS, OptimizeConfig


def markdown(summary: dict, config: OptimizeConfig) -> str:
    """design.md: the objective against the paper's design, the variables, the metrics at
    every speed and the cost."""
    smooth = config.objective == "deceleration_ms2_M4" and config.temperature > 0
    what = (
        f"smooth peak deceleration (temperature {config.temperature:g})"
        if smooth
        else config.objective
    )
    speeds = ", ".join(f"{s:g}" for s in config.speeds_kmh)
    lines = [
        f"# Design optimisation: {config.objective}, voltage mode {config.voltage_mode}",
        "",
        (
            f"Speeds {speeds} km/h; objective = weighted mean of the occupant's {what}, relative "
            "to the paper's design."
        ),
        "",
        (
            f"**Objective: {summary['objective_ratio']:.4f} of the paper's design "
            f"({summary['improvement_pct']:.2f} % better); mean hard peak "
            f"{summary['hard_peak_mean_paper_ms2']:.1f} -> "
            f"{summary['hard_peak_mean_optimised_ms2']:.1f} m/s^2; constraints "
            f"{'met' if summary['feasible'] else 'NOT met'}.**"
        ),
        "",
    ]
    rows = [
        (name, f"{summary['initial'][name]:.6g}", f"{value:.6g}")
        for name, value in summary["optimised"].items()
    ]
    lines += markdown_table(("variable", "initial", "optimised"), rows, ("initial", "optimised"))
    lines.append("")
    rows = []
    paper, optimised = summary["per_speed"]["paper"], summary["per_speed"]["optimised"]
    for i, s in enumerate(config.speeds_kmh):
        for name in ("objective", "hard_peak", *CONSTRAINTS):
            limit = config.constraints.get(name)
            rows.append(
                (
                    f"{s:g}",
                    name,
                    f"{paper[name][i]:.5g}",
                    f"{optimised[name][i]:.5g}",
                    "" if limit is None else f"{limit:g}",
                )
            )
    columns = ("speed [km/h]", "metric", "paper", "optimised", "limit")
    lines += markdown_table(columns, rows, ("speed [km/h]", "paper", "optimised", "limit"))
    lines += [
        "",
        (
            f"Cost: one objective evaluation {summary['forward_s'] * 1e3:.0f} ms, with its "
            f"gradient {summary['gradient_s'] * 1e3:.0f} ms (ratio "
            f"{summary['gradient_to_forward']:.1f}); total {summary['wall_time_s']:.0f} s."
        ),
    ]
    return "\n".join(lines) + "\n"


def plot_convergence(summary: dict, path=None, *, ax=None):
    """The augmented Lagrangian's loss at every step above its best (log scale), drawn into
    `ax` (default: a new figure) and written to `path` where given; returns the figure."""
    if ax is None:
        fig, ax = figure(figsize=(6, 3.5))
    else:
        fig = ax.figure
    ax.semilogy(np.asarray(summary["loss_history"]) - min(summary["loss_history"]) + 1e-12)
    ax.set(xlabel="step", ylabel="loss - best loss", title="augmented Lagrangian")
    ax.grid(alpha=0.3)
    return _finish(fig, path)


def plot_per_speed(summary: dict, config: OptimizeConfig, path=None):
    """The occupant's peak deceleration and every constrained metric against speed, paper's
    design and optimised, one panel each, written to `path` where given; returns the figure."""
    n = 1 + len(config.constraints)
    fig, axes = figure(1, n, figsize=(4 * n, 3.5))
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, ["hard_peak", *config.constraints]):
        for label, style in (("paper", "o--"), ("optimised", "s-")):
            ax.plot(config.speeds_kmh, summary["per_speed"][label][name], style, label=label)
        if name in config.constraints:
            ax.axhline(config.constraints[name], color="red", lw=1, label="limit")
        ax.set(
            xlabel="speed [km/h]",
            title="occupant peak deceleration [m/s^2]" if name == "hard_peak" else name,
        )
        ax.grid(alpha=0.3)
        ax.legend()
    return _finish(fig, path)


def plot_voltage(config: OptimizeConfig, times, applied, path=None, *, ax=None):
    """The applied voltage [V] over time [s] at every speed of the config (`times`, `applied`:
    (N, T), from `jaxcrash.studies.optimize.run.applied_voltages`), drawn into `ax` (default:
    a new figure) and written to `path` where given; returns the figure."""
    if ax is None:
        fig, ax = figure(figsize=(6, 3.5))
    else:
        fig = ax.figure
    for i, s in enumerate(config.speeds_kmh):
        ax.plot(np.asarray(times[i]), np.asarray(applied[i]), label=f"{s:g} km/h")
    ax.set(
        xlabel="t [s]",
        ylabel="applied voltage [V]",
        ylim=(-0.1, config.voltage + 0.1),
        title=f"optimised {config.voltage_mode}",
    )
    ax.grid(alpha=0.3)
    ax.legend()
    return _finish(fig, path)


def _finish(fig, path):
    if path is not None:
        save_figure(fig, path)
    return fig


def write(summary: dict, out: Path, config: OptimizeConfig, voltage=None) -> None:
    """design.json, design.md, convergence.png, per_speed.png and, where `voltage` is given
    (the `(times, applied)` of a schedule or feedback law), voltage.png into `out`, each
    atomically, design.json last. `OutputError` where `out` is not a usable folder."""
    out = check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "design.md", markdown(summary, config))
    plot_convergence(summary, out / "convergence.png")
    plot_per_speed(summary, config, out / "per_speed.png")
    if voltage is not None:
        plot_voltage(config, *voltage, out / "voltage.png")
    # last: a design.json means the other outputs are complete
    atomic_write_json(out / "design.json", summary)  # strict JSON: NaN and infinities as null
