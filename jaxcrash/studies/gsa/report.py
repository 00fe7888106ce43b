"""Plot of a global sensitivity analysis (matplotlib, PNG): per metric, the Sobol' indices
(ST and S1 with their confidence half-widths) beside the DGSM bound on ST (with its bootstrap
interval), the inputs in the same order (largest ST at the top) in both panels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash.studies.montecarlo.report import _pyplot
from jaxcrash._output import atomic_savefig


def plot_indices(config, metric: str, table: list[dict], out: Path) -> Path:
    """Write `gsa_<metric>.png` into `out` from the rows of `indices.csv` (as dicts)."""
    plt = _pyplot()
    rows = sorted((r for r in table if r["metric"] == metric), key=lambda r: r["ST"])
    names = [r["input"] + (" (ln)" if r["dgsm_wrt"] == "ln x" else "") for r in rows]
    pos = np.arange(len(rows))
    keys = ("S1", "S1_conf", "ST", "ST_conf", "dgsm_bound", "dgsm_bound_low", "dgsm_bound_high")
    col = {k: np.array([r[k] for r in rows], dtype=float) for k in keys}
    fig, (ax1, ax2) = plt.subplots(
        1, 2, figsize=(12, 0.45 * len(rows) + 2.2), sharey=True, constrained_layout=True
    )
    h = 0.38
    ax1.barh(
        pos + h / 2,
        col["ST"],
        h,
        xerr=col["ST_conf"],
        color="tab:blue",
        capsize=3,
        label="total ST",
    )
    ax1.barh(
        pos - h / 2,
        col["S1"],
        h,
        xerr=col["S1_conf"],
        color="tab:cyan",
        capsize=3,
        label="first order S1",
    )
    pct = round(100 * config.confidence)
    ax1.set(
        yticks=pos,
        yticklabels=names,
        xlabel=f"Sobol' index (SALib, {pct} % bootstrap half-width)",
        title="variance-based (Sobol')",
    )
    ax1.axvline(0.0, color="black", lw=0.8)
    ax1.legend(loc="lower right", fontsize=8)
    bound = col["dgsm_bound"]
    err = np.vstack([bound - col["dgsm_bound_low"], col["dgsm_bound_high"] - bound])
    ax2.barh(
        pos,
        bound,
        0.6,
        xerr=np.clip(err, 0, None),
        color="tab:orange",
        capsize=3,
        label="DGSM bound C nu / Var(f)",
    )
    ax2.plot(col["ST"], pos, "o", color="tab:blue", ms=5, label="ST (for comparison)")
    ax2.set(
        xlabel=f"upper bound on ST (Poincare; {pct} % bootstrap interval)",
        title="derivative-based (DGSM, AD gradients)",
    )
    ax2.axvline(0.0, color="black", lw=0.8)
    ax2.legend(loc="lower right", fontsize=8)
    for ax, values in ((ax1, col["ST"]), (ax2, bound)):  # the values, small ones readable
        ax.grid(axis="x", alpha=0.3)
        right = ax.get_xlim()[1]
        for y, v in zip(pos, values):
            ax.text(right, y, f" {v:.2g}", va="center", ha="left", fontsize=8, clip_on=False)
    fig.suptitle(
        f"{metric}: global sensitivity, {config.model} model, N = {config.samples} "
        f"({config.runs:,} runs)"
    )
    path = out / f"gsa_{metric}.png"
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)
    return path
