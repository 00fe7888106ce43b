"""Plots of a Monte Carlo run (matplotlib, PNG): histogram and ECDF of the occupant's peak
deceleration and of the crush, and the occupant's peak deceleration against speed coloured
by voltage."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._output import atomic_savefig

G = 9.80665


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _distribution(values: np.ndarray, label: str, path: Path, title: str) -> None:
    values = values[np.isfinite(values)]
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.hist(values, bins=min(80, max(10, int(np.sqrt(values.size)))), color="tab:blue")
    ax1.set(xlabel=label, ylabel="samples", title="histogram")
    x = np.sort(values)
    ax2.step(x, np.arange(1, x.size + 1) / x.size, where="post")
    ax2.set(xlabel=label, ylabel="fraction of samples <= x", title="empirical CDF", ylim=(0, 1))
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def plot_results(table, out: Path) -> list[Path]:
    """Write the three plots of a run's results table (ok lanes with finite values only) into
    `out`, each atomically; none when no sample finished."""
    ok = table.column("status").to_numpy() == 0
    if not ok.any():
        return []
    col = {
        name: table.column(name).to_numpy()[ok]
        for name in ("deceleration_ms2_M4", "max_crush_m", "speed_kmh", "voltage")
    }
    paths = [
        out / "occupant_deceleration.png",
        out / "crush.png",
        out / "deceleration_vs_speed.png",
    ]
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
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    shown = slice(None, 20_000)  # a scatter of more points says nothing more
    sc = ax.scatter(
        col["speed_kmh"][shown],
        col["deceleration_ms2_M4"][shown] / G,
        c=col["voltage"][shown],
        s=4,
        cmap="viridis",
        vmin=min(0.0, col["voltage"].min()),
        vmax=max(2.5, col["voltage"].max()),
    )
    fig.colorbar(sc, ax=ax, label="MR voltage [V]")
    ax.set(
        xlabel="impact speed [km/h]",
        ylabel="occupant peak deceleration [g]",
        title="occupant peak deceleration against speed",
    )
    ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_savefig(fig, paths[2], dpi=110)
    plt.close(fig)
    return paths
