"""The outputs of a finished Monte Carlo run, from its merged results table (nothing is
simulated here).

- `summarise`: the run's summary (`summary.json`): counts; per metric n, mean, std and
  quantiles over the status-0 lanes with a finite value; exceedance probabilities over the
  status-0 lanes with a value, their denominator n, with Wilson 95 % intervals on n; wall
  time, throughput, versions, devices.
- `plot_results`: histogram and ECDF of the occupant's peak deceleration and of the crush,
  and the occupant's peak deceleration against speed coloured by voltage (PNG).
- `write_results`: `samples.parquet`, the plots and last `summary.json`, each atomically.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from jaxcrash._output import atomic_write_json, atomic_write_table, versions
from jaxcrash._plotting import figure, save_figure
from jaxcrash._toml import ConfigError
from jaxcrash._units import G
from jaxcrash.studies.montecarlo.config import ENSEMBLE

QUANTILES = (0.01, 0.05, 0.50, 0.95, 0.99)
PLOTS = ("occupant_deceleration.png", "crush.png", "deceleration_vs_speed.png")
SCATTER_POINTS = 20_000  # points shown in the scatter against speed: more say nothing more


# ---- summary -----------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k / n ((None, None) for n = 0)."""
    if n == 0:
        return (None, None)  # no finished sample: undefined (null in summary.json)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo = 0.0 if k == 0 else max(0.0, centre - half)  # exact at the ends, not rounded
    hi = 1.0 if k == n else min(1.0, centre + half)
    return (lo, hi)


def statistics(values: np.ndarray) -> dict:
    """n, mean, std and `QUANTILES` of the finite `values` (the others are left out; with
    none, the statistics are None: null in summary.json)."""
    values = values[np.isfinite(values)]
    n = int(values.size)
    stats = {"n": n, "mean": float(np.mean(values)) if n else None}
    stats["std"] = float(np.std(values, ddof=1)) if n > 1 else None
    q = np.quantile(values, QUANTILES) if n else [None] * len(QUANTILES)
    for p, v in zip(QUANTILES, q):
        stats[f"q{round(100 * p):02d}"] = None if v is None else float(v)
    return stats


def exceedance_probability(values: np.ndarray, limit: float) -> dict:
    """P(value > limit) over the lanes that have a value (NaN lanes are left out; +inf
    exceeds): {"threshold", "n" (the denominator), "exceeded", "probability", "ci95"
    (Wilson interval on n)}."""
    values = values[~np.isnan(values)]
    n, k = int(values.size), int(np.sum(values > limit))
    lo, hi = wilson_interval(k, n)
    return {
        "threshold": limit,
        "n": n,
        "exceeded": k,
        "probability": k / n if n else None,
        "ci95": [lo, hi],
    }


def summarise(config, table, wall_s, computed, chunk, processes, devices) -> dict:
    """The run's summary (summary.json) from its results `table` (pyarrow), its wall time
    [s], the samples computed by this run, the chunk size, the process count and the device
    names. Statistics of every metric are over the lanes with status 0 and a finite value of
    that metric, `n` of them (`undefined`: status-0 lanes without one, e.g. an OLC that does
    not exist); exceedance probabilities are over the status-0 lanes that have a value, their
    denominator `n` stated, with Wilson 95 % intervals on that `n`. A threshold naming no
    column of `table` is a `ConfigError`."""
    status = table.column("status").to_numpy()
    ok = status == 0
    metrics = {}
    skip = {"sample", "status", *config.inputs}
    for name in table.column_names:
        if name in skip:
            continue
        values = table.column(name).to_numpy()[ok].astype(np.float64)
        stats = statistics(values)
        stats["undefined"] = int(values.size) - stats["n"]
        metrics[name] = stats
    exceedance = {}
    for name, limit in config.thresholds.items():
        if name not in table.column_names:
            raise ConfigError(
                f"thresholds.{name}: no such metric; metrics are "
                f"{', '.join(n for n in table.column_names if n not in skip)}"
            )
        values = table.column(name).to_numpy()[ok].astype(np.float64)
        exceedance[name] = exceedance_probability(values, limit)
    return {
        "samples": config.samples,
        "done": int(np.sum(ok)),
        "failed": int(np.sum(~ok)),
        "failed_by_status": {
            str(int(s)): int(np.sum(status == s)) for s in np.unique(status) if s != 0
        },
        "model": config.model,
        "sampler": config.sampler,
        "seed": config.seed,
        "inputs": {k: d.describe() for k, d in config.inputs.items()},
        "metrics": metrics,
        "exceedance": exceedance,
        "wall_time_s": wall_s,
        "computed_this_run": computed,
        "throughput_samples_per_s": computed / wall_s if wall_s > 0 else None,
        "chunk_size": chunk,
        "ensemble": ENSEMBLE,
        "processes": processes,
        "devices": devices,
        "versions": versions(),
    }


