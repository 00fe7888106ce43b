"""Benchmark suite of the batch engine: throughput and accuracy against scipy and naive diffrax.

    python benchmarks/engine.py            # full suite (by hand), writes benchmarks/RESULTS.md
    python benchmarks/engine.py --quick    # small sizes for CI, writes RESULTS-quick.md

Scenarios: proposed model, speeds uniform 20-100 km/h, voltages uniform 0-2.5 V (seeded).
Every method's worst peak error (displacements, decelerations and stage forces, relative) is
measured on the same reference scenarios against the independent scipy Radau reference of
`tests/reference.py` (rtol 1e-11). Throughputs exclude compilation, which is reported apart.
The 1- and 2-device figures come from child processes started with
XLA_FLAGS=--xla_force_host_platform_device_count=N (the flag must be set before JAX starts).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

KMH = 1 / 3.6
STAGES = ("bumper", "mr", "spring", "piston")


def scenarios(n, seed=0):
    import numpy as np

    # Two streams, so that the first n scenarios are the same whatever n is.
    speeds = np.random.default_rng([seed, 0]).uniform(20, 100, n) * KMH
    return speeds, np.random.default_rng([seed, 1]).uniform(0, 2.5, n)


def peak_vector(p: dict):
    import numpy as np

    return np.concatenate(
        [p["displacement_m"], p["deceleration_ms2"], [p["force_N"][s] for s in STAGES]]
    )


def worst_error(values, refs):
    import numpy as np

    return float(max(np.max(np.abs(v - r) / np.abs(r)) for v, r in zip(values, refs, strict=True)))


# ---- methods ----------------------------------------------------------------------------------


def engine_run(n: int, seed: int = 0, control_decelerations: bool = True):
    """jaxcrash.peaks on n scenarios: (seconds, compile seconds, peak vectors, steps)."""
    import jax
    import numpy as np

    import jaxcrash as jc

    speeds, volts = scenarios(n, seed)
    model = jc.ProposedModel()
    settings = jc.SolverSettings(deceleration_tolerance=1.0 if control_decelerations else None)
    t0 = time.perf_counter()
    p, stats = jc.peaks(model, speeds, volts, return_stats=True, settings=settings)
    jax.block_until_ready(p)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    p, stats = jc.peaks(model, speeds, volts, return_stats=True, settings=settings)
    jax.block_until_ready(p)
    seconds = time.perf_counter() - t0
    d = p.to_dict()
    vectors = [
        peak_vector(
            {
                k: (d[k][i] if k != "force_N" else {s: d[k][s][i] for s in STAGES})
                for k in ("displacement_m", "deceleration_ms2", "force_N")
            }
        )
        for i in range(min(n, 200))
    ]
    return seconds, first - seconds, np.asarray(vectors), float(np.mean(stats["num_steps"]))


def scipy_run(method, speeds, volts, rtol=1e-6, atol=1e-8):
    """scipy solve_ivp one scenario at a time; peaks from the solver's own steps."""
    import numpy as np
    from scipy.integrate import solve_ivp

    import reference as R

    veh, mr, ab = R.resolve_params(None)
    sols = []
    t0 = time.perf_counter()
    for s, v in zip(speeds, volts, strict=True):
        y0 = np.zeros(11)
        y0[4:8] = s
        sols.append(
            solve_ivp(
                lambda t, y, v=v: R._proposed_rhs(t, y, v, veh, mr, ab)[:11],
                (0.0, 0.3),
                y0,
                method=method,
                rtol=rtol,
                atol=atol,
            )
        )
    seconds = time.perf_counter() - t0
    vectors = []
    for sol, v in zip(sols, volts, strict=True):
        parts = R._proposed_parts(sol.y, v, veh, mr, ab)
        dec = [np.max(-a) for a in parts["acc"]]
        forces = [np.max(np.abs(parts["forces"][s])) for s in STAGES]
        vectors.append(np.concatenate([sol.y[:4].max(axis=1), dec, forces]))
    return seconds, np.asarray(vectors)


def naive_run(solver_name, speeds, volts, rtol, atol):
    """jit(vmap(diffeqsolve)) of the model's vector field, peaks from SaveAt(ts) on 301 points."""
    import diffrax as dfx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxcrash as jc

    model = jc.ProposedModel()
    solver = {"Tsit5": dfx.Tsit5(), "Kvaerno5": dfx.Kvaerno5()}[solver_name]
    ts = jnp.linspace(0.0, 0.3, 301)

    def one(s, v):
        sol = dfx.diffeqsolve(
            dfx.ODETerm(lambda t, y, a: model.vector_field(t, y, v)),
            solver,
            0.0,
            0.3,
            None,
            model.initial_state(s, v),
            saveat=dfx.SaveAt(ts=ts),
            stepsize_controller=dfx.PIDController(rtol=rtol, atol=atol),
            max_steps=100_000,
        )
        acc = jax.vmap(lambda y: model.accelerations(y, v))(sol.ys)
        forces = jax.vmap(lambda y: jnp.stack([model.stage_forces(y, v)[k] for k in STAGES]))(
            sol.ys
        )
        return jnp.concatenate([sol.ys[:, :4].max(0), (-acc).max(0), jnp.abs(forces).max(0)])

    fn = jax.jit(jax.vmap(one))
    s, v = jnp.asarray(speeds), jnp.asarray(volts)
    jax.block_until_ready(fn(s, v))
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(s, v))
    return time.perf_counter() - t0, np.asarray(out)


