"""The program store (`jaxcrash._program_store`): an untraced one-device call is exported once,
reused by later calls and processes with the same results, and never trusted blindly."""

import json
import os
import subprocess
import sys
import tempfile

import jax
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash import _program_store as store

KMH = 1 / 3.6


@pytest.fixture
def store_in(tmp_path, monkeypatch):
    """An empty store in `tmp_path`, with nothing compiled in memory, fresh counts, no shipped
    programs (`tmp_path / "shipped"`) and an empty XLA compilation cache beside it (as a first
    run has: an executable is stored only where XLA compiled it, not where it came from that
    cache)."""
    from jax.experimental.compilation_cache import compilation_cache

    monkeypatch.setenv("JAXCRASH_CACHE", str(tmp_path))
    monkeypatch.setattr(store, "_compiled", type(store._compiled)())
    monkeypatch.setattr(store, "counts", type(store.counts)())
    monkeypatch.setattr(store, "_failed", set())
    monkeypatch.setattr(store, "SHIPPED_DIR", tmp_path / "shipped")  # none, unless a test adds
    previous = jax.config.jax_compilation_cache_dir
    compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
    yield tmp_path / "programs"
    compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", previous)


def _programs(folder, suffix=".jaxprogram"):
    return sorted(folder.glob(f"*{suffix}")) if folder.exists() else []


def _executables(folder):
    return _programs(folder, ".jaxexe")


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
    # A new process's view: nothing compiled in memory, the executable read from the store.
    assert len(_executables(store_in)) == 1
    store._compiled.clear()
    again = jc.peaks(model, 56 * KMH, 2.5)
    assert store.counts["executable"] == 1 and store.counts["exported"] == 1
    _same(again, first)
    # Without the executable (as on another machine): compiled from the stored program.
    store._compiled.clear()
    _executables(store_in)[0].unlink()
    from_program = jc.peaks(model, 56 * KMH, 2.5)
    assert store.counts["loaded"] == 1 and len(_executables(store_in)) == 1
    _same(from_program, first)
    _same(_unstored(monkeypatch, jc.peaks, model, 56 * KMH, 2.5), first)
    _same(_unstored(monkeypatch, jc.peaks, model, 40 * KMH, 1.0), other)


def test_code_from_the_compilation_cache_is_never_taken_for_fresh(store_in):
    """XLA's code loaded from JAX's persistent cache does not serialize whole, so a compile
    that hit the cache is reported as not fresh (and its executable is not stored)."""
    x = jax.numpy.linspace(0.0, 1.0, 7)
    exported = jax.export.export(jax.jit(lambda v: jax.numpy.sin(v) * 3.0))(x)
    programs = [(exported, [x])]
    _, first = store._compile(programs, None, fresh=False)
    _, again = store._compile(programs, None, fresh=False)
    _, bypassed = store._compile(programs, None, fresh=True)
    # Two at once (two threads), both from the cache: not fresh.
    _, mixed = store._compile(programs * 2, None, fresh=False)
    assert (first, again, bypassed, mixed) == (True, False, True, False)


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
    _executables(store_in)[0].unlink()
    store._compiled.clear()
    with caplog.at_level("WARNING", logger=store.__name__):
        got = jc.peaks(model, 56 * KMH, 2.5)
    assert "does not load" in caplog.text
    assert store.counts["exported"] == 2 and path.stat().st_size > 1000
    _same(got, expected)


