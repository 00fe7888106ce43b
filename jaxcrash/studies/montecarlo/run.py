"""Monte Carlo runs: sampling, chunked and resumable execution, the merge of the chunks.

- **Sampling** (`draw_samples`): uniform variates for the varying inputs from JAX's PRNG
  (`random`), or scipy's Latin hypercube (`lhs`) or scrambled Sobol sequence (`sobol`), mapped
  through each input's inverse CDF. They depend only on the config (and its seed): the same for
  every chunk size, device count and process count.
- **Execution** (`run`): chunks of `chunk_size` samples go through the batch engine
  (`peaks_and_crash_metrics`: one solve) in fixed ensembles of `ENSEMBLE` lanes, so every
  sample's result is independent of the chunk size, the devices and the processes (chunk sizes are
  rounded to a multiple of `ENSEMBLE`). Each finished chunk is written atomically
  (`chunks/chunk-NNNNNN.parquet`, renamed into place). Failed lanes are kept with their
  `status` and counted.
- **One study per folder**: `run.json` records what the chunks belong to (config digest,
  chunk size, ensemble, sample count, versions of jaxcrash, jax, jaxlib, diffrax, equinox);
  `resume` requires it to match, and keeps a chunk only if it is readable and holds exactly
  its samples (ids and inputs), recomputing any other, so a killed run continues where it
  stopped with identical final results. A folder holding another run is refused (`OutputError`,
  exit code 2) unless `resume` or `overwrite`; `.lock` (`_output.OutputLock`) keeps a second
  run out while one runs. Every check happens before anything is written or deleted.
- **Outputs**, once every chunk is there: `jaxcrash.studies.montecarlo.report` writes
  `samples.parquet`, the plots and last `summary.json`.
- **Several processes** (`jax.distributed`): process 0 checks and locks the folder and writes
  `run.json` before a first barrier; process p of P computes the chunks k with k mod P = p
  into the shared output folder; after a second barrier, process 0 merges.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from jaxcrash._output import (
    LOCK_NAME,
    IncompleteRunError,
    OutputError,
    OutputLock,
    atomic_write_json,
    atomic_write_table,
    check_out_folder,
    is_temporary,
    remove_if_empty,
    versions,
)
from jaxcrash._toml import ConfigError
from jaxcrash._units import KMH
from jaxcrash.studies.montecarlo.config import ENSEMBLE, MonteCarloConfig
from jaxcrash.studies.montecarlo.report import PLOTS, summarise, write_results

DEFAULT_CHUNK = 8 * ENSEMBLE  # samples per chunk file unless --chunk-size says otherwise
RESULTS = ("summary.json", "samples.parquet", *PLOTS)  # a finished run's outputs
# the packages whose versions run.json records (a resumed run must match every one)
RECORDED_PACKAGES = ("jaxcrash", "jax", "jaxlib", "diffrax", "equinox")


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
    from jaxcrash._engine.inputs import prepare

    model, speeds, voltages = build_inputs(config, samples)
    try:
        prepare(model, speeds, voltages, config.t_end)
    except ValueError as error:
        raise ConfigError(f"{error}; check the speed_kmh and voltage distributions") from None


# ---- metrics -----------------------------------------------------------------------------------


def flatten_metrics(peaks, crash) -> dict[str, np.ndarray]:
    """Every metric of a batch as named (N,) columns: `displacement_m_M1`..., `force_N_bumper`...,
    `mr_energy_paper_J`, `mr_work_J`, `energy_balance_residual`, the crash metrics, `status`."""
    from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES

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

    from jaxcrash._engine.api import peaks_and_crash_metrics
    from jaxcrash._engine.solve import SolverSettings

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
        p, c = peaks_and_crash_metrics(model, speeds, voltages, **options)
    columns = {"sample": np.arange(config.samples)[index]}
    columns.update({k: v[index] for k, v in samples.items()})
    columns.update(flatten_metrics(p, c))
    return columns


# ---- chunks on disk ----------------------------------------------------------------------------


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk-{k:06d}.parquet"


def _rows(config: MonteCarloConfig, size: int, k: int) -> slice:
    """The samples of chunk `k`."""
    return slice(k * size, min((k + 1) * size, config.samples))


def _read_chunk(path: Path, config: MonteCarloConfig, samples: dict, index: slice):
    """Chunk file `path` as a table if it is readable and holds exactly the samples `index`
    of this run (their sample ids and the inputs drawn for them, bit for bit); else None."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception:  # absent, truncated or not Parquet at all
        return None
    names = set(table.column_names)
    if not {"sample", "status", *samples} <= names:
        return None
    ids = np.arange(config.samples)[index]
    if not np.array_equal(table.column("sample").to_numpy(), ids):
        return None
    for name, values in samples.items():
        if not np.array_equal(table.column(name).to_numpy(), values[index]):
            return None
    return table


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


