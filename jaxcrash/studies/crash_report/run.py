"""`jaxcrash report`: one scenario's crash report: Markdown, JSON and PNG plots of the
kinematics, the stage forces and the energy breakdown over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._engine.api import peaks_and_crash_metrics, simulate
from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES, CRASH_METRIC_UNITS, UNDEFINED_REASONS, G
from jaxcrash._output import atomic_savefig, atomic_write_json, atomic_write_text, check_out_folder
from jaxcrash.studies.crash_report.kinematics import plot_kinematics

KMH = 1.0 / 3.6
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


def _plot_forces(trajectory, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    t = np.asarray(trajectory.t)
    for stage, force in trajectory.force_N.items():
        ax.plot(t, np.asarray(force) / 1e3, label=stage)
    ax.set(xlabel="time [s]", ylabel="force of one absorber system [kN]", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _plot_energy(trajectory, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(trajectory.t)
    groups = energy_groups(trajectory)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.stackplot(t, *[g / 1e3 for g in groups.values()], labels=list(groups))
    ax.set(xlabel="time [s]", ylabel="energy [kJ]", title=title, xlim=(t[0], t[-1]))
    ax.legend(loc="center right", fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def crash_report(
    model, speed_kmh: float, voltage: float, out, t_end: float = 0.3, preenergised: bool = False
) -> list[Path]:
    """Write `report.md`, `report.json`, `kinematics.png`, `forces.png` and `energy.png`
    for one crash into `out` (each atomically, report.md last); returns the paths. The folder
    is created only once the crash is simulated (a rejected input leaves none)."""
    out = check_out_folder(out)
    speed = speed_kmh * KMH
    options = {"t_end": t_end, "preenergised": preenergised}
    p, metrics = peaks_and_crash_metrics(model, speed, voltage, **options)
    trajectory = simulate(model, speed, voltage, n_points=1501, **options)
    scenario = {
        "model": model.name,
        "speed_kmh": speed_kmh,
        "voltage": voltage if model.name == "proposed" else None,
        "t_end_s": t_end,
        "preenergised": preenergised,
    }
    final = {label: float(e[-1]) for label, e in energy_groups(trajectory).items()}
    ke0 = float(trajectory.initial_kinetic_energy_J)
    document = {
        "scenario": scenario,
        "peaks": p.to_dict(),
        "crash_metrics": metrics.to_dict(),
        "energy_J_at_t_end": final,
        "initial_kinetic_energy_J": ke0,
    }
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "report.json"
    atomic_write_json(json_path, document)  # strict JSON: undefined metrics as null
    title = f"{model.name} model, {speed_kmh:g} km/h" + (
        f", {voltage:g} V" if model.name == "proposed" else ""
    )
    paths = [out / "kinematics.png", out / "forces.png", out / "energy.png"]
    plot_kinematics(trajectory, str(paths[0]), title=title)
    _plot_forces(trajectory, paths[1], f"stage forces: {title}")
    _plot_energy(trajectory, paths[2], f"where the energy goes: {title}")
    md_path = out / "report.md"
    atomic_write_text(md_path, _markdown(title, document, paths))
    return [md_path, json_path, *paths]


def _markdown(title: str, doc: dict, plots: list[Path]) -> str:
    p, m = doc["peaks"], doc["crash_metrics"]
    lines = [
        f"# Crash report: {title}",
        "",
        "## Peak responses",
        "",
        "| mass | peak displacement [m] | at [s] | peak deceleration [m/s^2] | [g] | at [s] |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    names = ("M1 front structure", "M2 engine", "M3 body", "M4 occupant cabin")
    for i, name in enumerate(names):
        lines.append(
            f"| {name} | {p['displacement_m'][i]:.4f} | {p['displacement_time_s'][i]:.4f} "
            f"| {p['deceleration_ms2'][i]:.1f} | {p['deceleration_ms2'][i] / G:.1f} "
            f"| {p['deceleration_time_s'][i]:.4f} |"
        )
    lines += ["", "| stage (one absorber system) | peak force [kN] | at [s] |", "|---|---:|---:|"]
    for stage, force in p["force_N"].items():
        lines.append(f"| {stage} | {force / 1e3:.3f} | {p['force_time_s'][stage]:.4f} |")
    if "mr_energy_paper_J" in p:
        lines += [
            "",
            (
                f"MR energy, the paper's definition: {p['mr_energy_paper_J'] / 1e3:.3f} kJ; "
                f"net work done on one absorber: {p['mr_work_J']:.1f} J."
            ),
        ]
    lines += [
        "",
        "## Crash-engineering metrics (vehicle body = M3, occupant = M4)",
        "",
        "| metric | value | unit |",
        "|---|---:|---|",
    ]
    for name in CRASH_METRIC_NAMES:
        value = m[name]
        if value is None or not np.isfinite(value):  # undefined for this crash (NaN)
            reason = UNDEFINED_REASONS.get(name, "not finite")
            lines.append(f"| {name} | undefined ({reason}) | {CRASH_METRIC_UNITS[name]} |")
            continue
        extra = f" ({value / G:.1f} g)" if name in ("olc_ms2", "occupant_clip3ms_ms2") else ""
        lines.append(f"| {name} | {value:.4g}{extra} | {CRASH_METRIC_UNITS[name]} |")
    ke0 = doc["initial_kinetic_energy_J"]
    lines += [
        "",
        f"## Energy at t_end (initial kinetic energy {ke0 / 1e3:.2f} kJ)",
        "",
        "| element | energy [kJ] | share [%] |",
        "|---|---:|---:|",
    ]
    for label, energy in doc["energy_J_at_t_end"].items():
        lines.append(f"| {label} | {energy / 1e3:.3f} | {100 * energy / ke0:.2f} |")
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