def test_a_damaged_executable_is_never_run_and_is_replaced(store_in, caplog):
    """Flipped bytes inside the compressed machine code fail its SHA-256 before XLA sees them:
    the call is compiled again from the stored program, and the executable replaced."""
    import pickle
    import zlib

    model = jc.ProposedModel()
    expected = jc.peaks(model, 56 * KMH, 2.5)
    (path,) = _executables(store_in)
    payload = pickle.loads(path.read_bytes())
    code = bytearray(zlib.decompress(payload["executable"]))
    code[len(code) // 2] ^= 0xFF
    payload["executable"] = zlib.compress(bytes(code))
    path.write_bytes(pickle.dumps(payload))
    store._compiled.clear()
    with caplog.at_level("WARNING", logger=store.__name__):
        got = jc.peaks(model, 56 * KMH, 2.5)
    assert "SHA-256" in caplog.text
    assert store.counts["loaded"] == 1 and store.counts["executable"] == 0
    _same(got, expected)
    store._compiled.clear()
    _same(jc.peaks(model, 56 * KMH, 2.5), expected)
    assert store.counts["executable"] == 1  # the replacement


def test_executables_with_custom_calls_a_new_process_cannot_prepare_are_not_stored():
    """Only LAPACK's custom calls are prepared before a stored executable runs; any other
    would find its function table empty in a new process, so no executable is made."""
    a, b = np.eye(3) * 2.0, np.ones(3)
    solve = jax.export.export(jax.jit(jax.numpy.linalg.solve))(a, b)
    targets = store._custom_calls(solve)
    assert targets and all(t.startswith("lapack_") for t in targets)
    plain = jax.export.export(jax.jit(lambda x: jax.numpy.sin(x) @ x))(a)
    assert store._custom_calls(plain) == []
    assert store._storable(targets) and store._storable([])
    assert not store._storable(["some_kernel_ffi"])
    assert not store._storable([*targets, "other"])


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


def _twice_in_new_processes(script: str, store_in):
    """Run `python -c script` in two new processes, one after the other, on the store
    `store_in`; both must exit cleanly (a crash shows as a negative return code)."""
    env = dict(os.environ, JAXCRASH_CACHE=str(store_in.parent))
    runs = [
        subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=False
        )
        for _ in range(2)
    ]
    assert [run.returncode for run in runs] == [0, 0], [run.stderr[-2000:] for run in runs]
    return runs


def test_a_new_process_reuses_the_program_without_tracing(store_in):
    """A second process loads the stored executable (no trace of the solve, no compilation)
    and gives the first process's answer. It never imports diffrax: `import jaxcrash` leaves
    it until a solve is traced (`jaxcrash._solve`), and the first process needs it for that."""
    script = (
        "import json, sys, jaxcrash as jc; from jaxcrash import _program_store as s; "
        "imported = 'diffrax' in sys.modules; "
        "p = jc.peaks(jc.ProposedModel(), 56 / 3.6, 2.5); "
        "print(json.dumps({'counts': dict(s.counts), 'peak': p.deceleration_ms2.tolist(), "
        "'mr': float(p.force_N['mr']), 'diffrax': [imported, 'diffrax' in sys.modules]}))"
    )
    runs = [json.loads(run.stdout) for run in _twice_in_new_processes(script, store_in)]
    assert runs[0]["counts"] == {"exported": 1}
    assert runs[1]["counts"] == {"executable": 1}
    assert runs[1]["peak"] == runs[0]["peak"] and runs[1]["mr"] == runs[0]["mr"]
    assert runs[0]["diffrax"] == [False, True] and runs[1]["diffrax"] == [False, False]


def test_a_stored_executable_with_lapack_calls_runs_in_a_new_process(store_in):
    """A linear solve calls LAPACK through jaxlib's function table, which a new process fills
    in only when it lowers a solve. A process that loads the stored executable instead must
    fill it in first (without that, the call crashes the process)."""
    script = (
        "import json, numpy as np, jax, jaxcrash; from jaxcrash import _program_store as s; "
        "a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]); "
        "b = np.array([1.0, 2.0, 3.0]); "
        "x = s.stored_call(jax.numpy.linalg.solve, jax.devices()[0], (a, b)); "
        "print(json.dumps({'counts': dict(s.counts), 'x': np.asarray(x).tolist()}))"
    )
    first, second = (json.loads(run.stdout) for run in _twice_in_new_processes(script, store_in))
    assert first["counts"] == {"exported": 1} and second["counts"] == {"executable": 1}
    a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
    np.testing.assert_allclose(second["x"], np.linalg.solve(a, [1.0, 2.0, 3.0]), rtol=1e-14)
    assert second["x"] == first["x"]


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


def test_a_shipped_program_serves_a_first_run_and_is_copied_to_the_store(store_in, caplog):
    """A program that came with the package serves a call the user's store has not seen, with
    the exported program's results, and the store keeps its own copy. A damaged shipped
    program is passed over (the call is exported again), and never removed."""
    model = jc.ProposedModel()
    expected = jc.peaks(model, 56 * KMH, 2.5)
    (program,) = _programs(store_in)
    shipped = store.SHIPPED_DIR
    shipped.mkdir()
    program.rename(shipped / program.name)
    for path in _executables(store_in):
        path.unlink()
    store._compiled.clear()
    _same(jc.peaks(model, 56 * KMH, 2.5), expected)
    assert store.counts["shipped"] == 1 and store.counts["exported"] == 1
    assert [p.read_bytes() for p in _programs(store_in)] == [(shipped / program.name).read_bytes()]

    (shipped / program.name).write_bytes(b"not a program")
    program.unlink()
    for path in _executables(store_in):
        path.unlink()
    store._compiled.clear()
    with caplog.at_level("WARNING", logger=store.__name__):
        _same(jc.peaks(model, 56 * KMH, 2.5), expected)
    assert "does not load" in caplog.text
    assert store.counts["exported"] == 2 and store.counts["shipped"] == 1
    assert (shipped / program.name).read_bytes() == b"not a program"


