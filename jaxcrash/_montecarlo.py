"""Monte Carlo runs: sampling, chunked and resumable execution, outputs.

- **Sampling** (`draw_samples`): uniform variates for the varying inputs from JAX's PRNG
  (`random`), or scipy's Latin hypercube (`lhs`) or scrambled Sobol sequence (`sobol`), mapped
  through each input's inverse CDF. They depend only on the config (and its seed): the same for
  every chunk size, device count and process count.
- **Execution** (`run`): chunks of `chunk_size` samples go through the batch engine
  (`peaks` and `crash_metrics`) in fixed ensembles of `ENSEMBLE` lanes, so every sample's
  result is independent of the chunk size, the devices and the processes (chunk sizes are
  rounded to a multiple of `ENSEMBLE`). Each finished chunk is written atomically
  (`chunks/chunk-NNNNNN.parquet`, renamed into place); `resume` skips the chunks already on
  disk, so a killed run continues where it stopped with identical final results. Failed lanes
  are kept with their `status` and counted.
- **Outputs**: `samples.parquet` (inputs and every flattened metric), `summary.json` (counts,
  moments, quantiles, exceedance probabilities with Wilson 95 % intervals, wall time,
  throughput, versions, devices) and PNG plots.
- **Several processes** (`jax.distributed`): process p of P computes the chunks k with
  k mod P = p into the shared output folder; after a barrier, process 0 merges.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from ._mc_config import ConfigError, MonteCarloConfig

ENSEMBLE = 512  # lanes that share one solve in a Monte Carlo run, fixed for reproducibility
DEFAULT_CHUNK = 8 * ENSEMBLE  # 4,096 samples per chunk file
KMH = 1.0 / 3.6
QUANTILES = (0.01, 0.05, 0.50, 0.95, 0.99)


# ---- sampling ----------------------------------------------------------------------------------


def _uniforms(config: MonteCarloConfig, dims: int) -> np.ndarray:
    n = config.samples
    if dims == 0:
        return np.zeros((n, 0))
    if config.sampler == "random":
        import jax

        key = jax.random.key(config.seed)
        # strictly inside (0, 1): the inverse CDFs of unbounded distributions are finite
        return np.asarray(
            jax.random.uniform(key, (n, dims), minval=1e-12, maxval=1 - 1e-12, dtype=np.float64)
        )
    from scipy.stats import qmc

    if config.sampler == "lhs":
        return qmc.LatinHypercube(d=dims, seed=config.seed).random(n)
    sobol = qmc.Sobol(d=dims, scramble=True, seed=config.seed)
    m = math.ceil(math.log2(n))
    return sobol.random_base2(m)[:n]  # a power-of-two prefix keeps the sequence's balance


def draw_samples(config: MonteCarloConfig) -> dict[str, np.ndarray]:
    """{input name: (samples,) values} in the config's input order."""
    varying = config.sampled()
    u = np.clip(_uniforms(config, len(varying)), 1e-15, 1 - 1e-15)
    out = {}
    for name, dist in config.inputs.items():
        if dist.is_fixed:
            out[name] = np.full(config.samples, dist.values["value"])
        else:
            out[name] = dist.ppf(u[:, varying.index(name)])
    return out


def build_inputs(config: MonteCarloConfig, samples: dict[str, np.ndarray], index=slice(None)):
    """(model with the sampled parameters, speeds [m/s], voltages [V]) for samples `index`;
    a `ConfigError` where a sampled value is not allowed."""
    model = config.build_model()
    params = {
        k: (config.inputs[k].values["value"] if config.inputs[k].is_fixed else v[index])
        for k, v in samples.items()
        if k not in ("speed_kmh", "voltage")
    }
    try:
        if params:
            model = model.with_params(params)
    except ValueError as error:
        raise ConfigError(
            f"{error}; a sampled distribution gives values outside the "
            'parameter\'s range: use dist = "truncnormal" with bounds'
        ) from None
    return model, samples["speed_kmh"][index] * KMH, samples["voltage"][index]


def check_samples(config: MonteCarloConfig, samples: dict[str, np.ndarray]) -> None:
    """Every sampled value is allowed (before any work)."""
    from ._inputs import prepare

    model, speeds, voltages = build_inputs(config, samples)
    try:
        prepare(model, speeds, voltages, config.t_end)
    except ValueError as error:
        raise ConfigError(f"{error}; check the speed_kmh and voltage distributions") from None


# ---- metrics -----------------------------------------------------------------------------------