# ---- plots -------------------------------------------------------------------------------------


def plot_histogram(values: np.ndarray, label: str, ax=None):
    """Histogram of the finite `values` (x label `label`) into `ax` (a new figure's axes when
    None); returns the axes."""
    if ax is None:
        _, ax = figure(figsize=(5.5, 4.2))
    values = values[np.isfinite(values)]
    ax.hist(values, bins=min(80, max(10, int(np.sqrt(values.size)))), color="tab:blue")
    ax.set(xlabel=label, ylabel="samples", title="histogram")
    ax.grid(alpha=0.3)
    return ax


def plot_ecdf(values: np.ndarray, label: str, ax=None):
    """Empirical CDF of the finite `values` (x label `label`) into `ax` (a new figure's axes
    when None); returns the axes."""
    if ax is None:
        _, ax = figure(figsize=(5.5, 4.2))
    x = np.sort(values[np.isfinite(values)])
    ax.step(x, np.arange(1, x.size + 1) / x.size, where="post")
    ax.set(xlabel=label, ylabel="fraction of samples <= x", title="empirical CDF", ylim=(0, 1))
    ax.grid(alpha=0.3)
    return ax


def plot_deceleration_vs_speed(speed_kmh, deceleration_ms2, voltage, ax=None):
    """The occupant's peak deceleration [m/s^2, shown in g] against the impact speed [km/h],
    coloured by the MR voltage [V] (the first `SCATTER_POINTS` samples), with a colour bar,
    into `ax` (a new figure's axes when None); returns the axes."""
    if ax is None:
        _, ax = figure(figsize=(7, 4.5))
    shown = slice(None, SCATTER_POINTS)
    sc = ax.scatter(
        speed_kmh[shown],
        deceleration_ms2[shown] / G,
        c=voltage[shown],
        s=4,
        cmap="viridis",
        vmin=min(0.0, voltage.min()),
        vmax=max(2.5, voltage.max()),
    )
    ax.figure.colorbar(sc, ax=ax, label="MR voltage [V]")
    ax.set(
        xlabel="impact speed [km/h]",
        ylabel="occupant peak deceleration [g]",
        title="occupant peak deceleration against speed",
    )
    ax.grid(alpha=0.3)
    return ax


def _distribution(values: np.ndarray, label: str, path: Path, title: str) -> None:
    """Histogram beside ECDF of `values`, written to `path`."""
    fig, (ax1, ax2) = figure(1, 2, figsize=(11, 4.2))
    plot_histogram(values, label, ax1)
    plot_ecdf(values, label, ax2)
    fig.suptitle(title)
    save_figure(fig, path)


def plot_results(table, out: Path) -> list[Path]:
    """Write the three `PLOTS` of a run's results table (ok lanes with finite values only)
    into the folder `out`, each atomically; returns their paths (none when no sample
    finished)."""
    ok = table.column("status").to_numpy() == 0
    if not ok.any():
        return []
    col = {
        name: table.column(name).to_numpy()[ok]
        for name in ("deceleration_ms2_M4", "max_crush_m", "speed_kmh", "voltage")
    }
    paths = [out / name for name in PLOTS]
    n = int(ok.sum())
    _distribution(
        col["deceleration_ms2_M4"] / G,
        "occupant (M4) peak deceleration [g]",
        paths[0],
        f"occupant peak deceleration, {n:,} samples",
    )
    _distribution(
        col["max_crush_m"],
        "maximum dynamic crush (M3) [m]",
        paths[1],
        f"maximum dynamic crush, {n:,} samples",
    )
    fig, ax = figure(figsize=(7, 4.5))
    plot_deceleration_vs_speed(
        col["speed_kmh"], col["deceleration_ms2_M4"], col["voltage"], ax=ax
    )
    save_figure(fig, paths[2])
    return paths


def write_results(out: Path, table, summary: dict) -> None:
    """Write a finished run's outputs into the folder `out`, each atomically: the results
    `table` as `samples.parquet`, the plots, and last `summary` as `summary.json` (a
    `summary.json` means every other output is complete)."""
    atomic_write_table(out / "samples.parquet", table)
    plot_results(table, out)
    atomic_write_json(out / "summary.json", summary)
