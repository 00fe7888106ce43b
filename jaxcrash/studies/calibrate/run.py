"""`jaxcrash calibrate`: fit chosen model parameters to measured peak values and time histories.

The fit minimises loss = 0.5 * sum(r_i^2) over the residuals r_i = (model_i - target_i) /
sigma_i of every target value (peak targets and every sample of every history column) with
optax (`jaxcrash.studies.fitting.minimise`: L-BFGS with a zoom line search, or Adam), each fitted
parameter bounded and, by default, in log space (`jaxcrash.studies.fitting.Bounded`). The loss is
in units of sigma^2: 0.5 * chi^2.

The configuration is read by `jaxcrash.studies.calibrate.config`, the fit made by
`jaxcrash.studies.calibrate.fit`; this module writes its results.

Outputs (`write_outputs`): `fit.json`, `fit.md`, `loss.png` and `history_<i>.png` per history
target (target, initial model and fitted model).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxcrash.studies.calibrate.config import CalibrationConfig, history_columns
from jaxcrash.studies.calibrate.fit import CalibrationResult, fit
from jaxcrash._output import atomic_savefig, atomic_write_json, atomic_write_text, check_out_folder

# ---- outputs --------------------------------------------------------------------------------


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
        "| parameter | unit | low | high | initial | fitted | fitted / initial | std | std [%] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k, p in enumerate(cfg.fit):
        b = p.bounded
        lines.append(
            f"| {p.name} | {p.unit} | {b.low:g} | {b.high:g} | {_g(result.initial[k])} | "
            f"{_g(result.fitted[k], 8)} | {_g(result.fitted[k] / result.initial[k], 5)} | "
            f"{_g(u['std'][k], 3)} | {_g(u['relative_std_pct'][k], 3)} |"
        )
    if len(cfg.fit) > 1:
        lines += ["", "Correlations of the fitted values:", ""]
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
        lines += [
            "",
            "## Peak targets",
            "",
            (
                "| speed [km/h] | voltage [V] | metric | unit | target | sigma | "
                "initial model | fitted model | residual [sigma] | deviation [%] |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for t in d["targets"]:
            lines.append(
                f"| {t['speed_kmh']:g} | {t['voltage']:g} | {t['metric']} | {t['unit']} | "
                f"{_g(t['value'])} | {_g(t['sigma'], 3)} | {_g(t['model_initial'])} | "
                f"{_g(t['model_fitted'])} | {_g(t['residual_fitted'], 3)} | "
                f"{_g(t['deviation_fitted_pct'] if t['deviation_fitted_pct'] is not None else math.nan, 3)} |"
            )
    if cfg.histories:
        lines += [
            "",
            "## Time-history targets",
            "",
            (
                "| # | CSV | speed [km/h] | voltage [V] | column | points | sigma | "
                "RMS target | RMS residual initial [sigma] | RMS residual fitted [sigma] |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for i, h in enumerate(d["histories"]):
            for c, s in h["columns"].items():
                lines.append(
                    f"| {i} | {Path(h['csv']).name} | {h['speed_kmh']:g} | {h['voltage']:g} | "
                    f"{c} | {h['points']} | {_g(s['sigma'], 3)} | {_g(s['rms_target'], 4)} | "
                    f"{_g(s['rms_residual_initial'], 4)} | {_g(s['rms_residual_fitted'], 4)} |"
                )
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


def plot_loss(result: CalibrationResult, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    history = np.asarray(result.minimise.loss_history)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(np.arange(len(history)), np.maximum(history, 1e-300), marker=".")
    ax.set(xlabel="step", ylabel="loss = 0.5 sum r$^2$", title="calibration loss")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_history(result: CalibrationResult, i: int, path) -> None:
    """Target, initial model and fitted model of history target `i`, one panel per column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.config.histories[i]
    start, rows, cols = result.problem.slices[i]
    block = slice(start, start + rows * cols)
    v0 = result.values_initial[block].reshape(rows, cols)
    v1 = result.values_fitted[block].reshape(rows, cols)
    units = history_columns(result.config.model)
    fig, axes = plt.subplots(cols, 1, figsize=(7, 2.8 * cols + 0.6), sharex=True, squeeze=False)
    for j, (ax, column) in enumerate(zip(axes[:, 0], h.columns)):
        ax.plot(h.times, h.data[:, j], ".", ms=3, color="black", label="target")
        ax.plot(h.times, v0[:, j], "--", color="tab:gray", label="initial model")
        ax.plot(h.times, v1[:, j], "-", color="tab:red", label="fitted model")
        ax.set_ylabel(f"{column} [{units[column]}]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(f"{h.csv.name}: {h.speed_kmh:g} km/h, {h.voltage:g} V")
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def write_outputs(result: CalibrationResult, out) -> list[Path]:
    """fit.json, fit.md, loss.png and history_<i>.png under `out` (each atomically, fit.json
    last: it appears only once the others are complete); returns the paths."""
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
    """The CLI's one-line summary."""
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


def calibrate(config_path, out, progress=None) -> tuple[CalibrationResult, list[Path]]:
    """Load, fit and write: what `jaxcrash calibrate --config FILE --out DIR` does."""
    check_out_folder(out)
    config = CalibrationConfig.from_file(config_path)
    result = fit(config, progress=progress)
    return result, write_outputs(result, out)