def flatten_metrics(peaks, crash) -> dict[str, np.ndarray]:
    """Every metric of a batch as named (N,) columns: `displacement_m_M1`..., `force_N_bumper`...,
    `mr_energy_paper_J`, `mr_work_J`, `energy_balance_residual`, the crash metrics, `status`."""
    from ._crash_metrics import CRASH_METRIC_NAMES

    cols = {}
    for field in (
        "displacement_m",
        "displacement_time_s",
        "deceleration_ms2",
        "deceleration_time_s",
    ):
        values = np.asarray(getattr(peaks, field))
        for i in range(4):
            cols[f"{field}_M{i + 1}"] = values[:, i]
    for field in ("force_N", "force_time_s"):
        for stage, values in getattr(peaks, field).items():
            cols[f"{field}_{stage}"] = np.asarray(values)
    if peaks.mr_energy_paper_J is not None:
        cols["mr_energy_paper_J"] = np.asarray(peaks.mr_energy_paper_J)
        cols["mr_work_J"] = np.asarray(peaks.mr_work_J)
    cols["energy_balance_residual"] = np.asarray(peaks.energy_balance_residual)
    for name in CRASH_METRIC_NAMES:
        cols[name] = np.asarray(getattr(crash, name))
    status = np.asarray(peaks.status)
    cols["status"] = np.where(status != 0, status, np.asarray(crash_status(crash))).astype(np.int32)
    return cols


def crash_status(crash):
    """Lanes whose crash metrics failed are NaN in every field (status 3 then)."""
    return np.where(np.isnan(np.asarray(crash.max_crush_m)), 3, 0)


def evaluate(config: MonteCarloConfig, samples: dict, index: slice) -> dict[str, np.ndarray]:
    """Inputs and metrics of samples `index`, as columns."""
    import warnings

    from ._api import crash_metrics, peaks
    from ._solve import SolverSettings

    model, speeds, voltages = build_inputs(config, samples, index)
    settings = SolverSettings(chunk_size=ENSEMBLE)
    options = {
        "t_end": config.t_end,
        "preenergised": config.preenergised,
        "settings": settings,
        "raise_on_failure": False,
    }
    with warnings.catch_warnings():  # failed lanes are counted in the summary instead
        warnings.simplefilter("ignore", RuntimeWarning)
        p = peaks(model, speeds, voltages, **options)
        c = crash_metrics(model, speeds, voltages, **options)
    columns = {"sample": np.arange(config.samples)[index]}
    columns.update({k: v[index] for k, v in samples.items()})
    columns.update(flatten_metrics(p, c))
    return columns


# ---- chunks on disk ----------------------------------------------------------------------------


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk-{k:06d}.parquet"


