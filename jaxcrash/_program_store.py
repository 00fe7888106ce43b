"""Stored programs of the engine's untraced one-device calls, so a later process skips tracing.

The persistent compilation cache (`jaxcrash._runtime`) saves only XLA's compilation. Before
that, each new process traces the solve and lowers it to StableHLO. In a one-scenario
`jaxcrash simulate` on a 2-core machine, tracing takes about 1.5-1.8 s and lowering 0.6 s;
XLA's cached code then loads in 0.5 s. So the first untraced call of an ensemble on one device
is exported (`jax.export`) and its serialized program is stored in the cache folder
(`.../jaxcrash/programs`, `<key>.jaxprogram`), with the executable compiled from it (below).
A later process with the same call loads the executable; where there is none (another
machine), it deserializes the program, lowers only the call of it (about 0.3 s) and compiles
it.

**Key.** The program depends on the inputs' structure, shapes and dtypes, not on their values.
So the key is a SHA-256 of:
- the static part of the inputs (model structure, solver settings, windows) and the array
  leaves' types;
- the function's qualified name;
- the digest of the package's own source files;
- the versions of jax, jaxlib, diffrax, equinox and lineax;
- the JAX settings that change a trace (64-bit mode, matmul precision, dtype and rank
  promotion);
- the device's platform and kind.

Any change to the code or the libraries therefore gives a new key. Inputs whose static part
has no stable text (a closure, an object shown by address) are not stored; they run as before.
What the key cannot see is a function of the package replaced while it runs (a monkeypatch in
a test or a notebook): run such code with `JAXCRASH_CACHE=0`.

**Compiled executables.** Beside the program, the executable XLA compiled from it is stored
(`jax.experimental.serialize_executable`, in `<key>.jaxexe`), under a key that adds the
compiler options and the CPU's model and instruction-set flags. A later process loads it
directly (0.45 s for a one-scenario solve) and so also skips lowering the program and XLA's
cache lookup. Two things make that safe:
- Code that XLA loaded from JAX's persistent cache does not serialize whole (run after loading,
  it fails with "Function ... not found"). So a program whose executable is to be stored is
  compiled with that cache off, and a compile that hit the cache anyway is never stored.
- An executable that makes custom calls needs their function tables filled in. For jaxlib's
  LAPACK kernels (a linear solve, as in diffrax's implicit solvers) that happens only when a
  process lowers one, so a process that loads an executable fills it in first; without it the
  call crashes the process. Executables with any other custom call are not stored.

**Stages compiled together.** XLA compiles one program on one core, and releases the GIL
while it does. A call made of stages that run one after the other (`stored_stages`; the
engine's `StagedChunk`: a solve, then what is computed from its outputs) is stored as one
program per stage, each found or exported from the previous stage's output types, and those
that need compiling are compiled at once, one thread each. A one-scenario
`peaks_and_crash_metrics` (what `jaxcrash simulate` prints) compiles its solve in about 2 s and
its metrics in 0.5 s on a 2-core machine, against 2.6-2.8 s as one program.

**Shipped programs.** The package comes with the stored programs of `jaxcrash simulate` (its
solve and its metrics) for each model at its default settings (`jaxcrash/programs`, made by
`python -m jaxcrash._shipped_programs`), so that the first run on a new machine, with an
empty cache folder, skips tracing too (about 2.5 s of a 7.5 s start on a 2-core machine) and
only compiles. They are keyed as any stored program, so they serve only the package's own
sources with the library versions they were made with (`jaxcrash/programs/VERSIONS`); with
other versions, or other settings, the first run traces as before. A shipped program that is
used is copied into the user's store; one that does not load is passed over, never removed.

**Safety.** A stored program is StableHLO, with no machine code; an executable is for one
machine kind and one jaxlib. Files are written to a temporary name and then renamed into place.
An executable's bytes carry their SHA-256, checked before they reach XLA. A file that does not
load is removed, and the call is exported or compiled again. `JAXCRASH_CACHE=0` turns the
store off, shipped programs included, along with the compilation cache. The files are loaded
with `pickle`, as JAX's own cache does with compiled code, so the cache folder must be the
user's own.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import functools
import hashlib
import logging
import os
import pickle
import platform
import re
import tempfile
import zlib
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
from jax.experimental import serialize_executable
from jax.experimental.compilation_cache import compilation_cache

from . import _runtime

FORMAT = 2  # of the stored files; a change invalidates every stored program
MEMORY_SLOTS = 16  # compiled programs kept in this process (most recently used)
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_CUSTOM_CALL = re.compile(r"custom_call @([\w.$-]+)")
_PREPARED_CUSTOM_CALLS = re.compile(r"lapack_\w+")  # see `_prepare_custom_calls`
_CACHE_HIT = "/jax/compilation_cache/cache_hits"  # the event JAX records for each hit
_LIBRARIES = ("jax", "jaxlib", "diffrax", "equinox", "lineax")
# JAX settings that change what a trace produces.
_TRACE_CONFIG = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
)

# Programs that come with the package (see the module doc); `jaxcrash._shipped_programs`
# makes them.
SHIPPED_DIR = Path(__file__).resolve().parent / "programs"
log = logging.getLogger(__name__)
_compiled: collections.OrderedDict = collections.OrderedDict()
_failed: set[str] = set()  # keys whose export or load failed in this process
_keys: dict = {}  # the keys of the calls seen in this process (`_memo_key`)
# "exported", "loaded" (a program), "shipped" (a program that came with the package),
# "executable" (loaded), "reused", "unkeyed", "failed"
counts = collections.Counter()


def store_dir() -> Path | None:
    """The folder of stored programs, or None where `JAXCRASH_CACHE` turns caching off."""
    root = _runtime.cache_root()
    return None if root is None else root / "programs"


@functools.cache
def _environment_digest() -> str:
    """Digest of the package's sources and the libraries' versions (fixed for a process)."""
    digest = hashlib.sha256(f"format {FORMAT}".encode())
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        digest.update(str(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    for name, version in library_versions().items():
        digest.update(f"{name} {version}".encode())
    return digest.hexdigest()


def library_versions() -> dict[str, str]:
    """The installed versions of the libraries a program's key holds ("absent" for one that
    is not installed)."""
    from importlib import metadata

    versions = {}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def _describe(leaf) -> str:
    """Stable text of a static leaf: a function by its qualified name, anything else by repr."""
    if callable(leaf) and hasattr(leaf, "__qualname__") and not isinstance(leaf, type):
        return f"<function {leaf.__module__}.{leaf.__qualname__}>"
    return repr(leaf)


def _array_types(arrays) -> tuple:
    """(shape, dtype, weak type) of every array leaf: what a trace sees of the arrays."""
    return tuple(
        (x.shape, x.dtype, bool(getattr(x, "weak_type", False))) for x in jax.tree.leaves(arrays)
    )


def _trace_settings() -> tuple:
    return tuple(getattr(jax.config, name) for name in _TRACE_CONFIG)


def _call_key(fn, device, arrays, static) -> str | None:
    """The key of a call (see the module doc), or None where its static part has no stable
    text."""
    text = "\n".join(
        [
            _describe(fn),
            str(jax.tree.structure(static)),
            repr([_describe(leaf) for leaf in jax.tree.leaves(static)]),
            str(jax.tree.structure(arrays)),
            repr(_array_types(arrays)),
            repr(_trace_settings()),
            f"{device.platform} {device.device_kind}",
        ]
    )
    if _ADDRESS.search(text) or "<locals>" in text or "<lambda>" in text:
        return None
    return hashlib.sha256((_environment_digest() + text).encode()).hexdigest()


def _memo_key(fn, device, arrays, static) -> str | None:
    """`_call_key`, remembered for the process by the inputs' hashable structure (the same
    equality JAX's own jit cache uses for static arguments): computing the text of the static
    part takes a few ms, a lot next to one small solve."""
    static_leaves = jax.tree.leaves(static)
    try:
        fast = (
            fn,
            device,
            jax.tree.structure(static),
            tuple(map(type, static_leaves)),
            tuple(static_leaves),
            jax.tree.structure(arrays),
            _array_types(arrays),
            _trace_settings(),
        )
        if fast in _keys:
            return _keys[fast]
    except TypeError:  # an unhashable static leaf
        return _call_key(fn, device, arrays, static)
    _keys[fast] = key = _call_key(fn, device, arrays, static)
    return key


def _export(fn, arrays, static):
    """Export `fn(*combined inputs)` with its outputs flattened: (Exported, output skeleton)."""
    leaves, treedef = jax.tree.flatten(arrays)
    structure = {}

    def flat(*leaves):
        out = fn(*eqx.combine(jax.tree.unflatten(treedef, leaves), static))
        out_leaves, structure["tree"] = jax.tree.flatten(out)
        return out_leaves

    exported = jax.export.export(jax.jit(flat))(*leaves)
    skeleton = jax.tree.unflatten(structure["tree"], [0] * structure["tree"].num_leaves)
    return exported, skeleton


def _write(path: Path, payload: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read(path: Path, load, remove: bool = True):
    """`load(payload)` of a stored file, or None where there is none or it does not load (then
    it is removed, unless `remove` is false: a shipped program)."""
    try:
        payload = pickle.loads(path.read_bytes())
        if payload.get("format") != FORMAT:
            raise ValueError(f"format {payload.get('format')!r}")
        return load(payload)
    except FileNotFoundError:
        return None
    except Exception as error:  # noqa: BLE001  (a damaged or foreign file: make it again)
        log.warning("jaxcrash: stored program %s does not load (%s); making it again", path, error)
        if remove:
            path.unlink(missing_ok=True)
        return None


def _program_payload(exported, skeleton) -> bytes:
    return pickle.dumps(
        {"format": FORMAT, "program": bytes(exported.serialize()), "outputs": skeleton}
    )


def _load_program(payload):
    """(Exported, output skeleton) of a stored program."""
    return jax.export.deserialize(bytearray(payload["program"])), payload["outputs"]


@functools.cache
def _machine() -> str:
    """The CPU's architecture, model and instruction-set flags: what compiled code is for."""
    text = [platform.machine(), platform.processor()]
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        info = []
    for field in ("model name", "flags"):
        text += [line for line in info if line.startswith(field)][:1]
    return "\n".join(text)


