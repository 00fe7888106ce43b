"""Design study: base car, the paper's four-stage design and optimised designs at 35-85 km/h.

Optimises (with `jaxcrash optimize`'s machinery) the absorber's k2, k3, c3 at 2.5 V; then the
same with one voltage per crash speed; a voltage-time schedule; and a state-feedback law; all
minimising the occupant's mean peak deceleration over 35, 48, 56, 64, 72 and 85 km/h with the
crush <= 1.30 m and the piston stroke <= 0.05 m. Every design is then re-simulated through the
peak engine (located peaks) every 5 km/h from 35 to 85 km/h.

    python experiments/optimize_design.py [--out optimize_design] [--quick]

Writes design_<mode>/ (each optimisation's outputs), comparison.csv, comparison.md and
comparison.png into --out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import jaxcrash as jc
from jaxcrash.studies.optimize import OptimizeConfig, optimize

KMH = 1.0 / 3.6  # [m/s] per [km/h]
ABSORBER = {f"absorber.{name}": {"low": 5e3, "high": 5e5} for name in ("k2", "k3", "c3")}
STUDIES = {
    "passive": {"voltage": {"mode": "fixed", "value": 2.5}},
    "per_speed": {"voltage": {"mode": "per_speed", "value": 2.5}},
    "schedule": {
        "voltage": {"mode": "schedule", "value": 2.5, "knots_s": [0.0, 0.01, 0.03, 0.06, 0.1, 0.2]}
    },
    "feedback": {"voltage": {"mode": "feedback", "value": 2.5}},
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="optimize_design")
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    speeds = [35, 48, 56, 64, 72, 85]
    steps = {"max_steps": 5, "outer": 1} if args.quick else {"max_steps": 20, "outer": 3}
    grid = np.arange(35.0, 86.0, 5.0)
    summaries = {}
    for mode, extra in STUDIES.items():
        raw = {
            "speeds": {"speed_kmh": speeds},
            "design": ABSORBER,
            "constraints": {"max_crush_m": 1.30, "piston_stroke_m": 0.05},
            "optimizer": {"method": "lbfgs", **steps},
            **extra,
        }
        config = OptimizeConfig(raw)
        summary = optimize(
            config,
            out / f"design_{mode}",
            progress=lambda m, mode=mode: print(f"{mode}: {m}", file=sys.stderr),
        )
        summaries[mode] = (config, summary)
        print(
            f"{mode}: objective {summary['objective_ratio']:.4f} of the paper's "
            f"({summary['improvement_pct']:.2f} % better), feasible {summary['feasible']}, "
            f"{summary['wall_time_s']:.0f} s, gradient/forward "
            f"{summary['gradient_to_forward']:.1f}",
            file=sys.stderr,
        )

    # Re-simulate every design on the fine speed grid with the peak engine.
    v = jnp.asarray(grid * KMH)
    table = {"speed_kmh": grid}
    table["base"] = np.asarray(jc.peaks(jc.BaseModel(), v).deceleration_ms2[:, 3])
    table["paper"] = np.asarray(jc.peaks(jc.ProposedModel(), v, 2.5).deceleration_ms2[:, 3])
    crush = {"base": np.asarray(jc.peaks(jc.BaseModel(), v).displacement_m[:, 2])}
    crush["paper"] = np.asarray(jc.peaks(jc.ProposedModel(), v, 2.5).displacement_m[:, 2])
    for mode, (config, summary) in summaries.items():
        model, voltages = config.build(jnp.asarray(summary["z"]))
        if config.voltage_mode == "per_speed":
            volts = np.interp(grid, config.speeds_kmh, np.asarray(voltages))
        else:
            volts = np.full(grid.shape, config.voltage)
        p = jc.peaks(model, v, jnp.asarray(volts))
        table[mode] = np.asarray(p.deceleration_ms2[:, 3])
        crush[mode] = np.asarray(p.displacement_m[:, 2])
    out.mkdir(parents=True, exist_ok=True)
    names = [k for k in table if k != "speed_kmh"]
    with open(out / "comparison.csv", "w") as fh:
        fh.write("speed_kmh," + ",".join(f"{n}_decel_M4_ms2,{n}_crush_m" for n in names) + "\n")
        fh.writelines(
            f"{s:g}," + ",".join(f"{table[n][i]:.6g},{crush[n][i]:.6g}" for n in names) + "\n"
            for i, s in enumerate(grid)
        )
    lines = [
        "# Occupant peak deceleration [m/s^2] (located peaks) by design",
        "",
        "| speed [km/h] | " + " | ".join(names) + " |",
        "|---:|" + "---:|" * len(names),
    ]
    for i, s in enumerate(grid):
        lines.append(f"| {s:g} | " + " | ".join(f"{table[n][i]:.1f}" for n in names) + " |")
    lines.append("| mean | " + " | ".join(f"{np.mean(table[n]):.1f}" for n in names) + " |")
    lines += [
        "",
        "| design | optimised variables | objective vs paper | feasible | wall [s] "
        "| gradient/forward |",
        "|---|---|---:|---|---:|---:|",
    ]
    for mode, (_, summary) in summaries.items():
        variables = ", ".join(f"{k} = {val:.4g}" for k, val in summary["optimised"].items())
        lines.append(
            f"| {mode} | {variables} | {summary['objective_ratio']:.4f} | {summary['feasible']} | "
            f"{summary['wall_time_s']:.0f} | {summary['gradient_to_forward']:.1f} |"
        )
    (out / "comparison.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    from matplotlib.figure import Figure  # no pyplot: no backend to select

    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for n in names:
        axes[0].plot(grid, table[n], "o-" if n in ("base", "paper") else "s--", label=n)
        axes[1].plot(grid, crush[n], "o-" if n in ("base", "paper") else "s--", label=n)
    axes[1].axhline(1.30, color="red", lw=1, label="crush limit")
    axes[0].set(xlabel="speed [km/h]", ylabel="occupant peak deceleration [m/s^2]")
    axes[1].set(xlabel="speed [km/h]", ylabel="max crush (M3) [m]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "comparison.png", dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