def _write_table(columns: dict, path: Path) -> None:
    """Write columns as Parquet atomically (a temporary file renamed into place)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    pq.write_table(pa.table(columns), tmp)
    os.replace(tmp, path)


def chunk_size_for(requested: int | None) -> int:
    """The chunk size used: a multiple of `ENSEMBLE` (at least one ensemble)."""
    if requested is None:
        return DEFAULT_CHUNK
    if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
        raise ConfigError(f"--chunk-size {requested!r} is invalid: must be a whole number >= 1")
    return max(ENSEMBLE, (requested + ENSEMBLE - 1) // ENSEMBLE * ENSEMBLE)


class Progress:
    """Samples/s and ETA: a self-updating line on a terminal, a line per 10 % otherwise."""

    def __init__(self, total: int, done: int = 0, stream=None):
        self.total, self.done, self.stream = total, done, stream or sys.stderr
        self.start, self.first, self.next_log = time.perf_counter(), done, 0.1
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def update(self, n: int) -> None:
        self.done += n
        elapsed = time.perf_counter() - self.start
        rate = (self.done - self.first) / elapsed if elapsed > 0 else float("nan")
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        line = (
            f"jaxcrash montecarlo: {self.done:,}/{self.total:,} samples, "
            f"{rate:,.0f} samples/s, ETA {eta:,.0f} s"
        )
        if self.tty:
            print(
                "\r" + line,
                end="\n" if self.done >= self.total else "",
                file=self.stream,
                flush=True,
            )
        elif self.done / self.total >= self.next_log or self.done >= self.total:
            print(line, file=self.stream, flush=True)
            while self.next_log <= self.done / self.total:
                self.next_log += 0.1


def run(
    config: MonteCarloConfig,
    out,
    chunk_size: int | None = None,
    resume: bool = False,
    process_id: int = 0,
    num_processes: int = 1,
    barrier=None,
    stream=None,
) -> dict | None:
    """Run the Monte Carlo study into `out`; returns the summary (None on processes > 0).

    With several processes, each computes the chunks k with k mod num_processes ==
    process_id; `barrier()` (every process) waits for all chunks before process 0 merges.
    """
    import jax

    out = Path(out)
    size = chunk_size_for(chunk_size)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    samples = draw_samples(config)
    check_samples(config, samples)
    n_chunks = -(-config.samples // size)
    mine = [k for k in range(n_chunks) if k % num_processes == process_id]
    _check_run_record(out, config, size, resume)
    if not resume:
        for k in mine:
            _chunk_path(out, k).unlink(missing_ok=True)
    todo = [k for k in mine if not _chunk_path(out, k).exists()]
    done_before = sum(min(size, config.samples - k * size) for k in mine if k not in todo)
    total = sum(min(size, config.samples - k * size) for k in mine)
    progress = Progress(total, done_before, stream)
    computed = 0
    for k in todo:
        index = slice(k * size, min((k + 1) * size, config.samples))
        _write_table(evaluate(config, samples, index), _chunk_path(out, k))
        computed += index.stop - index.start
        progress.update(index.stop - index.start)
    if barrier is not None:
        barrier()
    if process_id != 0:
        return None
    wall = time.perf_counter() - start
    table = _merge(out, n_chunks)
    summary = summarise(
        config, table, wall, computed, size, num_processes, [str(d) for d in jax.devices()]
    )
    (out / "summary.json").write_text(json.dumps(_finite(summary), indent=2, allow_nan=False))
    from ._mc_plots import plot_results

    plot_results(table, out)
    return summary


def _check_run_record(out: Path, config: MonteCarloConfig, size: int, resume: bool) -> None:
    """`DIR/run.json` records which config and chunk size the chunks belong to; a resumed run
    must match it (chunks of another study are never mixed in)."""
    record = {
        "config": config.fingerprint(),
        "chunk_size": size,
        "ensemble": ENSEMBLE,
        "samples": config.samples,
    }
    path = out / "run.json"
    if resume and path.exists():
        found = json.loads(path.read_text())
        if found != record:
            changed = ", ".join(k for k in record if found.get(k) != record[k])
            raise ConfigError(
                f"--resume: {out} holds a run with a different {changed}; "
                "use the same config and --chunk-size, or a new --out"
            )
    tmp = path.with_name(f"run.json.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)


def _merge(out: Path, n_chunks: int):
    import pyarrow as pa
    import pyarrow.parquet as pq

    missing = [k for k in range(n_chunks) if not _chunk_path(out, k).exists()]
    if missing:
        raise RuntimeError(
            f"{len(missing)} chunk(s) missing in {out / 'chunks'} (first: "
            f"{missing[0]}): run again with --resume"
        )
    table = pa.concat_tables([pq.read_table(_chunk_path(out, k)) for k in range(n_chunks)])
    tmp = out / "samples.parquet.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, out / "samples.parquet")
    return table


# ---- summary -----------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return (None, None)  # no finished sample: undefined (null in summary.json)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo = 0.0 if k == 0 else max(0.0, centre - half)  # exact at the ends, not rounded
    hi = 1.0 if k == n else min(1.0, centre + half)
    return (lo, hi)


def _finite(tree):
    """NaN and infinities as None: summary.json stays strict JSON."""
    if isinstance(tree, dict):
        return {k: _finite(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_finite(v) for v in tree]
    if isinstance(tree, float) and not math.isfinite(tree):
        return None
    return tree


def summarise(config, table, wall_s, computed, chunk, processes, devices) -> dict:
    import diffrax
    import jax

    from . import __version__

    status = table.column("status").to_numpy()
    ok = status == 0
    metrics = {}
    skip = {"sample", "status", *config.inputs}
    for name in table.column_names:
        if name in skip:
            continue
        values = table.column(name).to_numpy()[ok]
        if values.size == 0:
            metrics[name] = None
            continue
        q = np.quantile(values, QUANTILES)
        metrics[name] = {
            "mean": float(np.mean(values)),
            "std": float(np.std(values, ddof=1)) if values.size > 1 else 0.0,
            **{f"q{round(100 * p):02d}": float(v) for p, v in zip(QUANTILES, q)},
        }
    exceedance = {}
    for name, limit in config.thresholds.items():
        if name not in table.column_names:
            raise ConfigError(
                f"thresholds.{name}: no such metric; metrics are "
                f"{', '.join(n for n in table.column_names if n not in skip)}"
            )
        values = table.column(name).to_numpy()[ok]
        k = int(np.sum(values > limit))
        lo, hi = wilson_interval(k, values.size)
        exceedance[name] = {
            "threshold": limit,
            "exceeded": k,
            "of": int(values.size),
            "probability": k / values.size if values.size else None,
            "ci95": [lo, hi],
        }
    return {
        "samples": config.samples,
        "done": int(np.sum(ok)),
        "failed": int(np.sum(~ok)),
        "failed_by_status": {
            str(int(s)): int(np.sum(status == s)) for s in np.unique(status) if s != 0
        },
        "model": config.model,
        "sampler": config.sampler,
        "seed": config.seed,
        "inputs": {k: d.describe() for k, d in config.inputs.items()},
        "metrics": metrics,
        "exceedance": exceedance,
        "wall_time_s": wall_s,
        "computed_this_run": computed,
        "throughput_samples_per_s": computed / wall_s if wall_s > 0 else None,
        "chunk_size": chunk,
        "ensemble": ENSEMBLE,
        "processes": processes,
        "devices": devices,
        "versions": {
            "jaxcrash": __version__,
            "jax": jax.__version__,
            "diffrax": diffrax.__version__,
            "numpy": np.__version__,
        },
    }
