"""The outputs of a calibration, from a `CalibrationResult` already computed (nothing is
simulated here): `fit.json`, `fit.md`, `loss.png` and `history_<i>.png` per history target
(target, initial model and fitted model), and the CLI's summary line."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxcrash._output import atomic_write_json, atomic_write_text, check_out_folder, markdown_table
from jaxcrash._plotting import figure, save_figure
from jaxcrash.studies.calibrate.config import history_columns
from jaxcrash.studies.calibrate.fit import CalibrationResult


def _g(x, digits: int = 6) -> str:
    x = float(x)
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}g}"


def markdown(result: CalibrationResult) -> str:
    """fit.md: the fitted parameters, the targets against the model, the optimisation."""
    d = result.to_json()
    cfg, u = result.config, result.uncertainty
    lines = [
        f"# Calibration of the {cfg.model_name} model",
        "",
        (
            f"Config: `{cfg.source}`. Loss = 0.5 sum(((model - target) / sigma)^2) over "
            f"{result.problem.m} residuals; weights: {d['sigma_mode']}."
        ),
        "",
        "## Parameters",
        "",
    ]
    rows = []
    for k, p in enumerate(cfg.fit):
        b = p.bounded
        rows.append(
            (
                p.name,
                p.unit,
                f"{b.low:g}",
                f"{b.high:g}",
                _g(result.initial[k]),
                _g(result.fitted[k], 8),
                _g(result.fitted[k] / result.initial[k], 5),
                _g(u["std"][k], 3),
                _g(u["relative_std_pct"][k], 3),
            )
        )
    columns = ("parameter", "unit", "low", "high", "initial", "fitted", "fitted / initial")
    lines += markdown_table((*columns, "std", "std [%]"), rows)
    if len(cfg.fit) > 1:
        lines += ["", "Correlations of the fitted values:", ""]
        # the header's first cell is empty ("| |"), which `markdown_table` writes as "|  |"
        lines.append("| | " + " | ".join(result.names) + " |")
        lines.append("|---" * (len(cfg.fit) + 1) + "|")
        for k, name in enumerate(result.names):
            row = " | ".join(_g(x, 3) for x in u["correlation"][k])
            lines.append(f"| {name} | {row} |")
    lines += [
        "",
        (
            f"Condition number of J^T J (relative units): {_g(u['condition_number'], 3)}; "
            f"residual degrees of freedom {u['dof']}; reduced chi^2 "
            f"{_g(u['reduced_chi2'], 4)}; s^2 used {_g(u['s2'], 4)}."
        ),
    ]
    if cfg.targets:
        lines += ["", "## Peak targets", ""]
        rows = []
        for t in d["targets"]:
            deviation = t["deviation_fitted_pct"]
            rows.append(
                (
                    f"{t['speed_kmh']:g}",
                    f"{t['voltage']:g}",
                    t["metric"],
                    t["unit"],
                    _g(t["value"]),
                    _g(t["sigma"], 3),
                    _g(t["model_initial"]),
                    _g(t["model_fitted"]),
                    _g(t["residual_fitted"], 3),
                    _g(deviation if deviation is not None else math.nan, 3),
                )
            )
        columns = ("speed [km/h]", "voltage [V]", "metric", "unit", "target", "sigma")
        columns += ("initial model", "fitted model", "residual [sigma]", "deviation [%]")
        lines += markdown_table(columns, rows)
    if cfg.histories:
        lines += ["", "## Time-history targets", ""]
        rows = []
        for i, h in enumerate(d["histories"]):
            for c, s in h["columns"].items():
                rows.append(
                    (
                        i,
                        Path(h["csv"]).name,
                        f"{h['speed_kmh']:g}",
                        f"{h['voltage']:g}",
                        c,
                        h["points"],
                        _g(s["sigma"], 3),
                        _g(s["rms_target"], 4),
                        _g(s["rms_residual_initial"], 4),
                        _g(s["rms_residual_fitted"], 4),
                    )
                )
        columns = ("#", "CSV", "speed [km/h]", "voltage [V]", "column", "points", "sigma")
        columns += ("RMS target", "RMS residual initial [sigma]", "RMS residual fitted [sigma]")
        lines += markdown_table(columns, rows)
    mr = result.minimise
    lines += [
        "",
        "## Optimisation",
        "",
        (
            f"- {cfg.method}, gradient by {cfg.gradient} mode: {mr.steps} steps, "
            f"{'converged' if mr.converged else 'NOT converged'} (max |d loss / d z| "
            f"{_g(mr.grad_norm, 3)}), {result.evaluations} objective evaluations, "
            f"{mr.wall_s:.1f} s minimising, {result.wall_s:.1f} s in all (with compilation)."
        ),
        f"- loss {_g(mr.loss_history[0], 6)} -> {_g(d['loss_final'], 6)} (`loss.png`).",
    ]
    if result.cost:
        c = result.cost
        lines.append(
            f"- cost: one loss evaluation {c['loss_s'] * 1e3:.2f} ms, one loss + gradient "
            f"({c['gradient']} mode) {c['loss_and_gradient_s'] * 1e3:.2f} ms: ratio "
            f"{c['ratio']:.2f} (best of {c['repeats']} after compilation)."
        )
    if result.warnings:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in result.warnings]
    return "\n".join(lines) + "\n"


def plot_loss(result: CalibrationResult, path=None, *, ax=None):
    """The loss at every step (log scale), drawn into `ax` (default: a new figure) and
    written to `path` where given; returns the figure."""
    if ax is None:
        fig, ax = figure(figsize=(6, 4))
    else:
        fig = ax.figure
    history = np.asarray(result.minimise.loss_history)
    ax.semilogy(np.arange(len(history)), np.maximum(history, 1e-300), marker=".")
    ax.set(xlabel="step", ylabel="loss = 0.5 sum r$^2$", title="calibration loss")
    ax.grid(True, which="both", alpha=0.3)
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_history(result: CalibrationResult, i: int, path=None):
    """Target, initial model and fitted model of history target `i`, one panel per column,
    written to `path` where given; returns the figure."""
    h = result.config.histories[i]
    start, rows, cols = result.problem.slices[i]
    block = slice(start, start + rows * cols)
    v0 = result.values_initial[block].reshape(rows, cols)
    v1 = result.values_fitted[block].reshape(rows, cols)
    units = history_columns(result.config.model)
    fig, axes = figure(cols, 1, figsize=(7, 2.8 * cols + 0.6), sharex=True, squeeze=False)
    for j, (ax, column) in enumerate(zip(axes[:, 0], h.columns)):
        ax.plot(h.times, h.data[:, j], ".", ms=3, color="black", label="target")
        ax.plot(h.times, v0[:, j], "--", color="tab:gray", label="initial model")
        ax.plot(h.times, v1[:, j], "-", color="tab:red", label="fitted model")
        ax.set_ylabel(f"{column} [{units[column]}]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(f"{h.csv.name}: {h.speed_kmh:g} km/h, {h.voltage:g} V")
    if path is not None:
        save_figure(fig, path)
    return fig


def write_outputs(result: CalibrationResult, out) -> list[Path]:
    """fit.json, fit.md, loss.png and history_<i>.png under `out` (each atomically, fit.json
    last: it appears only once the others are complete); returns the paths. `OutputError`
    where `out` is not a usable folder."""
    out = check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "fit.json", out / "fit.md", out / "loss.png"]
    atomic_write_text(written[1], markdown(result))
    plot_loss(result, written[2])
    for i in range(len(result.config.histories)):
        path = out / f"history_{i}.png"
        plot_history(result, i, path)
        written.append(path)
    atomic_write_json(written[0], result.to_json())  # strict JSON: NaN and infinities as null
    return written


def summary_line(result: CalibrationResult, out) -> str:
    """The CLI's one-line summary of a calibration whose outputs are in `out`."""
    mr = result.minimise
    fitted = ", ".join(
        f"{n} = {_g(v, 6)} +/- {_g(s, 2)}"
        for n, v, s in zip(result.names, result.fitted, result.uncertainty["std"])
    )
    warn = f"; {len(result.warnings)} warning(s) in fit.md" if result.warnings else ""
    return (
        f"jaxcrash calibrate: {fitted}; loss {_g(mr.loss_history[0], 4)} -> "
        f"{_g(0.5 * result.residuals_fitted @ result.residuals_fitted, 4)} in {mr.steps} steps "
        f"({'converged' if mr.converged else 'not converged'}, {result.wall_s:.0f} s){warn}; "
        f"results in {out}"
    )