def references(n_ref, seed=0):
    import reference as R

    speeds, volts = scenarios(n_ref, seed)
    return [
        peak_vector(R.solve_reference("proposed", s, v, 0.3))
        for s, v in zip(speeds, volts, strict=True)
    ]


# ---- child process for the device counts -------------------------------------------------------


def child(n: int, control: bool):
    seconds, compile_s, vectors, steps = engine_run(n, control_decelerations=control)
    import jax

    json.dump(
        {
            "devices": jax.local_device_count(),
            "seconds": seconds,
            "compile_s": compile_s,
            "steps": steps,
            "vectors": vectors.tolist(),
        },
        sys.stdout,
    )


def engine_in_child(n: int, devices: int, control: bool) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    cmd = [sys.executable, __file__, "--child", str(n)] + ([] if control else ["--fast"])
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def machine() -> str:
    import diffrax
    import jax

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores; Python {platform.python_version()}, "
        f"jax {jax.__version__}, diffrax {diffrax.__version__}, numpy float64"
    )


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--child", type=int)
    parser.add_argument("--fast", action="store_true")
    args = parser.parse_args()
    if args.child:
        child(args.child, not args.fast)
        return
    import numpy as np

    quick = args.quick
    n_engine = 2_000 if quick else 20_000
    n_ref = 8 if quick else 40
    n_lsoda, n_radau, n_naive = (8, 4, 64) if quick else (200, 40, 500)

    refs = references(n_ref)
    speeds, volts = scenarios(max(n_ref, n_lsoda, n_radau, n_naive))
    rows = []
    lsoda_s, lsoda_v = scipy_run("LSODA", speeds[:n_lsoda], volts[:n_lsoda])
    lsoda_rate = n_lsoda / lsoda_s
    rows.append(
        (
            "scipy LSODA rtol 1e-6, one at a time",
            lsoda_rate,
            worst_error(lsoda_v[:n_ref], refs),
            n_lsoda,
        )
    )
    radau_s, radau_v = scipy_run("Radau", speeds[:n_radau], volts[:n_radau])
    rows.append(
        (
            "scipy Radau rtol 1e-6, one at a time",
            n_radau / radau_s,
            worst_error(radau_v[: min(n_ref, n_radau)], refs[: min(n_ref, n_radau)]),
            n_radau,
        )
    )
    for name, rtol in (("Kvaerno5", 1e-6), ("Tsit5", 1e-6)):
        s, v = naive_run(name, speeds[:n_naive], volts[:n_naive], rtol, rtol * 1e-2)
        rows.append(
            (
                f"naive jit(vmap(diffeqsolve)) {name} rtol {rtol:g}, SaveAt 301 ts",
                n_naive / s,
                worst_error(v[:n_ref], refs),
                n_naive,
            )
        )
    engines = {}
    for control, label in ((True, "default"), (False, "deceleration_tolerance=None")):
        for d in (1, 2):
            r = engines[(label, d)] = engine_in_child(n_engine, d, control)
            rows.append(
                (
                    f"jaxcrash.peaks engine ({label}), {d} device{'s' if d > 1 else ''}",
                    n_engine / r["seconds"],
                    worst_error(np.asarray(r["vectors"])[:n_ref], refs),
                    n_engine,
                )
            )

    lines = [
        "# Batch engine benchmark" + (" (quick mode)" if quick else ""),
        "",
        f"Machine: {machine()}.",
        f"Command: `python benchmarks/engine.py{' --quick' if quick else ''}`.",
        "",
        "Proposed model, 0.3 s crash, speeds uniform 20-100 km/h, voltages uniform 0-2.5 V. "
        f"Worst peak error: relative, over displacements, decelerations and stage forces of the "
        f"first {n_ref} scenarios, against scipy Radau at rtol 1e-11 (`tests/reference.py`). "
        "Throughput excludes compilation.",
        "",
        "| method | scenarios | simulations / s | worst peak error | ratio to LSODA |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, rate, err, n in rows:
        lines.append(f"| {name} | {n:,} | {rate:,.0f} | {err:.1e} | {rate / lsoda_rate:.1f}x |")
    lines += [
        "",
        "| engine | compile + first call overhead [s] | mean steps per ensemble |",
        "|---|---:|---:|",
    ]
    for (label, d), r in engines.items():
        lines.append(f"| {label}, {d} device(s) | {r['compile_s']:.1f} | {r['steps']:.0f} |")
    speedup = engines[("default", 1)]["seconds"] / engines[("default", 2)]["seconds"]
    lines += ["", f"2-device speed-up (default settings): {speedup:.2f}x.", ""]
    out = HERE / ("RESULTS-quick.md" if quick else "RESULTS.md")
    out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
