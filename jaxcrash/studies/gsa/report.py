"""The outputs of a global sensitivity analysis, from results already computed (nothing is
simulated here): `design.parquet` (every design run: inputs, metrics, status),
`gradients.parquet` (the gradient lanes: inputs, metrics, `d[metric]/d[input]`),
`indices.csv` (tidy: one row per metric and input), `indices.md`, `gsa_<metric>.png` (per
metric, the Sobol' indices beside the DGSM bound on ST, the inputs in the same order in both
panels) and the CLI's one line (`summary_line`). `gsa.json` is written last by
`jaxcrash.studies.gsa.run.run_gsa`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._output import atomic_write_csv, atomic_write_table, atomic_write_text, markdown_table
from jaxcrash._plotting import figure, save_figure
from jaxcrash.studies.gsa.config import GSAConfig

INDEX_COLUMNS = ("rank", "input", "distribution", "S1", "ST", "DGSM bound on ST", "DGSM rank")
INDEX_NUMERIC = ("rank", "S1", "ST", "DGSM bound on ST", "DGSM rank")


def write_design(out: Path, values, y, status, config: GSAConfig) -> None:
    """`design.parquet` in `out`: every design run (`run`, its Saltelli `block`: A, AB:<input>
    or B), its inputs `values` {name: (runs,)}, metrics `y` (K, runs) and `status`."""
    import pyarrow as pa

    d = len(config.varying)
    block = np.arange(status.size) % (d + 2)
    names = np.array(["A", *[f"AB:{v}" for v in config.varying], "B"])
    columns = {"run": np.arange(status.size), "block": names[block]}
    columns.update(values)
    columns.update({m: y[k] for k, m in enumerate(config.metrics)})
    columns["status"] = status.astype(np.int32)
    atomic_write_table(out / "design.parquet", pa.table(columns))


def write_gradients(out: Path, values, rows, gy, g, gstatus, config: GSAConfig) -> None:
    """`gradients.parquet` in `out`: the gradient lanes (design `rows`), their inputs, metrics
    `gy` (K, N), gradients `g` (K, D, N) as `d[metric]/d[input]` columns and `status`."""
    import pyarrow as pa

    columns = {"run": rows}
    columns.update({k: v[rows] for k, v in values.items()})
    for k, m in enumerate(config.metrics):
        columns[m] = gy[k]
        for i, name in enumerate(config.varying):
            columns[f"d[{m}]/d[{name}]"] = g[k, i]
    columns["status"] = gstatus.astype(np.int32)
    atomic_write_table(out / "gradients.parquet", pa.table(columns))


def _csv_cell(value):
    """A cell of `indices.csv`: floats to 8 significant digits, anything else as it is."""
    return f"{value:.8g}" if isinstance(value, (float, np.floating)) else value


def write_indices(out: Path, config: GSAConfig, table: list[dict], per_metric: dict) -> None:
    """`indices.csv` (the rows of `table`, floats to 8 significant digits) and `indices.md`
    in `out`."""
    columns = list(table[0])
    rows = [[row[c] for c in columns] for row in table]
    atomic_write_csv(out / "indices.csv", columns, rows, cell=_csv_cell)
    atomic_write_text(out / "indices.md", indices_markdown(config, table, per_metric))


def indices_markdown(config: GSAConfig, table: list[dict], per_metric: dict) -> str:
    """`indices.md`: per metric, a table of the inputs (largest ST first) with S1 and ST with
    their half-widths, the DGSM bound with its interval and both ranks, then a line on the top
    inputs and the gradient check."""
    pct = round(100 * config.confidence)
    lines = [
        (
            f"# Global sensitivity: {config.model} model, N = {config.samples}, "
            f"{config.runs:,} design runs, {config.samples:,} gradient lanes"
        ),
        "",
        (
            f"Sobol' indices from SALib (Saltelli design, {pct} % bootstrap half-widths); "
            "DGSM bound C nu / Var(f) on the total index (Poincare inequality) with "
            f"{pct} % bootstrap percentile intervals. Rank 1 = most influential."
        ),
    ]
    for metric, info in per_metric.items():
        rows = sorted((r for r in table if r["metric"] == metric), key=lambda r: -r["ST"])
        lines += [
            "",
            f"## {metric} (mean {info['mean']:.5g}, std {info['std']:.4g})",
            "",
        ]
        cells = [
            [
                r["rank_sobol"],
                r["input"],
                r["distribution"],
                f"{r['S1']:.4f} ± {r['S1_conf']:.4f}",
                f"{r['ST']:.4f} ± {r['ST_conf']:.4f}",
                f"{r['dgsm_bound']:.4g} [{r['dgsm_bound_low']:.4g}, {r['dgsm_bound_high']:.4g}]"
                + (" (ln x)" if r["dgsm_wrt"] == "ln x" else ""),
                r["rank_dgsm"],
            ]
            for r in rows
        ]
        lines += markdown_table(INDEX_COLUMNS, cells, numeric=INDEX_NUMERIC)
        agree = "agree" if info["rankings_agree"] else "differ"
        c = info["gradient_check"]
        lines += [
            "",
            (
                f"Top input: {info['top_sobol']} by ST, {info['top_dgsm']} by the DGSM "
                f"bound; the two rankings {agree}. AD gradients against central differences "
                f"along random directions ({c['lanes']} lanes): median relative error "
                f"{c['median_rel_error']:.2g}, largest {c['max_rel_error']:.2g}, "
                f"{c['lanes_over_tolerance']} lanes over {c['tolerance']:.0%}."
            ),
        ]
    return "\n".join(lines) + "\n"


def plot_indices(config: GSAConfig, metric: str, table: list[dict], out: Path) -> Path:
    """Write `gsa_<metric>.png` into `out` from the rows of `indices.csv` (as dicts): the
    Sobol' indices (ST and S1 with their confidence half-widths) beside the DGSM bound on ST
    (with its bootstrap interval), largest ST at the top; returns its path."""
    rows = sorted((r for r in table if r["metric"] == metric), key=lambda r: r["ST"])
    names = [r["input"] + (" (ln)" if r["dgsm_wrt"] == "ln x" else "") for r in rows]
    pos = np.arange(len(rows))
    keys = ("S1", "S1_conf", "ST", "ST_conf", "dgsm_bound", "dgsm_bound_low", "dgsm_bound_high")
    col = {k: np.array([r[k] for r in rows], dtype=float) for k in keys}
    fig, (ax1, ax2) = figure(1, 2, figsize=(12, 0.45 * len(rows) + 2.2), sharey=True)
    fig.set_layout_engine("constrained")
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
    save_figure(fig, path, tight=False)
    return path


def summary_line(summary: dict, out) -> str:
    """The one line the CLI prints."""
    tops = "; ".join(
        f"{m}: {r['top_sobol']} (ST) / {r['top_dgsm']} (DGSM)"
        for m, r in summary["results"].items()
    )
    ev = summary["evaluations"]
    off = sum(r["gradient_check"]["lanes_over_tolerance"] for r in summary["results"].values())
    warn = f"; {off} lane gradient(s) disagree with finite differences" if off else ""
    return (
        f"jaxcrash gsa: {ev['sobol_design_runs']:,} design runs and {ev['gradient_lanes']:,} "
        f"gradient lanes in {summary['wall_time_s']:.1f} s (gradient/forward cost per lane "
        f"{summary['timing']['gradient_to_forward_cost_ratio']:.1f} as run, "
        f"{summary['timing']['gradient_to_forward_cost_ratio_same_ensemble']:.1f} in equal "
        f"ensembles); top inputs {tops}"
        f"{warn}; results in {out} (indices.csv, indices.md, gsa.json, plots)"
    )
