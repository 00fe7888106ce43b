"""Monte Carlo at scale: wall time, throughput and peak memory of `jaxcrash montecarlo`.

Runs the example study (`experiments/montecarlo_example.toml`: Sobol samples of speed
20-100 km/h and occupant mass, 2.5 V) through the command line in fresh processes:

- 1,000,000 samples on all local devices (peak RSS of the process, wall time);
- a smaller study on 1 host device, on 2 host devices, and as 2 processes of 1 device each
  over `jax.distributed` on 127.0.0.1 (the speed-ups);
- the price of the crash metrics: the same samples through `jaxcrash.peaks` (peaks only) and
  `jaxcrash.peaks_and_crash_metrics` (what the study runs) in ensembles of the study's size,
  timed in turn in one process, with the metrics' error against histories 0.05 ms apart.

Writes `benchmarks/MONTECARLO.md` (included in `RESULTS.md` by `benchmarks/engine.py`).

    python benchmarks/montecarlo.py [--samples 1000000] [--small 40000] [--compare 40000]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
EXAMPLE = HERE.parent / "experiments" / "montecarlo_example.toml"


def _config(folder: Path, samples: int) -> Path:
    text = EXAMPLE.read_text().replace("samples = 100000", f"samples = {samples}")
    path = folder / f"study-{samples}.toml"
    path.write_text(text)
    return path


def _env(devices: int) -> dict:
    return {
        **os.environ,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
        "JAXCRASH_HOST_DEVICES": str(devices),
        "JAXCRASH_CACHE": "0",
    }


def _command(config: Path, out: Path, extra=()) -> list[str]:
    return [
        sys.executable,
        "-m",
        "jaxcrash.cli",
        "montecarlo",
        "--config",
        str(config),
        "--out",
        str(out),
        *extra,
    ]


def steady_rate(out: Path, samples: int) -> float:
    """Samples per second after compilation: from the write times of the chunk files (the
    first chunk's includes compilation and is left out)."""
    times = sorted(p.stat().st_mtime for p in (out / "chunks").glob("chunk-*.parquet"))
    if len(times) < 3:
        return float("nan")
    per_chunk = samples / len(times)
    return per_chunk * (len(times) - 1) / (times[-1] - times[0])


def run_one(config: Path, out: Path, devices: int) -> dict:
    """One process; wall time and that process's peak RSS (from its own rusage)."""
    start = time.perf_counter()
    proc = subprocess.Popen(
        _command(config, out),
        env=_env(devices),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"jaxcrash montecarlo failed with exit code {proc.returncode}")
    summary = json.loads((out / "summary.json").read_text())
    return {
        "wall_s": wall,
        "peak_rss_mb": usage.ru_maxrss / 1024,
        "summary": summary,
        "steady": steady_rate(out, summary["samples"]),
    }


def run_two_processes(config: Path, out: Path) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.perf_counter()
    procs = [
        subprocess.Popen(
            _command(
                config,
                out,
                [
                    "--coordinator",
                    f"127.0.0.1:{port}",
                    "--num-processes",
                    "2",
                    "--process-id",
                    str(i),
                ],
            ),
            env=_env(1),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for i in range(2)
    ]
    for p in procs:
        if p.wait() != 0:
            raise RuntimeError("a process of the 2-process run failed")
    wall = time.perf_counter() - start
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "summary": summary, "steady": steady_rate(out, summary["samples"])}


def metrics_price(config_path: Path, rounds: int = 3, checked: int = 16) -> dict:
    """In this process (its devices as the environment sets them): samples per second of the
    study's samples through `peaks` and through `peaks_and_crash_metrics`, best of `rounds`
    taken in turn after compilation; the largest difference of their peaks; the worst
    relative error of the metrics of the first `checked` samples against `crash_metrics` on
    a grid 0.05 ms apart at tight tolerances (`tests/test_crash_metrics.py` checks the same
    bound against histories the steps land on)."""
    import jax
    import numpy as np

    import jaxcrash as jc
    from jaxcrash.studies.montecarlo import MonteCarloConfig
    from jaxcrash.studies.montecarlo.config import ENSEMBLE
    from jaxcrash.studies.montecarlo.run import build_inputs, draw_samples

    config = MonteCarloConfig.from_file(config_path)
    model, speeds, voltages = build_inputs(config, draw_samples(config))
    settings = jc.SolverSettings(chunk_size=ENSEMBLE)
    calls = {
        "peaks": lambda: jc.peaks(model, speeds, voltages, settings=settings),
        "peaks_and_crash_metrics": lambda: jc.peaks_and_crash_metrics(
            model, speeds, voltages, settings=settings
        ),
    }
    outputs = {name: jax.block_until_ready(call()) for name, call in calls.items()}
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(rounds):
        for name, call in calls.items():
            start = time.perf_counter()
            jax.block_until_ready(call())
            best[name] = min(best[name], time.perf_counter() - start)
    alone, (together, metrics) = outputs["peaks"], outputs["peaks_and_crash_metrics"]
    peak_difference = max(
        float(
            np.max(
                np.abs(np.asarray(a) - np.asarray(b)) / np.maximum(np.abs(np.asarray(b)), 1e-300)
            )
        )
        for a, b in zip(jax.tree.leaves(together), jax.tree.leaves(alone), strict=True)
        if np.issubdtype(np.asarray(b).dtype, np.floating)
    )
    head = jax.tree.map(  # the first samples' parameters (the per-sample (N,) leaves)
        lambda leaf: leaf[:checked] if np.ndim(leaf) == 1 else leaf, model
    )
    tight = jc.SolverSettings(rtol=1e-9, atol=1e-11)
    reference = jc.crash_metrics(
        head, speeds[:checked], voltages[:checked], n_points=6001, settings=tight
    )
    errors = []
    for name in jc.CrashMetrics.__dataclass_fields__:
        ours = np.asarray(getattr(metrics, name))[:checked]
        ref = np.asarray(getattr(reference, name))
        both = np.isfinite(ours) & np.isfinite(ref)
        errors.append(float(np.max(np.abs(ours[both] - ref[both]) / np.abs(ref[both]), initial=0)))
    n = len(speeds)
    return {
        "samples": n,
        "ensemble": ENSEMBLE,
        "devices": jax.device_count(),
        "rate": {name: n / t for name, t in best.items()},
        "peak_difference": peak_difference,
        "metric_error": max(errors),
        "checked": checked,
    }


def run_metrics_price(config: Path) -> dict:
    """`metrics_price` in a fresh process on every core as host devices."""
    devices = os.cpu_count() or 1
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]); import montecarlo; "
        "print(json.dumps(montecarlo.metrics_price(__import__('pathlib').Path(sys.argv[2]))))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(HERE), str(config)],
        env=_env(devices),
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--small", type=int, default=40_000)
    parser.add_argument("--compare", type=int, default=40_000)
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    from engine import machine  # the same machine line as RESULTS.md

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        big = run_one(_config(tmp, args.samples), tmp / "big", os.cpu_count() or 1)
        small = _config(tmp, args.small)
        one = run_one(small, tmp / "one", 1)
        two = run_one(small, tmp / "two", 2)
        procs = run_two_processes(small, tmp / "procs")
        price = run_metrics_price(_config(tmp, args.compare))
    s = big["summary"]
    lines = [
        "## Monte Carlo at scale (`python benchmarks/montecarlo.py`)",
        "",
        (
            f"Machine: {machine()}. The example study (`experiments/montecarlo_example.toml`: "
            "Sobol samples of speed 20-100 km/h and occupant mass, 2.5 V), peaks and crash "
            "metrics of every sample, through `jaxcrash montecarlo` in a fresh process (wall time "
            "includes start-up and compilation; compilation cache off)."
        ),
        "",
        (
            "| run | samples | wall time [s] | samples / s (wall) "
            "| samples / s (after compilation) | peak RSS [MB] |"
        ),
        "|---|---:|---:|---:|---:|---:|",
    ]
    rows = (
        (f"all {os.cpu_count()} host devices", args.samples, big),
        ("1 host device", args.small, one),
        ("2 host devices", args.small, two),
        ("2 processes x 1 device (jax.distributed, 127.0.0.1)", args.small, procs),
    )
    for label, n, r in rows:
        rss = f"{r['peak_rss_mb']:.0f}" if "peak_rss_mb" in r else ""
        lines.append(
            f"| {label} | {n:,} | {r['wall_s']:.1f} | {n / r['wall_s']:,.0f} "
            f"| {r['steady']:,.0f} | {rss} |"
        )
    lines += [
        "",
        (
            f"Speed-ups after compilation at {args.small:,} samples, against 1 device: 2 devices "
            f"{two['steady'] / one['steady']:.2f}x, "
            f"2 processes {procs['steady'] / one['steady']:.2f}x. "
            f"{args.samples:,} samples: {s['done']:,} done, {s['failed']:,} failed. Rates after "
            "compilation come from the write times of the chunk files (the first chunk left out)."
        ),
        "",
        (
            f"The price of the crash metrics: the study's first {price['samples']:,} samples "
            f"in ensembles of {price['ensemble']} lanes on {price['devices']} host devices, "
            "in one process, each call timed in turn after compilation (best of 3)."
        ),
        "",
        "| call | samples / s | ratio to peaks only |",
        "|---|---:|---:|",
    ]
    peaks_only = price["rate"]["peaks"]
    for name, rate in price["rate"].items():
        lines.append(f"| `jaxcrash.{name}` | {rate:,.0f} | {rate / peaks_only:.2f}x |")
    lines += [
        (
            f"| `jaxcrash montecarlo` ({args.samples:,} samples, after compilation, above) "
            f"| {big['steady']:,.0f} | {big['steady'] / peaks_only:.2f}x |"
        ),
        "",
        (
            "The peaks of the two calls differ by at most "
            f"{price['peak_difference']:.1e} relative (the same steps); the crash metrics of "
            f"the first {price['checked']} samples are within {price['metric_error']:.1e} "
            "relative of `jaxcrash.crash_metrics` on a grid 0.05 ms apart at rtol 1e-9."
        ),
        "",
    ]
    (HERE / "MONTECARLO.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