def _executable_path(folder: Path, key: str, compiler_options) -> Path:
    text = f"{key}\n{sorted((compiler_options or {}).items())!r}\n{_machine()}"
    return folder / f"{hashlib.sha256(text.encode()).hexdigest()}.jaxexe"


def _prepare_custom_calls() -> None:
    """Fill in jaxlib's LAPACK function table, as lowering a linear solve does (private to
    jax; a jax without it raises, and the executable is then not used)."""
    from jax._src.lax import linalg

    linalg.initialize_lapack()


def _custom_calls(exported) -> list[str]:
    """The targets of a program's custom calls. Its bytecode names every kind of operation it
    holds, so a program without the words "custom_call" there has none, and its module is not
    printed as text to look for them (0.2-0.25 s for a one-scenario solve)."""
    if b"custom_call" not in exported.mlir_module_serialized:
        return []
    return sorted(set(_CUSTOM_CALL.findall(exported.mlir_module())))


def _storable(targets: list[str]) -> bool:
    """Whether the executable of a program with custom calls to `targets` can be stored: not
    where a new process cannot prepare one of them (`_prepare_custom_calls`)."""
    return all(_PREPARED_CUSTOM_CALLS.fullmatch(target) for target in targets)


def _executable_payload(compiled, targets: list[str], skeleton) -> bytes:
    """The stored form of a compiled executable (of a `_storable` program)."""
    executable, in_tree, out_tree = serialize_executable.serialize(compiled)
    return pickle.dumps(
        {
            "format": FORMAT,
            "executable": zlib.compress(executable, 1),
            "sha256": hashlib.sha256(executable).hexdigest(),
            "custom_calls": targets,
            "trees": (in_tree, out_tree),
            "outputs": skeleton,
        }
    )


