"""Monte Carlo at scale: wall time, throughput and peak memory of `jaxcrash montecarlo`.

Runs the example study (`experiments/montecarlo_example.toml`: Sobol samples of speed
20-100 km/h and occupant mass, 2.5 V) through the command line in fresh processes:

- 1,000,000 samples on all local devices (peak RSS of the process, wall time);
- a smaller study on 1 host device, on 2 host devices, and as 2 processes of 1 device each
  over `jax.distributed` on 127.0.0.1 (the speed-ups).

Writes `benchmarks/MONTECARLO.md` (included in `RESULTS.md` by `benchmarks/engine.py`).

    python benchmarks/montecarlo.py [--samples 1000000] [--small 40000]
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


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--small", type=int, default=40_000)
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
    ]
    (HERE / "MONTECARLO.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
