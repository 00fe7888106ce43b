"""The program store (`jaxcrash._program_store`): an untraced one-device call is exported once,
reused by later calls and processes with the same results, and never trusted blindly."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash import _program_store as store

KMH = 1 / 3.6


@pytest.fixture
def store_in(tmp_path, monkeypatch):
    """An empty store in `tmp_path`, with nothing compiled in memory and fresh counts."""
    monkeypatch.setenv("JAXCRASH_CACHE", str(tmp_path))
    monkeypatch.setattr(store, "_compiled", type(store._compiled)())
    monkeypatch.setattr(store, "counts", type(store.counts)())
    monkeypatch.setattr(store, "_failed", set())
    return tmp_path / "programs"


def _programs(folder):
    return sorted(folder.glob("*.jaxprogram")) if folder.exists() else []


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _unstored(monkeypatch, fn, *args, **kwargs):
    """`fn(*args, **kwargs)` with the store off (the ordinary jit path)."""
    with monkeypatch.context() as m:
        m.setenv("JAXCRASH_CACHE", "0")
        return fn(*args, **kwargs)


def test_a_call_is_exported_once_then_reused_with_identical_results(store_in, monkeypatch):
    model = jc.ProposedModel()
    first = jc.peaks(model, 56 * KMH, 2.5)
    assert store.counts["exported"] == 1 and len(_programs(store_in)) == 1
    # Other values of the same shapes: the same program, from memory.
    other = jc.peaks(model, 40 * KMH, 1.0)
    assert store.counts["reused"] == 1 and len(_programs(store_in)) == 1
    # A new process's view: nothing compiled in memory, the program read from the store.
    store._compiled.clear()
    again = jc.peaks(model, 56 * KMH, 2.5)
    assert store.counts["loaded"] == 1 and store.counts["exported"] == 1
    _same(again, first)
    _same(_unstored(monkeypatch, jc.peaks, model, 56 * KMH, 2.5), first)
    _same(_unstored(monkeypatch, jc.peaks, model, 40 * KMH, 1.0), other)


def test_what_changes_the_program_changes_the_key(store_in):
    model = jc.ProposedModel()
    jc.peaks(model, 56 * KMH, 2.5)
    jc.peaks(model, 56 * KMH, 2.5, settings=jc.SolverSettings(rtol=1e-7))  # a static setting
    jc.peaks(jc.BaseModel(), 56 * KMH, 0.0)  # another model
    jc.simulate(model, 56 * KMH, 2.5, n_points=101)  # another function
    jc.simulate(model, 56 * KMH, 2.5, n_points=201)  # another shape
    assert store.counts["exported"] == 5 and len(_programs(store_in)) == 5


def test_a_damaged_program_is_replaced(store_in, caplog):
    model = jc.ProposedModel()
    expected = jc.peaks(model, 56 * KMH, 2.5)
    (path,) = _programs(store_in)
    path.write_bytes(b"not a program")
    store._compiled.clear()
    with caplog.at_level("WARNING", logger=store.__name__):
        got = jc.peaks(model, 56 * KMH, 2.5)
    assert "does not load" in caplog.text
    assert store.counts["exported"] == 2 and path.stat().st_size > 1000
    _same(got, expected)


def test_caching_off_stores_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCRASH_CACHE", "0")
    monkeypatch.setattr(store, "counts", type(store.counts)())
    assert store.store_dir() is None
    jc.peaks(jc.ProposedModel(), 56 * KMH, 2.5)
    assert not store.counts and not list(tmp_path.iterdir())


def test_a_call_without_a_stable_key_runs_unstored(store_in):
    offset = np.float64(1.0)

    def local(x):  # a closure: its text is not stable across processes
        return x + offset

    x = jax.numpy.arange(3.0)
    out = store.stored_call(local, jax.devices()[0], (x,))
    np.testing.assert_array_equal(out, np.arange(3.0) + 1.0)
    assert store.counts["unkeyed"] == 1 and not _programs(store_in)


def test_a_new_process_reuses_the_program_without_tracing(store_in):
    """A second process loads the stored program (no export, so no trace of the solve) and
    gives the first process's answer."""
    script = (
        "import json, jaxcrash as jc; from jaxcrash import _program_store as s; "
        "p = jc.peaks(jc.ProposedModel(), 56 / 3.6, 2.5); "
        "print(json.dumps({'counts': dict(s.counts), "
        "'peak': p.deceleration_ms2.tolist(), 'mr': float(p.force_N['mr'])}))"
    )
    env = dict(os.environ, JAXCRASH_CACHE=str(store_in.parent))
    runs = [
        json.loads(
            subprocess.run(
                [sys.executable, "-c", script], env=env, check=True, capture_output=True, text=True
            ).stdout
        )
        for _ in range(2)
    ]
    assert runs[0]["counts"] == {"exported": 1}
    assert runs[1]["counts"] == {"loaded": 1}
    assert runs[1]["peak"] == runs[0]["peak"] and runs[1]["mr"] == runs[0]["mr"]


def _doubled_on_the_host(x):
    """A host callback: runs, but cannot be exported."""
    shape = jax.ShapeDtypeStruct(x.shape, x.dtype)
    return jax.pure_callback(lambda v: np.asarray(v) * 2.0, shape, x)


def test_a_call_that_cannot_be_exported_runs_unstored_and_is_not_retried(store_in):
    x = jax.numpy.arange(3.0)
    for _ in range(2):
        out = store.stored_call(_doubled_on_the_host, jax.devices()[0], (x,))
        np.testing.assert_array_equal(out, 2.0 * np.arange(3.0))
    assert store.counts["failed"] == 1 and not _programs(store_in)