def _load_executable(payload, device):
    """(compiled executable, output structure) of a stored executable, loaded on `device`."""
    executable = zlib.decompress(payload["executable"])
    if hashlib.sha256(executable).hexdigest() != payload["sha256"]:
        raise ValueError("damaged executable (its SHA-256 does not match)")
    if payload["custom_calls"]:
        _prepare_custom_calls()
    compiled = serialize_executable.deserialize_and_load(
        executable, *payload["trees"], execution_devices=[device]
    )
    return compiled, jax.tree.structure(payload["outputs"])


@contextlib.contextmanager
def _without_compilation_cache():
    """JAX's persistent compilation cache off for the compilations inside (the cache is set up
    again, as configured, for the next compilation after)."""
    enabled = jax.config.jax_enable_compilation_cache
    compilation_cache.reset_cache()
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        yield
    finally:
        compilation_cache.reset_cache()
        jax.config.update("jax_enable_compilation_cache", enabled)


def _compile(programs, compiler_options, fresh: bool):
    """[compiled program] of [(Exported, input leaves or their ShapeDtypeStructs)], and whether
    XLA compiled them all now. Several are compiled at once, one thread each: XLA releases
    the GIL and compiles one program on one core. `fresh`: compile without JAX's persistent
    compilation cache, for executables to be stored. Only fresh code is whole: an executable
    loaded from that cache and serialized again fails when run ("Function ... not found"); a
    cache hit is therefore detected and such code never stored."""
    hits = []

    def listen(event, **_):
        if event == _CACHE_HIT:
            hits.append(event)

    def compile_one(exported, leaves):
        return jax.jit(exported.call).lower(*leaves).compile(compiler_options)

    jax.monitoring.register_event_listener(listen)
    try:
        with _without_compilation_cache() if fresh else contextlib.nullcontext():
            if len(programs) == 1:
                compiled = [compile_one(*programs[0])]
            else:
                with concurrent.futures.ThreadPoolExecutor(len(programs)) as pool:
                    compiled = list(pool.map(lambda program: compile_one(*program), programs))
    finally:
        jax.monitoring.unregister_event_listener(listen)
    return compiled, not hits


