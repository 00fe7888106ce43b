"""The files of one crash's report, from results already computed (nothing is simulated
here): `report.json` (scenario, peaks, crash metrics, energy at t_end), `kinematics.png`,
`forces.png`, `energy.png` and `report.md`; and the plots of a crash's time histories, which
`jaxcrash simulate --plot` draws too."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES, CRASH_METRIC_UNITS, UNDEFINED_REASONS
from jaxcrash._output import atomic_write_json, atomic_write_text, markdown_table
from jaxcrash._plotting import figure, save_figure
from jaxcrash._units import G

MASS_LABELS = ("M1 front structure", "M2 engine", "M3 body", "M4 occupant cabin")
# Cumulative energy of the whole vehicle by element (Trajectory.energy_J keys per group)
ENERGY_GROUPS = {
    "bumper (c, k)": ("bumper.c", "bumper.k"),
    "MR absorbers": ("mr.c0", "mr.c1", "mr.hysteretic", "mr.k0", "mr.k1"),
    "springs k2": ("spring.k2",),
    "piston-cylinders (c3, k3)": ("piston.c3", "piston.k3"),
    "vehicle links (c1b..c3b, k1b..k3b)": (
        "vehicle.c1b",
        "vehicle.c2b",
        "vehicle.c3b",
        "vehicle.k1b",
        "vehicle.k2b",
        "vehicle.k3b",
    ),
    "kinetic": ("kinetic",),
}


def energy_groups(trajectory) -> dict[str, np.ndarray]:
    """{element group: cumulative energy over time [J]} for one scenario (groups the model
    has)."""
    out = {}
    for label, keys in ENERGY_GROUPS.items():
        present = [k for k in keys if k in trajectory.energy_J]
        if present:
            out[label] = sum(np.asarray(trajectory.energy_J[k]) for k in present)
    return out


# ---- plots ---------------------------------------------------------------------------------


def plot_kinematics(trajectory, path, title: str = ""):
    """Displacement [m], velocity [m/s] and deceleration [m/s^2] of the four masses vs time [s],
    one panel each, written to `path` (the format from its suffix, e.g. PNG); returns the
    figure. `trajectory` is one scenario's `Trajectory`."""
    t = np.asarray(trajectory.t)
    panels = (
        (np.asarray(trajectory.x), "displacement [m]"),
        (np.asarray(trajectory.v), "velocity [m/s]"),
        (-np.asarray(trajectory.a), "deceleration [m/s$^2$]"),
    )
    fig, axes = figure(3, 1, figsize=(7, 9), sharex=True)
    for ax, (data, label) in zip(axes, panels):
        for i, name in enumerate(MASS_LABELS):
            ax.plot(t, data[:, i], label=name)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    save_figure(fig, path, dpi=120)
    return fig


