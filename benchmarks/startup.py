"""Start-up of `jaxcrash simulate`: the program store beside JAX's compilation cache, measured.

    python benchmarks/startup.py [--rounds N]    # writes benchmarks/RESULTS-startup.md

Each run is a new process of the `jaxcrash` command,
`jaxcrash simulate --model proposed --speed-kmh 35 --voltage 2.5`, timed by its wall time.
The variants, taken in turn in every round (the order of the three cache settings rotating
from round to round, so that a slow phase of a shared machine does not fall on one of them):

- **store + JAX cache**: `JAXCRASH_CACHE=<an empty folder>`, run twice. The first run (cold)
  traces the solve, stores its exported programs in `<folder>/programs` and XLA's compilation
  in JAX's persistent cache (`<folder>/xla`); the second (cached) reads both back.
- **JAX cache alone**: the same, with the store switched off and JAX's cache left on. No
  setting of the package does that, so the benchmark uses the cache folder's documented trust
  rule (`docs/caching-and-safety.md`): a cache folder that is not a folder is not used, with
  one warning. `<folder>/programs` is made an empty file; `<folder>/xla` stays usable. Each run is
  checked: the warning is printed, no program is stored, JAX's cache gets the entries.
- **cache off**: `JAXCRASH_CACHE=0` (traced and compiled every time).
- `import jaxcrash` alone, for scale.

A cached run is also checked to add no entry to either cache (it found everything: a source
of the store's key edited between the two runs of a round would show there). The digest of
the package's sources is taken before and after every round, and a round during which they
changed is reported. Accuracy beside the timing:
every run's printed output (the peaks, stage forces, energies, crash metrics) must be the
same, byte for byte, in every variant.

The store is kept only if it saves at least 1.5 s per cached start
(`docs/decisions/0001-program-store.md`); the result file states whether it does.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import importlib.util
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "RESULTS-startup.md"
CALL = ("simulate", "--model", "proposed", "--speed-kmh", "35", "--voltage", "2.5")
CRITERION_S = 1.5  # the least saving per cached start that keeps the store
LIBRARIES = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "numpy")
NOT_USED = "is not used: it is not a folder"  # the warning of a refused cache subfolder
TIMEOUT_S = 600
VARIANTS = (
    "store + JAX cache, cold",
    "store + JAX cache, cached",
    "JAX cache alone, cold",
    "JAX cache alone, cached",
    "cache off",
    "import jaxcrash",
)


def command() -> list[str]:
    """The `jaxcrash` command of this interpreter's environment (or `python -m jaxcrash.cli`,
    which runs the same `jaxcrash.cli.run`)."""
    script = Path(sys.executable).with_name("jaxcrash")
    if script.exists():
        return [str(script), *CALL]
    return [sys.executable, "-m", "jaxcrash.cli", *CALL]


def source_digest() -> str:
    """SHA-256 of the package's `.py` files (paths and bytes), first 12 hex digits."""
    spec = importlib.util.find_spec("jaxcrash")  # found, not imported
    package = Path(spec.origin).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def entries(folder: Path) -> int:
    """Files in a cache subfolder (0 where it is missing or not a folder)."""
    return sum(1 for p in folder.iterdir() if p.is_file()) if folder.is_dir() else 0


def timed(args: list[str], cache: str | None) -> tuple[float, str, str]:
    """(wall time [s], stdout, stderr) of `args` in a new process with `JAXCRASH_CACHE=cache`
    (None: the environment's own). A failed run raises."""
    env = dict(os.environ)
    if cache is not None:
        env["JAXCRASH_CACHE"] = cache
    t0 = time.perf_counter()
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({done.returncode}):\n{done.stderr}")
    return seconds, done.stdout, done.stderr