def run_record(config: MonteCarloConfig, size: int) -> dict:
    """What `DIR/run.json` records about a run: its chunks belong to exactly this (config
    digest, chunk size, ensemble, sample count and versions of the packages that change
    results); `--resume` must match every entry."""
    return {
        "config": config.fingerprint(),
        "chunk_size": size,
        "ensemble": ENSEMBLE,
        "samples": config.samples,
        "versions": {p: v for p, v in versions().items() if p in RECORDED_PACKAGES},
    }


def run(
    config: MonteCarloConfig,
    out,
    chunk_size: int | None = None,
    resume: bool = False,
    process_id: int = 0,
    num_processes: int = 1,
    barrier=None,
    stream=None,
    overwrite: bool = False,
    group: str | None = None,
) -> dict | None:
    """Run the Monte Carlo study into folder `out`; returns the summary (None on processes > 0).

    The config (threshold names included, by `MonteCarloConfig`) and its samples are checked
    before anything is written (`ConfigError`). `out` must be new or empty of Monte Carlo
    outputs, unless `resume` (continue the run recorded in `out/run.json`: config digest, chunk
    size, sample count and package versions must match, else `OutputError`) or `overwrite`
    (remove that run's outputs first). Process 0 holds `out/.lock` for the whole run
    (`OutputError` where another live process holds it; a stale one is taken over). A chunk
    file counts as done only when it is readable and holds exactly its samples (ids and
    inputs); any other is recomputed, with a line on `stream` (default stderr).
    `samples.parquet`, the plots and `summary.json` (last) are written atomically at the end,
    once every chunk is there (`IncompleteRunError` where one is missing or damaged).

    With several processes, each computes the chunks k with k mod num_processes ==
    process_id; `barrier()` (every process) is called twice: once process 0 has set the folder
    up (the others then check `out/.lock` names this run's `group`, e.g. the coordinator
    address, and `out/run.json` matches), and once every chunk is written, before process 0
    merges.
    """
    import jax

    if resume and overwrite:
        raise OutputError("--resume and --overwrite exclude each other: give one of them")
    out = check_out_folder(out)
    stream = stream or sys.stderr
    size = chunk_size_for(chunk_size)
    start = time.perf_counter()
    samples = draw_samples(config)
    check_samples(config, samples)
    record = run_record(config, size)
    n_chunks = -(-config.samples // size)
    lock = None
    if process_id == 0:
        lock = _set_up(out, record, resume, overwrite, group, stream, barrier)
    else:
        if barrier is not None:
            barrier()
        _join(out, record, group)
    try:
        mine = [k for k in range(n_chunks) if k % num_processes == process_id]
        todo = []
        for k in mine:
            path = _chunk_path(out, k)
            if not path.exists():
                todo.append(k)
            elif _read_chunk(path, config, samples, _rows(config, size, k)) is None:
                print(
                    f"jaxcrash montecarlo: chunk {k} is damaged or belongs to another run: "
                    "recomputing",
                    file=stream,
                    flush=True,
                )
                todo.append(k)
        done_before = sum(min(size, config.samples - k * size) for k in mine if k not in todo)
        total = sum(min(size, config.samples - k * size) for k in mine)
        progress = Progress(total, done_before, stream)
        computed = 0
        for k in todo:
            index = _rows(config, size, k)
            atomic_write_table(_chunk_path(out, k), evaluate(config, samples, index))
            computed += index.stop - index.start
            progress.update(index.stop - index.start)
        if barrier is not None:
            barrier()
        if process_id != 0:
            return None
        wall = time.perf_counter() - start
        table = _merge(out, n_chunks, config, samples, size)
        summary = summarise(
            config, table, wall, computed, size, num_processes, [str(d) for d in jax.devices()]
        )
        write_results(out, table, summary)
        return summary
    finally:
        if lock is not None:
            lock.release()


def _set_up(out: Path, record: dict, resume: bool, overwrite: bool, group, stream, barrier):
    """Process 0: create and lock `out`, refuse a folder that holds another run (unless
    `resume` with a matching run.json, or `overwrite`), clear what must go and write run.json;
    then `barrier()`, also when refusing (the other processes then find no lock of theirs and
    stop). Returns the held lock. A refusal writes and deletes nothing (a folder created here
    is removed again)."""
    created = not out.exists()
    lock = None
    try:
        out.mkdir(parents=True, exist_ok=True)
        extra = {"command": "montecarlo", "run": record["config"], "group": group}
        lock = OutputLock(out, "jaxcrash montecarlo", stream, extra).acquire()
        _claim(out, record, resume, overwrite)
        (out / "chunks").mkdir(exist_ok=True)
        atomic_write_json(out / "run.json", record)
    except BaseException:
        if lock is not None:
            lock.release()
        if created:
            remove_if_empty(out)
        if barrier is not None:
            barrier()
        raise
    if barrier is not None:
        barrier()
    return lock


def _claim(out: Path, record: dict, resume: bool, overwrite: bool) -> None:
    """Check that this run may use `out` (under its lock) and clear what it replaces."""
    path = out / "run.json"
    held = [n for n in ("run.json", "chunks", *RESULTS) if (out / n).exists()]
    if resume and path.exists():
        try:
            found = json.loads(path.read_text())
        except (OSError, ValueError):
            found = {}
        changed = _differences(found if isinstance(found, dict) else {}, record)
        if changed:
            raise OutputError(
                f"--resume: {out} holds a run with a different {changed}; resume with the "
                "same config, --chunk-size and package versions, or use --overwrite to start "
                "again, or another --out"
            )
    elif resume and held:
        raise OutputError(
            f"--resume: {out} has no run.json, so its chunks cannot be checked against this "
            "run: use --overwrite to start again, or another --out"
        )
    elif held and not overwrite:
        shown = ", ".join(held[:3]) + (", ..." if len(held) > 3 else "")
        raise OutputError(
            f"{out} holds another Monte Carlo run ({shown}): use --resume to continue it, "
            "--overwrite to replace it, or another --out"
        )
    # the run is finished only once its outputs are written again (summary.json first out)
    for name in RESULTS:
        (out / name).unlink(missing_ok=True)
    chunks = out / "chunks"
    if chunks.is_dir():
        for p in chunks.iterdir():
            stale = is_temporary(p) or ".tmp-" in p.name  # left by a killed process
            if stale or (not resume and p.name.startswith("chunk-")):
                p.unlink(missing_ok=True)
    if not resume:
        path.unlink(missing_ok=True)


def _differences(found: dict, record: dict) -> str:
    """The entries in which a run.json differs from this run's record, in words."""
    changed = []
    for key, value in record.items():
        if key == "versions" and isinstance(found.get(key), dict):
            changed += [
                f"{p} version ({found[key].get(p)} there, {v} here)"
                for p, v in value.items()
                if found[key].get(p) != v
            ]
        elif found.get(key) != value:
            label = {"config": "config", "chunk_size": "chunk size", "samples": "sample count"}
            changed.append(f"{label.get(key, key)} ({found.get(key)} there, {value} here)")
    return ", ".join(changed)


def _join(out: Path, record: dict, group) -> None:
    """Processes > 0, after the set-up barrier: `out` is locked for this run by process 0."""
    try:
        holder = json.loads((out / LOCK_NAME).read_text())
        found = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        holder, found = {}, {}
    if not isinstance(holder, dict) or holder.get("group") != group or holder.get(
        "run"
    ) != record["config"] or found != record:
        raise OutputError(
            f"{out} was not set up for this run by process 0 (see its error): nothing done"
        )


def _merge(out: Path, n_chunks: int, config: MonteCarloConfig, samples: dict, size: int):
    """Every chunk, checked, as one table (in memory); `IncompleteRunError` where one is
    missing or damaged."""
    import pyarrow as pa

    tables, bad = [], []
    for k in range(n_chunks):
        table = _read_chunk(_chunk_path(out, k), config, samples, _rows(config, size, k))
        if table is None:
            bad.append(k)
        tables.append(table)
    if not bad:
        try:
            return pa.concat_tables(tables)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            bad = [0]
    raise IncompleteRunError(
        f"{len(bad)} chunk(s) in {out / 'chunks'} missing or damaged (first: {bad[0]}): "
        "run again with --resume"
    )
