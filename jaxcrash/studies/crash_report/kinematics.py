"""Plots of crash time histories (matplotlib, imported only where a plot is drawn)."""

from __future__ import annotations

import numpy as np

from jaxcrash._output import atomic_savefig

_LABELS = ("M1 front structure", "M2 engine", "M3 body", "M4 occupant cabin")


def plot_kinematics(trajectory, path: str, title: str = "") -> None:
    """Displacement [m], velocity [m/s] and deceleration [m/s^2] of the four masses vs time [s],
    one panel each, written to `path` (PNG). `trajectory` is one scenario's `Trajectory`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(trajectory.t)
    panels = (
        (np.asarray(trajectory.x), "displacement [m]"),
        (np.asarray(trajectory.v), "velocity [m/s]"),
        (-np.asarray(trajectory.a), "deceleration [m/s$^2$]"),
    )
    fig, axes = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    for ax, (data, label) in zip(axes, panels):
        for i, name in enumerate(_LABELS):
            ax.plot(t, data[:, i], label=name)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)
    plt.close(fig)