def with_store(cmd: list[str], check: list[str]) -> dict[str, tuple[float, str]]:
    """Cold and cached runs with the store and JAX's cache in one empty folder."""
    folder = Path(tempfile.mkdtemp(prefix="jaxcrash-startup-"))
    try:
        cold, out_cold, _ = timed(cmd, str(folder))
        programs, xla = entries(folder / "programs"), entries(folder / "xla")
        if programs == 0 or xla == 0:
            check.append(f"store, cold: {programs} programs and {xla} JAX entries stored")
        cached, out_cached, _ = timed(cmd, str(folder))
        added = entries(folder / "programs") - programs, entries(folder / "xla") - xla
        if added != (0, 0):
            check.append(f"store, cached: {added[0]} programs, {added[1]} JAX entries added")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return {VARIANTS[0]: (cold, out_cold), VARIANTS[1]: (cached, out_cached)}


def jax_cache_alone(cmd: list[str], check: list[str]) -> dict[str, tuple[float, str]]:
    """Cold and cached runs with JAX's cache only: the store's subfolder is a file, which the
    package refuses (one warning) while it keeps JAX's cache."""
    folder = Path(tempfile.mkdtemp(prefix="jaxcrash-startup-"))
    try:
        (folder / "programs").touch(mode=0o600)
        cold, out_cold, err_cold = timed(cmd, str(folder))
        xla = entries(folder / "xla")
        if NOT_USED not in err_cold or xla == 0 or not (folder / "programs").is_file():
            check.append(f"JAX cache alone, cold: store not refused or {xla} JAX entries")
        cached, out_cached, err_cached = timed(cmd, str(folder))
        if NOT_USED not in err_cached or entries(folder / "xla") != xla:
            check.append("JAX cache alone, cached: store not refused or JAX entries added")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return {VARIANTS[2]: (cold, out_cold), VARIANTS[3]: (cached, out_cached)}


def cache_off(cmd: list[str], check: list[str]) -> dict[str, tuple[float, str]]:
    seconds, out, _ = timed(cmd, "0")
    return {VARIANTS[4]: (seconds, out)}


def measure(rounds: int) -> dict:
    cmd = command()
    groups = (with_store, jax_cache_alone, cache_off)
    times = {v: [] for v in VARIANTS}
    outputs: dict[str, set[str]] = {}
    checks, edited, loads = [], [], []
    for r in range(rounds):
        before = source_digest()
        loads.append(os.getloadavg()[0])
        check: list[str] = []
        for group in groups[r % 3 :] + groups[: r % 3]:
            for variant, (seconds, out) in group(cmd, check).items():
                times[variant].append(seconds)
                outputs.setdefault(out, set()).add(variant)
        seconds, _, _ = timed([sys.executable, "-c", "import jaxcrash"], None)
        times[VARIANTS[5]].append(seconds)
        if source_digest() != before:
            edited.append(r + 1)
        checks += [f"round {r + 1}: {c}" for c in check]
        print(
            f"round {r + 1}/{rounds}: "
            + ", ".join(f"{v} {t[-1]:.2f} s" for v, t in times.items()),
            flush=True,
        )
    return {
        "times": times,
        "outputs": outputs,
        "checks": checks,
        "edited": edited,
        "loads": loads,
        "digest": source_digest(),
    }


def machine() -> list[str]:
    cpu = platform.processor() or "unknown"
    memory = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                memory = f"{int(line.split()[1]) / 2**20:.1f} GiB"
                break
    except (OSError, ValueError, IndexError):
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    versions = ", ".join(f"{name} {version(name)}" for name in LIBRARIES)
    return [
        f"- CPU: {cpu}, {os.cpu_count()} cores ({usable} usable by this process); "
        f"memory {memory}; {platform.system()}",
        f"- Python {platform.python_version()}; {versions}",
    ]


def version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"


def stats_row(variant: str, values: list[float]) -> str:
    return (
        f"| {variant} | {len(values)} | {min(values):.2f} | {statistics.median(values):.2f} "
        f"| {max(values):.2f} |"
    )


