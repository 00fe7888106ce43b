"""The program store (`jaxcrash._engine.program_store`): an untraced one-device call is
exported once, reused by later calls and processes with the same results, and nothing read
back is trusted blindly: no pickle, a file of another call or a damaged one is refused and
made again. Its key holds what the programs are traced from, and nothing else."""

import ast
import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._engine import program_store as store

KMH = 1 / 3.6


@pytest.fixture
def store_in(tmp_path, monkeypatch):
    """An empty store in `tmp_path`, with nothing compiled in memory and fresh counts, and an
    empty XLA compilation cache beside it (as a first run has), keyed as jaxcrash keys it."""
    from jax.experimental.compilation_cache import compilation_cache

    from jaxcrash import _xla_cache

    monkeypatch.setenv("JAXCRASH_CACHE", str(tmp_path))
    monkeypatch.setattr(store, "_compiled", type(store._compiled)())
    monkeypatch.setattr(store, "_keys", {})
    monkeypatch.setattr(store, "counts", type(store.counts)())
    monkeypatch.setattr(store, "_failed", set())
    previous = jax.config.jax_compilation_cache_dir
    compilation_cache.reset_cache()
    assert _xla_cache.install(str(tmp_path / "xla"))
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
    yield tmp_path / "programs"
    compilation_cache.reset_cache()
    jax.config.update("jax_compilation_cache_dir", previous)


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
    store.clear_memory()
    again = jc.peaks(model, 56 * KMH, 2.5)
    assert store.counts["loaded"] == 1 and store.counts["exported"] == 1
    _same(again, first)
    _same(_unstored(monkeypatch, jc.peaks, model, 56 * KMH, 2.5), first)
    _same(_unstored(monkeypatch, jc.peaks, model, 40 * KMH, 1.0), other)


def test_a_stored_file_is_a_header_and_jax_exports_own_bytes(store_in):
    """No pickle: the file is the format line, a JSON header naming the key it was stored
    under, the program's digest and its output node types (jaxcrash's own), then the bytes
    of `jax.export`'s serialization."""
    jc.peaks(jc.ProposedModel(), 56 * KMH, 2.5)
    (path,) = _programs(store_in)
    data = path.read_bytes()
    assert data.startswith(store.MAGIC)
    line, _, program = data[len(store.MAGIC) :].partition(b"\n")
    header = json.loads(line)
    assert header["key"] == path.stem and header["format"] == store.FORMAT
    assert all(name.startswith("jaxcrash.") for name in header["node_types"])
    assert jax.export.deserialize(bytearray(program)).in_avals
    assert oct(path.stat().st_mode & 0o777) == "0o600"


def test_what_changes_the_program_changes_the_key(store_in):
    model = jc.ProposedModel()
    jc.peaks(model, 56 * KMH, 2.5)
    jc.peaks(model, 56 * KMH, 2.5, settings=jc.SolverSettings(rtol=1e-7))  # a static setting
    jc.peaks(jc.BaseModel(), 56 * KMH, 0.0)  # another model
    jc.simulate(model, 56 * KMH, 2.5, n_points=101)  # another function
    jc.simulate(model, 56 * KMH, 2.5, n_points=201)  # another shape
    assert store.counts["exported"] == 5 and len(_programs(store_in)) == 5


def _recomputed_after(store_in, caplog, change):
    """Results of a peak solve whose stored program was changed by `change(path)` in a "new
    process" (memory cleared), with the warnings logged; the stored program is refused,
    removed and made again, and the results are those of the first solve."""
    model = jc.ProposedModel()
    expected = jc.peaks(model, 56 * KMH, 2.5)
    exported = store.counts["exported"]
    (path,) = _programs(store_in)
    change(path)
    store.clear_memory()
    with caplog.at_level("WARNING", logger=store.__name__):
        got = jc.peaks(model, 56 * KMH, 2.5)
    _same(got, expected)
    assert store.counts["refused"] == 1 and store.counts["exported"] == exported + 1
    assert _programs(store_in) == [path] and path.read_bytes().startswith(store.MAGIC)
    return caplog.text


def test_a_damaged_program_is_replaced(store_in, caplog):
    assert "not a stored program" in _recomputed_after(
        store_in, caplog, lambda path: path.write_bytes(b"not a program")
    )


def test_flipped_bytes_in_a_program_fail_its_digest(store_in, caplog):
    def flip(path):
        data = bytearray(path.read_bytes())
        data[-100] ^= 0xFF
        path.write_bytes(bytes(data))

    assert "SHA-256" in _recomputed_after(store_in, caplog, flip)