def plot_forces(trajectory, path=None, title: str = "", *, ax=None):
    """The force of every stage of one absorber system [kN] vs time [s] of one scenario's
    `Trajectory`, drawn into `ax` (default: a new figure) and written to `path` where given;
    returns the figure."""
    if ax is None:
        fig, ax = figure(figsize=(7, 4.2))
    else:
        fig = ax.figure
    t = np.asarray(trajectory.t)
    for stage, force in trajectory.force_N.items():
        ax.plot(t, np.asarray(force) / 1e3, label=stage)
    ax.set(xlabel="time [s]", ylabel="force of one absorber system [kN]", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_energy(trajectory, path=None, title: str = "", *, ax=None):
    """The cumulative energy [kJ] of every element group (`energy_groups`), stacked, vs time
    [s] of one scenario's `Trajectory`, drawn into `ax` (default: a new figure) and written
    to `path` where given; returns the figure."""
    if ax is None:
        fig, ax = figure(figsize=(7, 4.2))
    else:
        fig = ax.figure
    t = np.asarray(trajectory.t)
    groups = energy_groups(trajectory)
    ax.stackplot(t, *[g / 1e3 for g in groups.values()], labels=list(groups))
    ax.set(xlabel="time [s]", ylabel="energy [kJ]", title=title, xlim=(t[0], t[-1]))
    ax.legend(loc="center right", fontsize="small")
    ax.grid(alpha=0.3)
    if path is not None:
        save_figure(fig, path)
    return fig


# ---- the report ----------------------------------------------------------------------------


def document(scenario: dict, peaks, metrics, trajectory) -> dict:
    """report.json's contents: the `scenario`, the `Peaks` and `CrashMetrics` of one crash
    as dicts, the energy of every element group at t_end [J] and the initial kinetic energy
    [J] of its `Trajectory`."""
    final = {label: float(e[-1]) for label, e in energy_groups(trajectory).items()}
    return {
        "scenario": scenario,
        "peaks": peaks.to_dict(),
        "crash_metrics": metrics.to_dict(),
        "energy_J_at_t_end": final,
        "initial_kinetic_energy_J": float(trajectory.initial_kinetic_energy_J),
    }


def title(scenario: dict) -> str:
    """The report's title: the model, the speed and (proposed model) the voltage."""
    text = f"{scenario['model']} model, {scenario['speed_kmh']:g} km/h"
    if scenario["model"] == "proposed":
        text += f", {scenario['voltage']:g} V"
    return text


def write_report(out: Path, scenario: dict, peaks, metrics, trajectory) -> list[Path]:
    """Write report.json, kinematics.png, forces.png, energy.png and report.md (last) into
    the folder `out` (created), each atomically; returns the paths, report.md first."""
    doc = document(scenario, peaks, metrics, trajectory)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "report.json"
    atomic_write_json(json_path, doc)  # strict JSON: undefined metrics as null
    name = title(scenario)
    paths = [out / "kinematics.png", out / "forces.png", out / "energy.png"]
    plot_kinematics(trajectory, paths[0], title=name)
    plot_forces(trajectory, paths[1], f"stage forces: {name}")
    plot_energy(trajectory, paths[2], f"where the energy goes: {name}")
    md_path = out / "report.md"
    atomic_write_text(md_path, markdown(name, doc, paths))
    return [md_path, json_path, *paths]


def markdown(heading: str, doc: dict, plots: list[Path]) -> str:
    """report.md under the title `heading`: the peaks, the crash metrics and the energy at
    t_end of `doc` (`document`), then the `plots`."""
    p, m = doc["peaks"], doc["crash_metrics"]
    lines = [f"# Crash report: {heading}", "", "## Peak responses", ""]
    rows = [
        (
            name,
            f"{p['displacement_m'][i]:.4f}",
            f"{p['displacement_time_s'][i]:.4f}",
            f"{p['deceleration_ms2'][i]:.1f}",
            f"{p['deceleration_ms2'][i] / G:.1f}",
            f"{p['deceleration_time_s'][i]:.4f}",
        )
        for i, name in enumerate(MASS_LABELS)
    ]
    columns = ("mass", "peak displacement [m]", "at [s]", "peak deceleration [m/s^2]", "[g]")
    lines += markdown_table((*columns, "at [s]"), rows, columns[1:])
    lines.append("")
    rows = [
        (stage, f"{force / 1e3:.3f}", f"{p['force_time_s'][stage]:.4f}")
        for stage, force in p["force_N"].items()
    ]
    columns = ("stage (one absorber system)", "peak force [kN]", "at [s]")
    lines += markdown_table(columns, rows, columns[1:])
    if "mr_energy_paper_J" in p:
        lines += [
            "",
            (
                f"MR energy, the paper's definition: {p['mr_energy_paper_J'] / 1e3:.3f} kJ; "
                f"net work done on one absorber: {p['mr_work_J']:.1f} J."
            ),
        ]
    lines += ["", "## Crash-engineering metrics (vehicle body = M3, occupant = M4)", ""]
    rows = []
    for name in CRASH_METRIC_NAMES:
        value = m[name]
        if value is None or not np.isfinite(value):  # undefined for this crash (NaN)
            reason = UNDEFINED_REASONS.get(name, "not finite")
            rows.append((name, f"undefined ({reason})", CRASH_METRIC_UNITS[name]))
            continue
        extra = f" ({value / G:.1f} g)" if name in ("olc_ms2", "occupant_clip3ms_ms2") else ""
        rows.append((name, f"{value:.4g}{extra}", CRASH_METRIC_UNITS[name]))
    lines += markdown_table(("metric", "value", "unit"), rows, ("value",))
    ke0 = doc["initial_kinetic_energy_J"]
    lines += ["", f"## Energy at t_end (initial kinetic energy {ke0 / 1e3:.2f} kJ)", ""]
    rows = [
        (label, f"{energy / 1e3:.3f}", f"{100 * energy / ke0:.2f}")
        for label, energy in doc["energy_J_at_t_end"].items()
    ]
    columns = ("element", "energy [kJ]", "share [%]")
    lines += markdown_table(columns, rows, columns[1:])
    lines += [
        "",
        (
            f"Energy-balance residual: {p['energy_balance_residual']:.1e} of the initial "
            "kinetic energy."
        ),
        "",
        "## Plots",
        "",
    ]
    lines += [f"![{path.stem}]({path.name})" for path in plots]
    return "\n".join(lines) + "\n"