def _store(path: Path, payload: bytes) -> None:
    try:
        _write(path, payload)
    except OSError as error:  # a read-only cache folder: run without storing
        log.info("jaxcrash: cannot store %s (%s)", path, error)


class _Pending(NamedTuple):
    """A call whose program is at hand (stored, shipped or exported now) but not compiled."""

    slot: tuple
    exported: jax.export.Exported
    skeleton: object
    executable_path: Path


def _lookup(key, fn, device, arrays, static, compiler_options, folder: Path):
    """A call's compiled program and output structure, from this process's memory or the
    stored executable; else a `_Pending` with its program, from the store, the shipped
    programs or exported now (and stored)."""
    slot = (key, repr(sorted((compiler_options or {}).items())))
    if slot in _compiled:
        _compiled.move_to_end(slot)
        counts["reused"] += 1
        return _compiled[slot]
    executable_path = _executable_path(folder, key, compiler_options)
    entry = _read(executable_path, functools.partial(_load_executable, device=device))
    if entry is not None:
        counts["executable"] += 1
        _remember(slot, entry)
        return entry
    path = folder / f"{key}.jaxprogram"
    found = _read(path, _load_program)
    if found is None and (shipped := SHIPPED_DIR / path.name).exists():
        found = _read(shipped, _load_program, remove=False)
        if found is not None:  # the user's store keeps its own copy, as of any program
            _store(path, shipped.read_bytes())
            counts["shipped"] += 1
    if found is None:
        exported, skeleton = _export(fn, arrays, static)
        _store(path, _program_payload(exported, skeleton))
        counts["exported"] += 1
    else:
        exported, skeleton = found
        counts["loaded"] += 1
    return _Pending(slot, exported, skeleton, executable_path)


def _remember(slot, entry) -> None:
    _compiled[slot] = entry
    while len(_compiled) > MEMORY_SLOTS:
        _compiled.popitem(last=False)


def _compile_pending(pending: list, leaves: list, compiler_options) -> list:
    """Compile the `_Pending` calls together (inputs `leaves`, one list each), store their
    executables (all, or none where one makes custom calls a new process cannot prepare),
    and return their (compiled program, output structure)."""
    targets = [_custom_calls(p.exported) for p in pending]
    storable = all(map(_storable, targets))
    programs = [(p.exported, x) for p, x in zip(pending, leaves, strict=True)]
    compiled, fresh = _compile(programs, compiler_options, fresh=storable)
    entries = []
    for p, code, calls in zip(pending, compiled, targets, strict=True):
        try:
            if storable and fresh:
                _store(p.executable_path, _executable_payload(code, calls, p.skeleton))
        except Exception as error:  # noqa: BLE001  (not serializable: the program still serves)
            log.info("jaxcrash: executable not stored (%s: %s)", type(error).__name__, error)
        entry = (code, jax.tree.structure(p.skeleton))
        _remember(p.slot, entry)
        entries.append(entry)
    return entries


