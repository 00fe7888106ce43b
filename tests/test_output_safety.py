"""Outputs are never mixed, overwritten, lost or half-written: Monte Carlo's run record, chunk
checks, refusal of a folder that holds another run, the lock, atomic outputs and honest
statistics; and no folder is left behind by a rejected input of any command."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from importlib import import_module

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from jaxcrash._output import (
    IncompleteRunError,
    OutputError,
    OutputLock,
    atomic_open,
    atomic_write_text,
)
from jaxcrash.cli import main
from jaxcrash.studies.montecarlo.config import MonteCarloConfig, result_metrics
from jaxcrash.studies.montecarlo.report import summarise, wilson_interval
from jaxcrash.studies.montecarlo.run import ENSEMBLE

_montecarlo = import_module("jaxcrash.studies.montecarlo.run")  # the module, not its `run`

# a short crash (t_end 0.1 s) keeps each 512-lane chunk cheap; two chunks of one ensemble
STUDY = """
model = "proposed"
samples = 1024
seed = 7
sampler = "sobol"
t_end = 0.1
[speed_kmh]
dist = "uniform"
low = 20.0
high = 100.0
[voltage]
dist = "uniform"
low = 0.0
high = 2.5
[thresholds]
deceleration_ms2_M4 = 400.0
"""
CHUNK = ("--chunk-size", str(ENSEMBLE))


def run_mc(config, out, *extra):
    return main(["montecarlo", "--config", str(config), "--out", str(out), *map(str, extra)])


def snapshot(folder):
    """{relative path: bytes} of every file under `folder`."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def assert_same_samples(a, b):
    """The same samples.parquet, bit for bit (NaN where the other has NaN)."""
    ta, tb = pq.read_table(a / "samples.parquet"), pq.read_table(b / "samples.parquet")
    assert ta.column_names == tb.column_names
    for name in ta.column_names:
        np.testing.assert_array_equal(ta.column(name).to_numpy(), tb.column(name).to_numpy())


def sample_ids(out):
    return pq.read_table(out / "samples.parquet").column("sample").to_numpy()


@pytest.fixture(scope="module")
def configs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("studies")
    (folder / "study.toml").write_text(STUDY)
    (folder / "seed2.toml").write_text(STUDY.replace("seed = 7", "seed = 2"))
    (folder / "small.toml").write_text(
        STUDY.replace("seed = 7", "seed = 2").replace("samples = 1024", "samples = 512")
    )
    return folder


@pytest.fixture(scope="module")
def finished(configs, tmp_path_factory):
    """One uninterrupted run (two chunks), computed once and copied by the tests."""
    out = tmp_path_factory.mktemp("finished") / "run"
    assert run_mc(configs / "study.toml", out, *CHUNK) == 0
    return out