class _Payload:
    """A pickle that would create `marker` when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_malicious_pickle_in_the_store_does_not_run(store_in, caplog, tmp_path):
    import pickle

    marker = tmp_path / "pwned"
    text = _recomputed_after(
        store_in, caplog, lambda path: path.write_bytes(pickle.dumps(_Payload(marker)))
    )
    assert not marker.exists() and "not a stored program" in text


def test_a_valid_program_of_another_call_under_this_name_is_refused(store_in, caplog):
    """The program of a base-model solve copied over the proposed model's: its header names
    another key, so it is refused and the proposed model's program made again."""
    base = jc.BaseModel()
    jc.peaks(base, 56 * KMH, 0.0)
    (foreign,) = _programs(store_in)
    foreign_bytes = foreign.read_bytes()
    foreign.unlink()
    text = _recomputed_after(store_in, caplog, lambda path: path.write_bytes(foreign_bytes))
    assert "another call" in text


def test_a_program_naming_a_node_type_outside_jaxcrash_is_refused(store_in, caplog):
    def retarget(path):
        data = path.read_bytes()
        line, _, program = data[len(store.MAGIC) :].partition(b"\n")
        header = json.loads(line)
        header["node_types"] = ["os:system"]
        path.write_bytes(store.MAGIC + json.dumps(header).encode() + b"\n" + program)

    assert "not jaxcrash's" in _recomputed_after(store_in, caplog, retarget)


def test_executables_with_custom_calls_a_new_process_cannot_prepare_are_not_stored():
    """Only LAPACK's custom calls are prepared before a stored program's call is compiled;
    any other would find its function table empty in a new process, so it is not stored."""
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
    """A second process loads the stored program (no trace of the solve; XLA's compilation
    from JAX's persistent cache) and gives the first process's answer. It never imports
    diffrax: `import jaxcrash` leaves it until a solve is traced (`jaxcrash._engine.solve`),
    and the first process needs it for that."""
    script = (
        "import json, sys, jaxcrash as jc; from jaxcrash._engine import program_store as s; "
        "imported = 'diffrax' in sys.modules; "
        "p = jc.peaks(jc.ProposedModel(), 56 / 3.6, 2.5); "
        "print(json.dumps({'counts': dict(s.counts), 'peak': p.deceleration_ms2.tolist(), "
        "'mr': float(p.force_N['mr']), 'diffrax': [imported, 'diffrax' in sys.modules]}))"
    )
    runs = [json.loads(run.stdout) for run in _twice_in_new_processes(script, store_in)]
    assert runs[0]["counts"] == {"exported": 1}
    assert runs[1]["counts"] == {"loaded": 1}
    assert runs[1]["peak"] == runs[0]["peak"] and runs[1]["mr"] == runs[0]["mr"]
    assert runs[0]["diffrax"] == [False, True] and runs[1]["diffrax"] == [False, False]


def test_a_stored_program_with_lapack_calls_runs_in_a_new_process(store_in):
    """A linear solve calls LAPACK through jaxlib's function table, which a new process fills
    in only when it lowers a solve. A process that compiles the call of a stored program
    instead (its executable from JAX's cache) must fill it in first (without that, the call
    crashes the process)."""
    script = (
        "import json, numpy as np, jax, jaxcrash; from jaxcrash._engine import program_store as s; "
        "a = np.array([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]); "
        "b = np.array([1.0, 2.0, 3.0]); "
        "x = s.stored_call(jax.numpy.linalg.solve, jax.devices()[0], (a, b)); "
        "print(json.dumps({'counts': dict(s.counts), 'x': np.asarray(x).tolist()}))"
    )
    first, second = (json.loads(run.stdout) for run in _twice_in_new_processes(script, store_in))
    assert first["counts"] == {"exported": 1} and second["counts"] == {"loaded": 1}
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


def test_staged_calls_are_stored_apart_and_match_one_program(store_in, monkeypatch):
    """`peaks_and_crash_metrics` runs as two stages (`jaxcrash._engine.solve.StagedChunk`): the
    solve and the metrics are two stored programs; a later process finds both (the metrics' key,
    made from the solve's output types, is the same whether the solve was compiled or
    loaded), and the results are those of the store off."""
    model = jc.ProposedModel()
    first = jc.peaks_and_crash_metrics(model, 35 * KMH, 2.5)
    assert store.counts["exported"] == 2 and len(_programs(store_in)) == 2
    store.clear_memory()
    _same(jc.peaks_and_crash_metrics(model, 35 * KMH, 2.5), first)
    assert store.counts["loaded"] == 2 and store.counts["exported"] == 2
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