def _output_spec(found) -> object:
    """The outputs of a call as ShapeDtypeStructs, without running it: from its program's
    output types (`_Pending`) or its compiled program's. None is weakly typed: a compiled
    program's description of its outputs drops the weak types its program's output types
    keep, and the next stage's key must be the same either way. (Its program then treats a
    weakly typed input as strongly typed, which changes nothing for the engine's stages: the
    weak ones are integer status codes and step counts, only compared.)"""
    if isinstance(found, _Pending):
        avals, tree = found.exported.out_avals, jax.tree.structure(found.skeleton)
    else:
        compiled, tree = found
        avals = jax.tree.leaves(compiled.out_info)
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in avals]
    return jax.tree.unflatten(tree, specs)


def _is_input(leaf) -> bool:
    """An array input of a call, or a stand-in for one (the outputs of an earlier stage)."""
    return eqx.is_array(leaf) or isinstance(leaf, jax.ShapeDtypeStruct)


def _usable(device) -> Path | None:
    """The store folder where a call on `device` can go through it, else None."""
    folder = store_dir()
    if folder is None or jax.config.jax_disable_jit or device != jax.devices()[0]:
        return None
    return folder


def stored_call(fn, device, args, compiler_options=None, fallback=None):
    """`fn(*args)` on `device` through a stored program (see the module doc).

    `args` is a tuple of pytrees (arrays and static leaves). Where the call cannot be stored
    (caching off, jit disabled, a device other than the default one, inputs without a stable
    key), or exporting it fails, `fallback(*args)` runs instead (default: `fn`)."""
    fallback = fallback or fn
    return stored_stages([(fn, args)], device, compiler_options, lambda: fallback(*args))


def stored_stages(stages, device, compiler_options, fallback):
    """The last output of calls that run one after the other, each through a stored program,
    compiled together (`_compile`: at once, one core each).

    `stages` is [(fn, args)]; every stage after the first is called as `fn(*args, previous
    stage's output)`. Its program is found or exported from the previous outputs' types, so
    nothing runs before all are compiled. Where any stage cannot be stored (as in
    `stored_call`), `fallback()` runs instead."""
    folder = _usable(device)
    if folder is None:
        return fallback()
    found, keys, stage_arrays, previous = [], [], [], None
    try:
        for index, (fn, args) in enumerate(stages):
            inputs = args if index == 0 else (*args, previous)
            arrays, static = eqx.partition(inputs, _is_input)
            key = _memo_key(fn, device, arrays, static)
            if key is None:
                counts["unkeyed"] += 1
                return fallback()
            if key in _failed:
                return fallback()
            keys.append(key)
            stage_arrays.append(arrays)
            found.append(_lookup(key, fn, device, arrays, static, compiler_options, folder))
            previous = _output_spec(found[-1])
        pending = [(i, f) for i, f in enumerate(found) if isinstance(f, _Pending)]
        if pending:
            leaves = [jax.tree.leaves(stage_arrays[i]) for i, _ in pending]
            entries = _compile_pending([f for _, f in pending], leaves, compiler_options)
            for (i, _), entry in zip(pending, entries, strict=True):
                found[i] = entry
    except Exception as error:  # noqa: BLE001  (not exportable: the fallback raises what is real)
        counts["failed"] += 1
        _failed.update(keys)  # not tried again in this process
        log.info("jaxcrash: call not stored (%s: %s)", type(error).__name__, error)
        return fallback()
    out = None
    for index, ((_, args), (compiled, out_tree)) in enumerate(zip(stages, found, strict=True)):
        inputs = args if index == 0 else (*args, out)
        leaves = jax.tree.leaves(eqx.filter(inputs, eqx.is_array))
        out = jax.tree.unflatten(out_tree, compiled(*leaves))
    return out
