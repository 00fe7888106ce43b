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
import dataclasses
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
GRADIENT_ROUNDS = 5  # rounds of the gradient timings (best of them reported)
STARTUP_CALL = ("simulate", "--model", "proposed", "--speed-kmh", "35", "--voltage", "2.5")
STAGES = ("bumper", "mr", "spring", "piston")
# Peaks on the dense output's cubic, with no deceleration control (`SolverSettings`).
DENSE = {"peak_interpolation": "dense", "deceleration_tolerance": None}
# The engine's largest automatic ensemble (`jaxcrash.SolverSettings`, `chunk_size`: "ensembles
# of at most 4,096 lanes") and the smallest ensemble the default `jaxcrash.StoredStepsAdjoint`
# takes (its `from_lanes`, default 1,024): documented values, stated here because the benchmark
# uses only the package's public names.
MAX_ENSEMBLE = 4_096
STORED_FROM_LANES = 1_024


def plural(n: int, word: str) -> str:
    return f"{n:,} {word}{'' if n == 1 else 's'}"


def settings_label(settings: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in settings.items())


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


def ensemble_layout(lanes: int, chunk_size: int | None, devices: int) -> tuple[int, int]:
    """(lanes per ensemble, devices used) of a batch of `lanes`, as `jaxcrash.SolverSettings`
    documents `chunk_size`: None spreads the batch evenly over the devices in equal ensembles
    of at most `MAX_ENSEMBLE` lanes; a size fixes them."""
    if chunk_size is None:
        rounds = -(-lanes // (devices * MAX_ENSEMBLE))
        chunk_size = -(-lanes // (devices * rounds))
    size = min(chunk_size, lanes)
    return size, min(devices, -(-lanes // size))


def engine_run(n: int, seed: int = 0, settings: dict | None = None, warm: int | None = None):
    """jaxcrash.peaks on n scenarios: (seconds, compile seconds, peak vectors of the first 200,
    steps).

    The first call compiles, on n scenarios or, with `warm`, on as few as give the same
    ensemble shape (one ensemble per device: `warm` only says that a smaller batch will do)."""
    import jax
    import numpy as np

    import jaxcrash as jc

    speeds, volts = scenarios(n, seed)
    model = jc.ProposedModel()
    solver_settings = jc.SolverSettings(**(settings or {}))
    if warm is not None:
        size, used = ensemble_layout(n, solver_settings.chunk_size, jax.local_device_count())
        warm = min(n, size * used)
    else:
        warm = n
    t0 = time.perf_counter()
    p = jc.peaks(model, speeds[:warm], volts[:warm], settings=solver_settings)
    jax.block_until_ready(p)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    p, stats = jc.peaks(model, speeds, volts, return_stats=True, settings=solver_settings)
    jax.block_until_ready(p)
    seconds = time.perf_counter() - t0
    k = min(n, 200)
    d = jax.tree.map(lambda leaf: leaf[:k], p).to_dict()
    vectors = [
        peak_vector(
            {
                k: (d[k][i] if k != "force_N" else {s: d[k][s][i] for s in STAGES})
                for k in ("displacement_m", "deceleration_ms2", "force_N")
            }
        )
        for i in range(k)
    ]
    compile_s = first - seconds * warm / n
    return seconds, compile_s, np.asarray(vectors), float(np.mean(stats["num_steps"]))


def scipy_run(method, speeds, volts, rtol=1e-6, atol=1e-8):
    """scipy solve_ivp one scenario at a time; peaks from the solver's own steps."""
    import numpy as np
    import reference as R
    from scipy.integrate import solve_ivp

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


# ---- child processes (the device count is fixed when JAX starts) ------------------------------


def child(spec: dict):
    import resource

    import jax

    kind = spec.get("kind", "engine")
    if kind == "gradients":
        out = gradient_costs(spec["n"], spec.get("jacobian", True), spec.get("settings"))
    else:
        seconds, compile_s, vectors, steps = engine_run(
            spec["n"], settings=spec.get("settings"), warm=spec.get("warm")
        )
        out = {"seconds": seconds, "compile_s": compile_s, "steps": steps}
        out["vectors"] = vectors.tolist()
        if spec.get("lsoda"):  # the baseline again, in this process, right after the engine
            speeds, volts = scenarios(spec["lsoda"])
            out["lsoda_rate"] = spec["lsoda"] / scipy_run("LSODA", speeds, volts)[0]
    out["devices"] = jax.local_device_count()
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    json.dump(out, sys.stdout)


def in_child(spec: dict, devices: int) -> dict:
    env = dict(
        os.environ,
        XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
        JAXCRASH_HOST_DEVICES=str(devices),
        JAXCRASH_CACHE="0",  # compile times cold, and compilation's memory in the peak RSS
    )
    cmd = [sys.executable, __file__, "--child", json.dumps(spec)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


# ---- gradients ----------------------------------------------------------------------------------


def gradient_costs(n: int, jacobian: bool = True, settings: dict | None = None) -> dict:
    """Reverse-mode gradient of the batch mean of the occupant's peak deceleration with
    respect to every model parameter, and (`jacobian`) the forward-mode Jacobian of all peaks
    with respect to every parameter, each against the forward pass on the same n scenarios
    (`settings`: `SolverSettings` keywords of both; default settings if None)."""
    import diffrax as dfx
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxcrash as jc

    speeds, volts = (jnp.asarray(a) for a in scenarios(n))
    model = jc.ProposedModel()

    chosen = jc.SolverSettings(**(settings or {}))

    def mean_peak_with(solver_settings):
        def mean_peak(m):
            peaks = jc.peaks(m, speeds, volts, settings=solver_settings)
            return jnp.mean(peaks.deceleration_ms2[:, 3])

        return mean_peak

    mean_peak = mean_peak_with(chosen)

    forward_settings = dataclasses.replace(chosen, adjoint=dfx.ForwardMode())
    # every differentiable parameter (the MR voltage range is a static setting)
    names = [k for k, v in model.params().items() if eqx.is_array(v)]
    values = jnp.asarray([float(model.params()[k]) for k in names])

    def all_peaks(theta):
        m = model.with_params(dict(zip(names, theta, strict=True)))
        p = jc.peaks(m, speeds, volts, settings=forward_settings)
        forces = jnp.stack([p.force_N[s] for s in STAGES], axis=-1)
        return jnp.concatenate([p.displacement_m, p.deceleration_ms2, forces], axis=-1)

    checkpointed = dataclasses.replace(chosen, adjoint=dfx.RecursiveCheckpointAdjoint())
    mean_peak_checkpointed = mean_peak_with(checkpointed)

    calls = {
        "forward": (eqx.filter_jit(mean_peak), model),
        "reverse": (eqx.filter_jit(eqx.filter_grad(mean_peak)), model),
        # diffrax's own reverse pass of the same steps, the reference of the engine's adjoint
        "reverse_checkpointed": (eqx.filter_jit(eqx.filter_grad(mean_peak_checkpointed)), model),
    }
    if jacobian:
        calls["jacfwd"] = (jax.jit(jax.jacfwd(all_peaks)), values)
    first, times, results = {}, {k: [] for k in calls}, {}
    for key, (fn, arg) in calls.items():
        t0 = time.perf_counter()
        results[key] = jax.block_until_ready(fn(arg))
        first[key] = time.perf_counter() - t0
    # largest difference between the two reverse passes, relative to the largest derivative
    ours = np.asarray([float(results["reverse"].params()[k]) for k in names])
    theirs = np.asarray([float(results["reverse_checkpointed"].params()[k]) for k in names])
    agreement = float(np.max(np.abs(ours - theirs)) / np.max(np.abs(theirs)))
    # The calls in turn, round after round: a slow phase of the machine then slows each of
    # them alike, and the ratio of one round compares calls made seconds apart.
    for _ in range(GRADIENT_ROUNDS):
        for key, (fn, arg) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(arg))
            times[key].append(time.perf_counter() - t0)
    best = {key: min(t) for key, t in times.items()}
    fwd, rev, jac = best["forward"], best["reverse"], best.get("jacfwd")
    round_ratios = [r / f for r, f in zip(times["reverse"], times["forward"], strict=True)]
    return {
        "n": n,
        "settings": settings or {},
        "parameters": len(names),
        "peaks": 12,
        "forward_s": fwd,
        "reverse_s": rev,
        "jacfwd_s": jac,
        "reverse_checkpointed_s": best["reverse_checkpointed"],
        "stored_from_lanes": STORED_FROM_LANES,
        "gradient_agreement": agreement,
        "round_ratios": round_ratios,
        "compile_s": {key: first[key] - best[key] for key in first},
    }


# ---- start-up of the command line ----------------------------------------------------------------


def cli_startup(rounds: int = 3) -> dict:
    """Wall times [s] of `jaxcrash simulate` in a new process, `rounds` rounds of: cold (an
    empty cache folder: traced, its programs stored, XLA's compilation kept in JAX's cache),
    cached (the same folder again: the stored programs read back, their compilation from JAX's
    cache), and with the cache turned off (traced and compiled); and of `import jaxcrash`. The
    cases are taken in turn, so that a slow phase of the machine does not fall on one case
    only. {case: [seconds per round]}. (The program store against JAX's cache alone:
    `benchmarks/startup.py`.)"""
    import tempfile

    exe = Path(sys.executable).with_name("jaxcrash")
    cmd = [str(exe), *STARTUP_CALL]
    out: dict[str, list[float]] = {}

    def timed(label, args, env):
        t0 = time.perf_counter()
        subprocess.run(args, env=env, check=True, capture_output=True)
        out.setdefault(label, []).append(time.perf_counter() - t0)

    for _ in range(rounds):
        with tempfile.TemporaryDirectory() as cache:
            for label, value in (("cold (empty cache)", cache), ("cached", cache)):
                timed(label, cmd, dict(os.environ, JAXCRASH_CACHE=value))
        timed("cache off", cmd, dict(os.environ, JAXCRASH_CACHE="0"))
        timed("import jaxcrash", [sys.executable, "-c", "import jaxcrash"], dict(os.environ))
    return out


# ---- FLOPs -------------------------------------------------------------------------------------


def flops_per_lane_step(lanes: int = MAX_ENSEMBLE) -> float:
    """XLA's count of the floating-point operations per lane of one ensemble's peak solve of
    `lanes` lanes (`jaxcrash.peaks` compiled inside `jax.jit`, one ensemble), from the
    compiled call's cost analysis. XLA counts a loop's body once, so this is one pass through
    the solve's loop (a step of the solver and the peak tracker, the step-size control) and
    the solve's setup: at least the work of one step."""
    import jax
    import jax.numpy as jnp

    import jaxcrash as jc

    speeds, volts = (jnp.asarray(a) for a in scenarios(lanes))
    model = jc.ProposedModel()
    settings = jc.SolverSettings(chunk_size=lanes)  # one ensemble of all the lanes
    solve = jax.jit(lambda s, v: jc.peaks(model, s, v, settings=settings))
    cost = solve.lower(speeds, volts).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"]) / lanes


def cpu_mhz() -> float:
    """The CPU clock [MHz] the kernel reports (first core), or 2,500 if unknown."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                return float(line.split(":", 1)[1])
    except (OSError, ValueError):
        pass
    return 2500.0


def float64_flops_per_cycle() -> tuple[int, str]:
    """Upper bound of one core's float64 FLOP per cycle from its vector extensions (Linux's
    CPU flags): two FMA units of the widest vectors it has."""
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    if "avx512f" in flags:
        return 32, "two AVX-512 FMA units"
    if {"avx2", "fma"} <= flags:
        return 16, "two 256-bit FMA units (AVX2)"
    return 4, "SSE2, one add and one multiply unit"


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


def plot_work_precision(points: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for label, series in points.items():
        series = sorted(series)
        ax.loglog(
            [1e3 * t for t, _ in series], [e for _, e in series], "o-", label=label, markersize=4
        )
    ax.axhline(1e-4, color="grey", linestyle="--", linewidth=1)
    ax.text(ax.get_xlim()[0], 1.15e-4, " 1e-4 accuracy bar", color="grey", fontsize=8)
    ax.set_xlabel("wall time per simulation [ms] (lower is faster)")
    ax.set_ylabel("worst relative peak error vs scipy Radau rtol 1e-11")
    ax.set_title("Work-precision: proposed model, 20-100 km/h, 0-2.5 V")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_batch_sizes(sizes, rates, rss, lsoda_rate, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    ax.loglog(sizes, rates, "o-", label="jaxcrash.peaks (default settings, 2 devices)")
    ax.axhline(lsoda_rate, color="C3", linestyle="--", label="scipy LSODA, one at a time")
    ax.set_xlabel("scenarios in the batch")
    ax.set_ylabel("simulations / s (compilation excluded)")
    ax.grid(True, which="both", alpha=0.3)
    right = ax.twinx()
    right.semilogx(sizes, rss, "s:", color="C2", label="peak RSS [MB] (right axis)")
    right.set_ylabel("peak resident memory of the process [MB]")
    right.set_ylim(0, max(2048, 1.1 * max(rss)))
    lines = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(lines[0] + more[0], lines[1] + more[1], fontsize=8, loc="lower right")
    ax.set_title("Throughput and memory against batch size")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def peer_section() -> list[str]:
    """The compiled CPU peer measured now, in a child process (`benchmarks/peer.py`, which
    also writes `RESULTS-peer.md`), as a section of RESULTS.md; a note where the peer's
    optional packages are not installed."""
    import importlib.util

    header = ["## Against the compiled CPU peer (`benchmarks/peer.py`)", ""]
    if not all(importlib.util.find_spec(name) for name in ("numba", "numbalsoda")):
        return header + [
            "Not measured in this run: the peer's packages are not installed "
            "(`bash benchmarks/install_peer.sh`).",
            "",
        ]
    subprocess.run([sys.executable, str(HERE / "peer.py")], check=True, stdout=subprocess.DEVNULL)
    text = (HERE / "RESULTS-peer.md").read_text().splitlines()
    body = [line for line in text[1:] if not line.startswith("Generated by")]
    while body and not body[0].strip():  # the title's and the dropped line's blank lines
        body.pop(0)
    body.append("")
    return header + [
        line.replace("## At matched accuracy", "### At matched accuracy") for line in body
    ]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--child")
    args = parser.parse_args()
    if args.child:
        child(json.loads(args.child))
        return
    import numpy as np

    quick = args.quick
    n_engine = 2_000 if quick else 20_000
    n_ref = 8 if quick else 40
    n_lsoda, n_radau, n_naive = (8, 4, 64) if quick else (200, 40, 500)
    n_lsoda_child = 8 if quick else 100
    wp_lanes = 1_024 if quick else 8_192
    wp_rtols = (1e-5, 1e-6) if quick else (1e-5, 4e-6, 2e-6, 1e-6, 3e-7, 1e-7)
    batch_sizes = (1, 100, 2_000) if quick else (1, 10, 100, 1_000, 10_000, 100_000, 1_000_000)
    grad_lanes = 8 if quick else 256
    # reverse mode only: the gradient's cost per lane is lowest near 1,024 lanes, the forward
    # pass's falls up to the largest ensemble (4,096 lanes)
    grad_lanes_mid = 32 if quick else 1_024
    grad_lanes_large = 64 if quick else 4_096
    suffix = "-quick" if quick else ""

    refs = references(n_ref)
    speeds, volts = scenarios(max(n_ref, n_lsoda, n_radau, n_naive))
    rows, wp = [], {}

    def add(name, rate, err, n):
        rows.append((name, rate, err, n))

    lsoda_s, lsoda_v = scipy_run("LSODA", speeds[:n_lsoda], volts[:n_lsoda])
    lsoda_rate = n_lsoda / lsoda_s
    add(
        "scipy LSODA rtol 1e-6, one at a time",
        lsoda_rate,
        worst_error(lsoda_v[:n_ref], refs),
        n_lsoda,
    )
    wp["scipy LSODA (rtol 1e-4, 1e-6, 1e-8)"] = [(1 / lsoda_rate, rows[-1][2])]
    radau_s, radau_v = scipy_run("Radau", speeds[:n_radau], volts[:n_radau])
    k = min(n_ref, n_radau)
    add(
        "scipy Radau rtol 1e-6, one at a time",
        n_radau / radau_s,
        worst_error(radau_v[:k], refs[:k]),
        n_radau,
    )
    wp["scipy Radau (rtol 1e-4, 1e-6, 1e-8)"] = [(radau_s / n_radau, rows[-1][2])]
    for rtol in (1e-4, 1e-8):
        for method, n in (("LSODA", n_ref), ("Radau", min(n_ref, 20))):
            sec, vec = scipy_run(method, speeds[:n], volts[:n], rtol=rtol, atol=rtol * 1e-2)
            key = next(k for k in wp if k.startswith(f"scipy {method}"))
            wp[key].append((sec / n, worst_error(vec, refs[:n])))
    for name, rtol in (("Kvaerno5", 1e-6), ("Tsit5", 1e-6), ("Tsit5", 1e-8)):
        if quick and rtol == 1e-8:
            continue
        sec, vec = naive_run(name, speeds[:n_naive], volts[:n_naive], rtol, rtol * 1e-2)
        add(
            f"naive jit(vmap(diffeqsolve)) {name} rtol {rtol:g}, SaveAt 301 ts",
            n_naive / sec,
            worst_error(vec[:n_ref], refs),
            n_naive,
        )
        wp.setdefault(f"naive jit(vmap) {name}, peaks from 301 points", []).append(
            (sec / n_naive, rows[-1][2])
        )

    engines = {}
    configs = (
        ("default", {}, (1, 2)),
        ("deceleration_tolerance=30", {"deceleration_tolerance": 30.0}, (2,)),
        ("deceleration_tolerance=None", {"deceleration_tolerance": None}, (2,)),
        ("deceleration_tolerance=1", {"deceleration_tolerance": 1.0}, (2,)),
        (settings_label(DENSE), DENSE, (2,)),
    )
    for label, settings, device_counts in configs:
        for d in device_counts:
            spec = {"n": n_engine, "settings": settings, "lsoda": n_lsoda_child}
            r = engines[(label, d)] = in_child(spec, d)
            add(
                f"jaxcrash.peaks engine ({label}), {d} device{'s' if d > 1 else ''}",
                n_engine / r["seconds"],
                worst_error(np.asarray(r["vectors"])[:n_ref], refs),
                n_engine,
            )

    engine_wp = wp.setdefault(f"jaxcrash engine, {wp_lanes:,} lanes, 2 devices (rtol sweep)", [])
    for rtol in wp_rtols:
        r = in_child({"n": wp_lanes, "settings": {"rtol": rtol, "atol": rtol * 1e-2}}, 2)
        err = worst_error(np.asarray(r["vectors"])[:n_ref], refs)
        engine_wp.append((r["seconds"] / wp_lanes, err))
    plot_work_precision(wp, HERE / f"work-precision{suffix}.png")

    batch = []
    for n in batch_sizes:
        r = in_child({"n": n, "warm": True}, 2)
        batch.append((n, n / r["seconds"], r["peak_rss_mb"], r["seconds"]))
    plot_batch_sizes(
        [b[0] for b in batch],
        [b[1] for b in batch],
        [b[2] for b in batch],
        lsoda_rate,
        HERE / f"throughput-vs-batch{suffix}.png",
    )
    grads = in_child({"kind": "gradients", "n": grad_lanes}, 2)
    grads_mid = in_child({"kind": "gradients", "n": grad_lanes_mid, "jacobian": False}, 2)
    grads_large = in_child({"kind": "gradients", "n": grad_lanes_large, "jacobian": False}, 2)
    grads_dense = in_child(
        {"kind": "gradients", "n": grad_lanes, "jacobian": False, "settings": DENSE}, 2
    )
    startup = cli_startup(1 if quick else 3)
    flops = flops_per_lane_step()

    import jaxcrash as jc

    defaults = jc.SolverSettings()
    lines = [
        "# Batch engine benchmark" + (" (quick mode)" if quick else ""),
        "",
        f"Machine: {machine()}.",
        f"Command: `python benchmarks/engine.py{' --quick' if quick else ''}`.",
        "",
        (
            "Proposed model, 0.3 s crash, speeds uniform 20-100 km/h, voltages uniform 0-2.5 V. "
            "Worst peak error: relative, over displacements, decelerations and stage forces of "
            f"the first {n_ref} scenarios, against scipy Radau at rtol 1e-11 "
            "(`tests/reference.py`). "
            "Throughput excludes compilation. Default engine settings: "
            f"rtol {defaults.rtol:g}, atol {defaults.atol:g}, decelerations held to "
            f"{defaults.deceleration_tolerance:g}x the tolerances; the other rows change only "
            "what they name."
        ),
        "",
        "| method | scenarios | simulations / s | worst peak error | ratio to LSODA |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, rate, err, n in rows:
        lines.append(f"| {name} | {n:,} | {rate:,.0f} | {err:.1e} | {rate / lsoda_rate:.1f}x |")
    lines += [
        "",
        "| engine | compile + first call overhead [s] | mean steps per ensemble | peak RSS [MB] |",
        "|---|---:|---:|---:|",
    ]
    for (label, d), r in engines.items():
        lines.append(
            f"| {label}, {d} device(s) | {r['compile_s']:.1f} | {r['steps']:.0f} "
            f"| {r['peak_rss_mb']:.0f} |"
        )
    lines += [
        "",
        (
            f"The baseline again, in each engine's own process right after its timing (scipy "
            f"LSODA rtol 1e-6, {n_lsoda_child} scenarios one at a time): the ratio the engine "
            "issue's floor names. Between runs on this shared machine LSODA's rate varies by "
            "up to 1.5x, which moves the ratio to the main run's LSODA row by as much."
        ),
        "",
        "| engine | simulations / s | LSODA in the same process [simulations / s] | ratio |",
        "|---|---:|---:|---:|",
    ]
    for (label, d), r in engines.items():
        rate = n_engine / r["seconds"]
        lines.append(
            f"| {label}, {d} device(s) | {rate:,.0f} | {r['lsoda_rate']:,.0f} "
            f"| {rate / r['lsoda_rate']:.1f}x |"
        )
    speedup = engines[("default", 1)]["seconds"] / engines[("default", 2)]["seconds"]
    lines += ["", f"2-device speed-up (default settings): {speedup:.2f}x.", ""]
    lines += [
        f"## Work-precision (`work-precision{suffix}.png`)",
        "",
        "| method | time per simulation [ms] | worst peak error |",
        "|---|---:|---:|",
    ]
    for label, series in wp.items():
        for t, e in sorted(series):
            lines.append(f"| {label} | {1e3 * t:.3f} | {e:.1e} |")
    lines += [
        "",
        f"## Throughput against batch size (`throughput-vs-batch{suffix}.png`)",
        "",
        (
            "Default settings, 2 host devices, each size in a fresh process, compiled first on "
            "one ensemble per device of the shape the batch uses (at most 4,096 lanes)."
        ),
        "",
        "| scenarios | wall time [s] | simulations / s | ratio to LSODA | peak RSS [MB] |",
        "|---:|---:|---:|---:|---:|",
    ]
    for n, rate, rss, sec in batch:
        lines.append(f"| {n:,} | {sec:.2f} | {rate:,.0f} | {rate / lsoda_rate:.1f}x | {rss:.0f} |")
    g = grads
    lines += [
        "",
        "## Gradients",
        "",
        (
            f"All {g['parameters']} model parameters; every call is traced (`jax.jit`), so it "
            "runs on one device. After compilation the calls of a size are timed in turn, "
            f"{GRADIENT_ROUNDS} rounds; the wall time is the best round, the ratio that of the "
            'best times, and the column "in one round" gives the lowest and highest ratio of '
            "the gradient to the forward pass within a round."
        ),
        "",
        (
            "| scenarios | computation | wall time [s] | ratio to forward | in one round "
            "| compile [s] |"
        ),
        "|---:|---|---:|---:|---:|---:|",
    ]
    for g in (grads, grads_mid, grads_large, grads_dense):
        named = "" if not g["settings"] else f" ({settings_label(g['settings'])})"
        lines += [
            (
                f"| {g['n']:,} | forward{named}: batch mean of the occupant's peak deceleration "
                f"| {g['forward_s']:.3f} | 1.0x | | {g['compile_s']['forward']:.1f} |"
            ),
            (
                f"| {g['n']:,} | reverse-mode gradient of it (the default adjoint, "
                f"`StoredStepsAdjoint`; recursive checkpointing below "
                f"{g['stored_from_lanes']:,} lanes) "
                f"| {g['reverse_s']:.3f} | {g['reverse_s'] / g['forward_s']:.1f}x "
                f"| {min(g['round_ratios']):.1f}-{max(g['round_ratios']):.1f}x "
                f"| {g['compile_s']['reverse']:.1f} |"
            ),
            (
                f"| {g['n']:,} | the same with diffrax's recursive checkpointing (largest "
                f"difference {g['gradient_agreement']:.1e} of the largest derivative) "
                f"| {g['reverse_checkpointed_s']:.3f} "
                f"| {g['reverse_checkpointed_s'] / g['forward_s']:.1f}x | "
                f"| {g['compile_s']['reverse_checkpointed']:.1f} |"
            ),
        ]
        if g["jacfwd_s"] is not None:
            lines.append(
                f"| {g['n']:,} | forward-mode Jacobian: {g['peaks']} peaks x {g['parameters']} "
                f"parameters per scenario (`jax.jacfwd`, `diffrax.ForwardMode`) "
                f"| {g['jacfwd_s']:.3f} | {g['jacfwd_s'] / g['forward_s']:.1f}x | "
                f"| {g['compile_s']['jacfwd']:.1f} |"
            )
    rounds = plural(len(next(iter(startup.values()))), "round")
    command = " ".join(("jaxcrash", *STARTUP_CALL))
    lines += [
        "",
        "## Start-up of `jaxcrash simulate` (new process, wall time)",
        "",
        f"`{command}`, {rounds} with the cases in turn. Cold: an empty cache folder (the "
        "call traced, its programs stored, XLA's compilation kept in JAX's cache); cached: "
        "the same folder again (the stored programs read back, their compilation from JAX's "
        "cache); cache off: `JAXCRASH_CACHE=0` (traced and compiled). The program store "
        "against JAX's cache alone: `RESULTS-startup.md` (`python benchmarks/startup.py`).",
        "",
        "| case | median [s] | lowest-highest [s] |",
        "|---|---:|---:|",
    ]
    lines += [
        f"| {k} | {np.median(v):.2f} | {min(v):.2f}-{max(v):.2f} |" for k, v in startup.items()
    ]
    mhz = cpu_mhz()
    per_cycle, units = float64_flops_per_cycle()
    peak_gflops = per_cycle * mhz / 1e3
    per_step_ns = (
        1e9 / (n_engine / engines[("default", 1)]["seconds"]) / engines[("default", 1)]["steps"]
    )
    lines += [
        "",
        "## Arithmetic intensity",
        "",
        (
            f"XLA counts {flops:,.0f} floating-point operations per lane for one pass through "
            "the solve's loop (a step of the solver and the peak tracker, the step-size "
            "control) and the solve's setup, from the cost analysis of `jaxcrash.peaks` "
            f"compiled for one ensemble of {MAX_ENSEMBLE:,} lanes (XLA counts a loop's body "
            "once): at least one step's work. At the measured "
            f"{per_step_ns:,.0f} ns per lane-step on one device that is at most "
            f"{flops / per_step_ns:.2f} GFLOP/s; the float64 limit of one core is "
            f"{peak_gflops:.0f} GFLOP/s ({per_cycle} FLOP per cycle with {units} at "
            f"{mhz:,.0f} MHz), so the engine reaches at most "
            f"{100 * flops / per_step_ns / peak_gflops:.1f} % of it. It is bound by memory "
            "traffic between XLA's CPU kernels and their overhead, not by arithmetic "
            "(`README.md`)."
        ),
        "",
    ]
    if not quick:
        lines += peer_section()
    monte_carlo = HERE / "MONTECARLO.md"  # written by benchmarks/montecarlo.py
    if monte_carlo.exists() and not quick:
        lines += [monte_carlo.read_text()]
    out = HERE / f"RESULTS{suffix}.md"
    out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