def report(result: dict, rounds: int, started: str, load_start, load_end) -> list[str]:
    times = result["times"]
    store, alone = times[VARIANTS[1]], times[VARIANTS[3]]
    paired = [a - s for a, s in zip(alone, store, strict=True)]  # same round, seconds apart
    cold_paired = [
        a - s for a, s in zip(times[VARIANTS[2]], times[VARIANTS[0]], strict=True)
    ]
    saving = statistics.median(paired)
    ratios = [a / s for a, s in zip(alone, store, strict=True)]
    cores = os.cpu_count() or 1
    busiest = max(result["loads"])
    met = saving >= CRITERION_S
    same = len(result["outputs"]) == 1
    command_line = " ".join(("jaxcrash", *CALL))
    lines = [
        "# Start-up of `jaxcrash simulate`: program store against JAX's cache alone",
        "",
        "Generated by `python benchmarks/startup.py` (do not edit by hand; regenerate with "
        f"`python benchmarks/startup.py --rounds {rounds}`). How each variant is made and "
        "checked: the script's docstring.",
        "",
        f"Run of {started} (UTC). `{command_line}`, each run a new process, wall time; "
        f"{rounds} round{'s' if rounds != 1 else ''}, the variants in turn (the order of the "
        "three cache settings rotating).",
        "",
        "Machine:",
        "",
        *machine(),
        f"- load average (1, 5, 15 min) at the start {load_start}, at the end {load_end}; "
        "1-min load at each round's start: "
        + ", ".join(f"{x:.2f}" for x in result["loads"]),
        f"- digest of the package's sources at the end: {result['digest']}",
        "",
        "| variant | runs | min [s] | median [s] | max [s] |",
        "|---|---:|---:|---:|---:|",
        *(stats_row(v, t) for v, t in times.items()),
        "",
        "Saving of the store, JAX cache alone minus store + JAX cache, the two runs of one "
        "round paired:",
        "",
        "| start | min [s] | median [s] | max [s] |",
        "|---|---:|---:|---:|",
        f"| cached | {min(paired):.2f} | {saving:.2f} | {max(paired):.2f} |",
        f"| cold | {min(cold_paired):.2f} | {statistics.median(cold_paired):.2f} "
        f"| {max(cold_paired):.2f} |",
        "",
        "A cached start with JAX's cache alone takes "
        f"{min(ratios):.1f}-{max(ratios):.1f}x (median {statistics.median(ratios):.1f}x) the "
        "time of one with the store, in the same round. The 1-min load average (this "
        f"benchmark's own runs count about 1) reached {busiest:.1f} on {cores} cores"
        + (
            ": the machine was shared, so every time here is longer than on an idle machine, "
            "the saving in seconds with it; the ratio depends less on the load."
            if busiest > cores / 2
            else "."
        ),
        "",
        f"Criterion: the store is kept if it saves at least {CRITERION_S} s per cached start. "
        f"Median saving {saving:.2f} s: the criterion is {'met' if met else 'NOT met'}.",
        "",
        "Accuracy beside the timing: the printed output (peaks, stage forces, energies, crash "
        + (
            "metrics) is identical, byte for byte, in every run of every variant."
            if same
            else "metrics) DIFFERS between variants: "
            + "; ".join(", ".join(sorted(v)) for v in result["outputs"].values())
            + "."
        ),
        "",
    ]
    lines += [
        "Per round [s] (1-min load average at the round's start):",
        "",
        "| round | load | " + " | ".join(VARIANTS) + " |",
        "|---:|---:|" + "---:|" * len(VARIANTS),
    ]
    for r, load in enumerate(result["loads"]):
        cells = " | ".join(f"{times[v][r]:.2f}" for v in VARIANTS)
        lines.append(f"| {r + 1} | {load:.2f} | {cells} |")
    lines.append("")
    if result["checks"]:
        lines += ["Checks that failed:", "", *(f"- {c}" for c in result["checks"]), ""]
    else:
        lines += [
            "Checks: every cold run filled its caches (the store's runs stored programs; the "
            "JAX-alone runs refused the store and stored none); no cached run added an entry.",
            "",
        ]
    if result["edited"]:
        rounds_edited = ", ".join(map(str, result["edited"]))
        lines += [f"The package's sources changed during round(s) {rounds_edited}.", ""]
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")
    load_start = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    result = measure(args.rounds)
    load_end = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = report(result, args.rounds, started, load_start, load_end)
    OUT.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
