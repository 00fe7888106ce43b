"""The paper's Figs. 11-19 redrawn from simulated time histories (matplotlib, PNG); nothing
is simulated here.

Each `figNN(histories, path)` draws one figure from a `PaperHistories` and writes it to `path`;
`FIGURES` maps the paper's figure numbers to them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._plotting import figure, save_figure


class PaperHistories:
    """Three batched `Trajectory`s: `base` (base model at the paper's speeds), `speeds`
    (proposed model at 2.5 V, same speeds) and `voltages` (proposed model at
    `voltage_speed_kmh`, every voltage), with the speeds [km/h] and voltages [V] they were run
    at."""

    def __init__(self, base, speeds, voltages, speeds_kmh, voltage_values, voltage_speed_kmh):
        self.base, self.speeds, self.voltages = base, speeds, voltages
        self.speeds_kmh, self.voltage_values = tuple(speeds_kmh), tuple(voltage_values)
        self.voltage_speed_kmh = voltage_speed_kmh


def _colours(n):
    from matplotlib import colormaps

    return [colormaps["viridis"](x) for x in np.linspace(0.0, 0.85, n)]


def _a(x):
    return np.asarray(x)


def mr_energy_paper_history(traj) -> np.ndarray:
    """The paper's MR energy of one absorber over time, the running integral of F_MR dx2 [J]
    (trapezoid rule on the saved grid)."""
    f, v2, t = _a(traj.force_N["mr"]), _a(traj.v)[..., 1], _a(traj.t)
    power = f * v2
    dt = np.diff(t, axis=-1)
    steps = 0.5 * (power[..., 1:] + power[..., :-1]) * dt
    return np.concatenate([np.zeros_like(power[..., :1]), np.cumsum(steps, axis=-1)], axis=-1)


def _save(fig, path: Path, title: str):
    fig.suptitle(title)
    save_figure(fig, path)


def fig11(h: PaperHistories, path: Path):
    """MRA inputs: its displacement (that of M2) after impact for every speed at 2.5 V, and
    the applied and filtered coil voltage at 35 km/h."""
    fig, (ax1, ax2) = figure(1, 2, figsize=(11, 4.2))
    for k, (s, c) in enumerate(zip(h.speeds_kmh, _colours(len(h.speeds_kmh)))):
        ax1.plot(_a(h.speeds.t)[k], _a(h.speeds.x)[k, :, 1], color=c, label=f"{s:g} km/h")
    ax1.set(xlabel="time [s]", ylabel="MRA displacement x2 [m]", title="a) displacement of MRA")
    ax1.legend(fontsize="small")
    for k, (v, c) in enumerate(zip(h.voltage_values, _colours(len(h.voltage_values)))):
        t = _a(h.voltages.t)[k]
        ax2.plot(t, np.full_like(t, v), color=c, ls="--", lw=1)
        ax2.plot(t, _a(h.voltages.u)[k], color=c, label=f"{v:g} V")
    ax2.set(
        xlabel="time [s]",
        ylabel="voltage [V]",
        xlim=(0, 0.08),
        title="b) applied (dashed) and coil voltage u",
    )
    ax2.legend(fontsize="small", ncol=2)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    _save(fig, path, "Fig. 11: inputs of the MR absorber (proposed model)")


def _kinematics(h: PaperHistories, masses, path: Path, title: str):
    fig, axes = figure(3, len(masses), figsize=(5.5 * len(masses), 10), squeeze=False)
    colours = _colours(len(h.speeds_kmh))
    rows = (
        ("x", "displacement [m]", 1.0),
        ("v", "velocity [m/s]", 1.0),
        ("a", "deceleration [m/s$^2$]", -1.0),
    )
    for col, mass in enumerate(masses):
        for r, (field, label, sign) in enumerate(rows):
            ax = axes[r, col]
            for k, (s, c) in enumerate(zip(h.speeds_kmh, colours)):
                ax.plot(
                    _a(h.base.t)[k],
                    sign * _a(getattr(h.base, field))[k, :, mass],
                    color=c,
                    ls="--",
                    lw=1,
                )
                ax.plot(
                    _a(h.speeds.t)[k],
                    sign * _a(getattr(h.speeds, field))[k, :, mass],
                    color=c,
                    label=f"{s:g} km/h",
                )
            ax.set(ylabel=label, title=f"M{mass + 1}")
            ax.grid(alpha=0.3)
        axes[-1, col].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize="small", title="solid: proposed 2.5 V\ndashed: base")
    _save(fig, path, title)


def fig12(h, path):
    _kinematics(h, (0, 1), path, "Fig. 12: kinematics of M1 and M2, base vs proposed")


def fig13(h, path):
    _kinematics(h, (2,), path, "Fig. 13: kinematics of M3 (vehicle body), base vs proposed")


def fig14(h, path):
    _kinematics(h, (3,), path, "Fig. 14: kinematics of M4 (occupant cabin), base vs proposed")


def _stage(h: PaperHistories, stage, mass, path: Path, title: str):
    fig, axes = figure(1, 3, figsize=(15, 4.2))
    tr = h.speeds
    for k, (s, c) in enumerate(zip(h.speeds_kmh, _colours(len(h.speeds_kmh)))):
        f = _a(tr.force_N[stage])[k] / 1e3
        axes[0].plot(_a(tr.t)[k], f, color=c, label=f"{s:g} km/h")
        axes[1].plot(_a(tr.x)[k, :, mass], f, color=c)
        axes[2].plot(_a(tr.v)[k, :, mass], f, color=c)
    axes[0].set(xlabel="time [s]", ylabel="force [kN]", title="a) force")
    axes[1].set(
        xlabel=f"displacement x{mass + 1} [m]",
        ylabel="force [kN]",
        title="b) force vs displacement",
    )
    axes[2].set(
        xlabel=f"velocity v{mass + 1} [m/s]", ylabel="force [kN]", title="c) force vs velocity"
    )
    axes[0].legend(fontsize="small")
    for ax in axes:
        ax.grid(alpha=0.3)
    _save(fig, path, title)


def fig15(h, path):
    _stage(h, "bumper", 0, path, "Fig. 15: bumper (stage 1), one absorber system, 2.5 V")


def fig16(h, path):
    _stage(h, "spring", 2, path, "Fig. 16: spring (stage 3), one absorber system, 2.5 V")


def fig17(h, path):
    _stage(
        h,
        "piston",
        3,
        path,
        "Fig. 17: piston-cylinder with shear plate (stage 4), one absorber system, 2.5 V",
    )


def _mra(tr, labels, path: Path, title: str):
    fig, axes = figure(2, 2, figsize=(11, 8))
    energy = mr_energy_paper_history(tr)
    for k, (label, c) in enumerate(zip(labels, _colours(len(labels)))):
        t, f = _a(tr.t)[k], _a(tr.force_N["mr"])[k] / 1e3
        axes[0, 0].plot(t, f, color=c, label=label)
        axes[0, 1].plot(t, energy[k] / 1e3, color=c)
        axes[1, 0].plot(_a(tr.x)[k, :, 1], f, color=c)
        axes[1, 1].plot(_a(tr.v)[k, :, 1], f, color=c)
    axes[0, 0].set(xlabel="time [s]", ylabel="damping force F_MR [kN]", title="a) damping force")
    axes[0, 1].set(
        xlabel="time [s]",
        ylabel="energy [kJ]",
        title="b) energy, paper's definition (integral of F_MR dx2)",
    )
    axes[1, 0].set(
        xlabel="MRA displacement x2 [m]", ylabel="F_MR [kN]", title="c) force vs displacement"
    )
    axes[1, 1].set(xlabel="MRA velocity v2 [m/s]", ylabel="F_MR [kN]", title="d) force vs velocity")
    axes[0, 0].legend(fontsize="small")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    _save(fig, path, title)


def fig18(h, path):
    _mra(
        h.speeds,
        [f"{s:g} km/h" for s in h.speeds_kmh],
        path,
        "Fig. 18: MR absorber (one of two) across speeds at 2.5 V",
    )


def fig19(h, path):
    _mra(
        h.voltages,
        [f"{v:g} V" for v in h.voltage_values],
        path,
        f"Fig. 19: MR absorber (one of two) across voltages at {h.voltage_speed_kmh:g} km/h",
    )


FIGURES = {
    11: fig11,
    12: fig12,
    13: fig13,
    14: fig14,
    15: fig15,
    16: fig16,
    17: fig17,
    18: fig18,
    19: fig19,
}