def test_the_shipped_programs_are_current():
    """Each of the package's shipped calls (`jaxcrash._shipped_programs.CALLS`), run as a
    command with an empty cache, finds its program shipped: the programs were made from these
    sources. After a change to the package, run `python -m jaxcrash._shipped_programs`."""
    from jaxcrash import _shipped_programs as shipped

    made_with, installed = shipped.shipped_versions(), shipped.library_versions()
    if made_with and made_with != installed:
        pytest.skip(f"shipped programs made with {made_with}, installed {installed}")
    script = (
        "import json, sys; from jaxcrash import cli, _program_store as s; "
        "code = cli.main(sys.argv[1:]); print(json.dumps({'code': code, 'counts': s.counts}))"
    )
    for call in shipped.CALLS:
        with tempfile.TemporaryDirectory() as cache:
            run = subprocess.run(
                [sys.executable, "-c", script, *call],
                env=dict(os.environ, JAXCRASH_CACHE=cache),
                capture_output=True,
                text=True,
                check=False,
            )
        assert run.returncode == 0, run.stderr[-2000:]
        result = json.loads(run.stdout.splitlines()[-1])
        assert result["code"] == 0
        counts = result["counts"]
        assert counts.get("shipped") and set(counts) == {"shipped", "loaded"}, (
            f"`jaxcrash {' '.join(call)}` found no current shipped program "
            f"({result['counts']}): run `python -m jaxcrash._shipped_programs`"
        )


def test_staged_calls_are_stored_apart_compiled_together_and_match_one_program(
    store_in, monkeypatch
):
    """`peaks_and_crash_metrics` runs as two stages (`jaxcrash._solve.StagedChunk`): the solve
    and the metrics are two stored programs, compiled at once; a later call finds both
    executables (the metrics' key, made from the solve's output types, is the same whether
    the solve was compiled or loaded), and the results are those of one program (the store
    off)."""
    model = jc.ProposedModel()
    first = jc.peaks_and_crash_metrics(model, 35 * KMH, 2.5)
    assert store.counts["exported"] == 2
    assert len(_programs(store_in)) == 2 and len(_executables(store_in)) == 2
    store._compiled.clear()
    _same(jc.peaks_and_crash_metrics(model, 35 * KMH, 2.5), first)
    assert store.counts["executable"] == 2 and store.counts["exported"] == 2
    store._compiled.clear()
    for path in _executables(store_in):
        path.unlink()
    _same(jc.peaks_and_crash_metrics(model, 35 * KMH, 2.5), first)
    assert store.counts["loaded"] == 2 and len(_executables(store_in)) == 2
    _same(_unstored(monkeypatch, jc.peaks_and_crash_metrics, model, 35 * KMH, 2.5), first)


def _plus_one(x):
    return x + 1.0


def test_a_stage_that_cannot_be_exported_runs_every_stage_unstored(store_in):
    x = jax.numpy.arange(3.0)
    stages = [(_plus_one, (x,)), (_doubled_on_the_host, ())]
    for _ in range(2):
        out = store.stored_stages(
            stages, jax.devices()[0], None, lambda: _doubled_on_the_host(_plus_one(x))
        )
        np.testing.assert_array_equal(out, 2.0 * (np.arange(3.0) + 1.0))
    assert store.counts["failed"] == 1 and store.counts["exported"] == 1


def test_making_the_shipped_programs(tmp_path):
    """`python -m jaxcrash._shipped_programs` writes one program per stage of each shipped
    call and the versions they were made with (here into `tmp_path`; where the package's
    are current, the same files)."""
    from jaxcrash import _shipped_programs as shipped

    made = shipped.make(tmp_path)
    assert len(made) == 2 * len(shipped.CALLS)  # a solve and its metrics each
    versions = dict(line.split() for line in (tmp_path / "VERSIONS").read_text().splitlines())
    assert versions == shipped.library_versions()
    if shipped.shipped_versions() == versions:
        names = sorted(p.name for p in shipped.SHIPPED_DIR.glob("*.jaxprogram"))
        assert sorted(p.name for p in made) == names