@pytest.fixture
def copy(finished, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    return out


def test_a_finished_run_records_itself_and_leaves_no_lock(finished):
    record = json.loads((finished / "run.json").read_text())
    assert record["chunk_size"] == ENSEMBLE and record["samples"] == 1024
    assert set(record["versions"]) == {"jaxcrash", "jax", "jaxlib", "diffrax", "equinox"}
    assert not (finished / ".lock").exists()
    assert not [p for p in finished.rglob("*") if ".tmp-" in p.name]
    np.testing.assert_array_equal(sample_ids(finished), np.arange(1024))
    names = pq.read_table(finished / "samples.parquet").column_names
    assert names[:3] == ["sample", "speed_kmh", "voltage"] and names[-1] == "status"
    # the metric names the thresholds are checked against before any solve
    config = MonteCarloConfig(_raw(STUDY))
    assert sorted(names[3:-1]) == sorted(result_metrics(config.build_model()))


def _raw(text):
    import tomllib

    return tomllib.loads(text)


def test_resume_without_run_json_and_another_seed_is_refused(copy, configs, capsys):
    (copy / "run.json").unlink()
    before = snapshot(copy)
    assert run_mc(configs / "seed2.toml", copy, *CHUNK, "--resume") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(copy) in err and "run.json" in err and "--overwrite" in err
    assert snapshot(copy) == before  # nothing written, nothing deleted, nothing mixed


def test_resume_with_another_seed_is_refused_naming_the_difference(copy, configs, capsys):
    before = snapshot(copy)
    assert run_mc(configs / "seed2.toml", copy, *CHUNK, "--resume") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "different config" in err
    assert snapshot(copy) == before


def test_a_chunk_copied_over_another_is_recomputed(copy, finished, configs, capsys):
    chunks = copy / "chunks"
    shutil.copy(chunks / "chunk-000000.parquet", chunks / "chunk-000001.parquet")
    kept = (chunks / "chunk-000000.parquet").stat().st_mtime_ns
    assert run_mc(configs / "study.toml", copy, *CHUNK, "--resume") == 0
    err = capsys.readouterr().err
    assert "chunk 1 is damaged or belongs to another run: recomputing" in err
    assert "chunk 0 " not in err
    assert (chunks / "chunk-000000.parquet").stat().st_mtime_ns == kept
    ids = sample_ids(copy)
    assert ids.size == 1024 and np.unique(ids).size == 1024
    assert_same_samples(copy, finished)


def test_a_truncated_chunk_is_recomputed_on_resume(copy, finished, configs, capsys):
    chunk = copy / "chunks" / "chunk-000000.parquet"
    chunk.write_bytes(chunk.read_bytes()[:5000])
    (copy / "summary.json").unlink()
    assert run_mc(configs / "study.toml", copy, *CHUNK, "--resume") == 0
    assert "chunk 0 is damaged" in capsys.readouterr().err
    assert_same_samples(copy, finished)
    assert json.loads((copy / "summary.json").read_text())["computed_this_run"] == ENSEMBLE


def test_a_live_lock_refuses_a_second_run(copy, configs, capsys):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock = {"host": socket.gethostname(), "pid": holder.pid}
        (copy / ".lock").write_text(json.dumps(lock))
        before = snapshot(copy)
        for extra in ((), ("--overwrite",), ("--resume",)):
            assert run_mc(configs / "seed2.toml", copy, *CHUNK, *extra) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"pid {holder.pid}" in err and str(copy) in err
        assert snapshot(copy) == before  # the first run's chunks and lock untouched
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_is_reported_and_taken_over(copy, finished, configs, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (copy / ".lock").write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid}))
    assert run_mc(configs / "study.toml", copy, *CHUNK, "--resume") == 0  # every chunk intact
    err = capsys.readouterr().err
    assert "stale lock" in err and str(dead.pid) in err
    assert not (copy / ".lock").exists()
    assert_same_samples(copy, finished)


def test_a_new_run_into_a_folder_with_another_run_is_refused(copy, configs, capsys):
    before = snapshot(copy)
    assert run_mc(configs / "seed2.toml", copy, *CHUNK) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds another Monte Carlo run" in err
    assert "--resume" in err and "--overwrite" in err
    # a run that would fail (a threshold on no metric) fails before touching anything,
    # --overwrite or not
    bad = configs / "bad-threshold.toml"
    bad.write_text(STUDY.replace("deceleration_ms2_M4 = 400.0", "decel_M4 = 400.0"))
    for extra in ((), ("--overwrite",)):
        assert run_mc(bad, copy, *CHUNK, *extra) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "thresholds.decel_M4: no such metric" in err
    assert snapshot(copy) == before
    fresh = copy.parent / "fresh"
    assert run_mc(bad, fresh, *CHUNK) == 2 and not fresh.exists()
    assert run_mc(configs / "study.toml", copy, "--resume", "--overwrite") == 2
    assert snapshot(copy) == before


def test_overwrite_replaces_the_run(copy, configs):
    assert run_mc(configs / "small.toml", copy, *CHUNK, "--overwrite") == 0
    assert sorted(p.name for p in (copy / "chunks").iterdir()) == ["chunk-000000.parquet"]
    np.testing.assert_array_equal(sample_ids(copy), np.arange(512))
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["samples"] == 512 and summary["seed"] == 2
    assert json.loads((copy / "run.json").read_text())["samples"] == 512


def test_missing_chunks_at_the_merge_are_one_line_exit_1(copy, configs, capsys, monkeypatch):
    config = MonteCarloConfig(_raw(STUDY))
    samples = _montecarlo.draw_samples(config)
    (copy / "chunks" / "chunk-000001.parquet").unlink()
    with pytest.raises(IncompleteRunError, match=r"1 chunk\(s\) .* missing or damaged"):
        _montecarlo._merge(copy, 2, config, samples, ENSEMBLE)

    def failing(*args, **kwargs):
        raise IncompleteRunError("1 chunk(s) in X missing or damaged (first: 1): run again")

    monkeypatch.setattr("jaxcrash.studies.montecarlo.run", failing)  # what the CLI calls
    assert run_mc(configs / "study.toml", copy.parent / "other") == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing or damaged" in err


# ---- statistics -----------------------------------------------------------------------------