def _key_with_sources(package):
    """The key of one fixed call with the store's sources read from `package` (a copy of the
    `jaxcrash` folder), computed afresh."""
    store._environment_digest.cache_clear()
    arrays = (jax.ShapeDtypeStruct((3,), np.float64),)
    return store._call_key(_plus_one, jax.devices()[0], arrays, ())


def _append(path, text="\n# edited\n"):
    path.write_text(path.read_text() + text)


def test_the_key_holds_the_model_and_engine_sources_only(tmp_path, monkeypatch):
    """Editing or adding a module outside what the programs are traced from (a study, the
    command line) keeps every key; editing or adding one of the engine's or the model's
    modules, or a shared helper they import, changes it."""
    package = tmp_path / "jaxcrash"
    shutil.copytree(store.PACKAGE_ROOT, package, ignore=shutil.ignore_patterns("__pycache__"))
    try:
        with monkeypatch.context() as m:
            m.setattr(store, "PACKAGE_ROOT", package)
            first = _key_with_sources(package)
            assert first is not None and store.source_digest() == store.source_digest(
                store.PACKAGE_ROOT
            )
            _append(package / "cli.py")
            _append(next((package / "studies").rglob("*.py")))
            (package / "studies" / "added_study.py").write_text("X = 1\n")
            (package / "added_module.py").write_text("Y = 2\n")
            assert _key_with_sources(package) == first
            for changed in ("_engine/solve.py", "_model/params.py", "_units.py"):
                edited = package / changed
                original = edited.read_bytes()
                _append(edited)
                assert _key_with_sources(package) != first, changed
                edited.write_bytes(original)
                assert _key_with_sources(package) == first
            (package / "_engine" / "added.py").write_text("Z = 3\n")
            assert _key_with_sources(package) != first
    finally:
        store._environment_digest.cache_clear()  # the real sources' digest again


def _package_imports(path):
    """Modules of the package (`jaxcrash.x.y`) that the module at `path` imports."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {name for name in names if name.startswith("jaxcrash.")}


def test_the_key_holds_every_module_the_model_and_the_engine_import():
    """What the programs are traced from includes the shared helpers below the model and the
    engine (a constant of `jaxcrash._units` enters a traced program): every module of the
    package that `_model` or `_engine` imports, directly or through another, is among the
    store's sources."""
    root = store.PACKAGE_ROOT
    sources = set(store.traced_sources())
    todo = [p for p in sources if p.parts[len(root.parts)] in ("_model", "_engine")]
    seen = set()
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        for name in _package_imports(path):
            base = root.joinpath(*name.split(".")[1:])
            todo += [f for f in (base.with_suffix(".py"), base / "__init__.py") if f.is_file()]
    assert seen <= sources, sorted(str(p.relative_to(root)) for p in seen - sources)


def test_code_from_outside_the_package_is_keyed_by_its_source_file(tmp_path, monkeypatch):
    """A user's function or model subclass with the same name but an edited file gets a new
    key; code without a source file (typed into a notebook or `python -c`) gets none (the
    call then runs unstored), so no stale program of edited user code is ever run."""
    import importlib
    import types

    import equinox as eqx

    source = tmp_path / "user_code.py"
    text = (
        "import jaxcrash as jc\n"
        "def law(x):\n    return {} * x\n"
        "class UserModel(jc.ProposedModel):\n    pass\n"
    )
    source.write_text(text.format("2.0"))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "user_code", raising=False)
    module = importlib.import_module("user_code")
    device, x = jax.devices()[0], jax.numpy.arange(3.0)
    arrays, static = eqx.partition(module.UserModel(), eqx.is_array)
    before = [store._call_key(module.law, device, (x,), None),
              store._call_key(jc.peaks, device, arrays, static)]  # fmt: skip
    source.write_text(text.format("3.0"))
    after = [store._call_key(module.law, device, (x,), None),
             store._call_key(jc.peaks, device, arrays, static)]  # fmt: skip
    assert None not in before and before[0] != after[0] and before[1] != after[1]
    plain = eqx.partition(jc.ProposedModel(), eqx.is_array)
    assert store._call_key(jc.peaks, device, *plain) is not None  # jaxcrash's own: versioned

    typed_in = types.ModuleType("typed_in")
    exec("def law(x):\n    return x\n", typed_in.__dict__)
    monkeypatch.setitem(sys.modules, "typed_in", typed_in)
    assert store._call_key(typed_in.law, device, (x,), None) is None