def test_statistics_and_exceedance_are_over_the_lanes_with_a_value():
    raw = {**_raw(STUDY), "thresholds": {"olc_ms2": 300.0, "deceleration_ms2_M4": 400.0}}
    config = MonteCarloConfig(raw)
    olc = np.array([100.0, np.nan, 400.0, np.nan, 500.0, 200.0, np.nan, 350.0])
    decel = np.array([300.0, 450.0, 500.0, 100.0, 420.0, np.nan, 390.0, 410.0])
    status = np.array([0, 0, 0, 0, 0, 0, 0, 3], dtype=np.int32)  # the last lane failed
    table = pa.table(
        {
            "sample": np.arange(8),
            "speed_kmh": np.full(8, 30.0),
            "voltage": np.zeros(8),
            "olc_ms2": olc,
            "deceleration_ms2_M4": decel,
            "status": status,
        }
    )
    summary = summarise(config, table, 1.0, 8, 512, 1, [])
    json.dumps(summary, allow_nan=False)  # strict JSON as it is
    s = summary["metrics"]["olc_ms2"]
    finite = olc[:7][np.isfinite(olc[:7])]  # status 0 and a value: 100, 400, 500, 200
    assert (s["n"], s["undefined"]) == (4, 3)
    assert s["mean"] == pytest.approx(finite.mean())
    assert s["std"] == pytest.approx(np.std(finite, ddof=1))
    assert s["q50"] == pytest.approx(np.median(finite))
    e = summary["exceedance"]["olc_ms2"]
    assert (e["n"], e["exceeded"], e["probability"]) == (4, 2, 0.5)  # not 2 of 7
    assert e["ci95"] == list(wilson_interval(2, 4))
    d = summary["exceedance"]["deceleration_ms2_M4"]
    assert (d["n"], d["exceeded"]) == (6, 3)
    assert summary["metrics"]["deceleration_ms2_M4"]["n"] == 6
    # a metric without any value: n = 0 and null statistics, no made-up numbers
    empty = table.set_column(3, "olc_ms2", pa.array(np.full(8, np.nan)))
    summary = summarise(config, empty, 1.0, 8, 512, 1, [])
    s, e = summary["metrics"]["olc_ms2"], summary["exceedance"]["olc_ms2"]
    assert s["n"] == 0 and s["mean"] is None and s["q50"] is None
    assert e["n"] == 0 and e["probability"] is None and e["ci95"] == [None, None]


# ---- the shared helpers ---------------------------------------------------------------------


def test_atomic_writes_leave_the_old_file_on_failure(tmp_path):
    path = tmp_path / "out.txt"
    atomic_write_text(path, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(path, "w") as handle:
            handle.write("half of the new")
            raise RuntimeError("killed")
    assert path.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["out.txt"]


def test_lock_is_exclusive_and_released(tmp_path, capsys):
    with OutputLock(tmp_path) as lock:
        holder = json.loads((tmp_path / ".lock").read_text())
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        with pytest.raises(OutputError, match=f"in use by pid {os.getpid()}"):
            OutputLock(tmp_path).acquire()
        assert lock.held
    assert not (tmp_path / ".lock").exists()
    (tmp_path / ".lock").write_text(json.dumps({"host": "elsewhere.invalid", "pid": 1}))
    with pytest.raises(OutputError, match="elsewhere.invalid.*delete"):
        OutputLock(tmp_path).acquire()


# ---- no folder left behind by a rejected input ----------------------------------------------


def _rejected(tmp_path, capsys, argv):
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxcrash: error: ")
    assert not out.exists()


def test_rejected_configs_leave_no_folder(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('model = "proposed"\nsamples = 8\nsampels = 3\n')
    for command in ("montecarlo", "gsa", "optimize", "calibrate"):
        _rejected(tmp_path, capsys, [command, "--config", str(bad)])
    missing = tmp_path / "missing.toml"
    for command in ("montecarlo", "gsa", "optimize", "calibrate"):
        _rejected(tmp_path, capsys, [command, "--config", str(missing)])


def test_rejected_report_and_reproduce_leave_no_folder(tmp_path, capsys):
    _rejected(tmp_path, capsys, ["report", "--speed-kmh", "-5"])
    _rejected(tmp_path, capsys, ["report", "--speed-kmh", "50", "--voltage", "9"])
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    for argv in (["reproduce"], ["report", "--speed-kmh", "50"]):
        for out in (a_file, a_file / "sub"):
            assert main([*argv, "--out", str(out)]) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "a file" in err
    assert sorted(os.listdir(tmp_path)) == ["a-file"]
