"""Stored programs of the engine's untraced one-device calls, so a later process skips tracing.

JAX's persistent compilation cache (`jaxcrash._runtime`) saves XLA's compilation, but each new
process would still trace the solve and lower it to StableHLO, most of a cached start. So the
first untraced call of an ensemble on one device is exported (`jax.export`) and its program is
stored in the cache folder (`<cache>/programs/<key>.jaxprogram`). A later process with the same
call deserializes the program, lowers only the call of it and compiles it, which JAX's
persistent cache then answers. (`docs/decisions/0001-program-store.md` gives the measurements
behind keeping this store next to JAX's cache.)

**Key.** The program depends on the inputs' structure, shapes and dtypes, not on their values.
So the key is a SHA-256 of:
- the static part of the inputs (model structure, solver settings, windows) and the array
  leaves' types;
- the function's qualified name;
- the digest of the sources a program is traced from (`source_digest`): the model's and the
  engine's subpackages and the package's modules they import (`TRACED_SOURCES`), not the
  studies, the command line or the docs;
- the versions of jax, jaxlib, diffrax, equinox, lineax and optimistix;
- the JAX settings that change a trace (64-bit mode, matmul precision, dtype and rank
  promotion);
- the device's platform and kind.

Any change to the model's or the engine's code or to the libraries therefore gives a new key;
an edit of a study, the command line or a document keeps every stored program. Inputs whose
static part has no stable text (a closure, an object shown by address) are not stored; they
run as before.
Code from outside the package that a call traces (a model subclass, a voltage law or a
function of the caller's own, or any node type of the inputs) is keyed by the source file of
its module (`_foreign_sources`); where it has none (code typed into a notebook or `python -c`),
the call runs unstored. What the key cannot see is a function replaced while the process
runs (a monkeypatch in a test or a notebook): run such code with `JAXCRASH_CACHE=0`.

**What is read back, and what can run.** A stored file is a line of text naming the format,
a JSON header, and the bytes of `jax.export`'s own serialization (a flatbuffer holding
StableHLO, with no machine code and no Python objects). Nothing is unpickled and nothing read
back runs Python code on load. The output structure travels inside the serialized program:
its node types are jaxcrash's own classes, named in the header and resolved only inside the
`jaxcrash` package (anything else is refused). A file is used only where its header holds the
key it was looked up under (a file of another call renamed into place is refused) and its
bytes match the header's SHA-256. The folder itself is checked by `jaxcrash._runtime` (owned
by the user, not writable by others) before anything in it is read.

**Failures.** Whatever goes wrong with a stored file (missing, damaged, foreign, of another
format or version, failing to deserialize or to compile) is logged as one warning, the file
is removed, and the call is traced and compiled as if there were no store. A call that cannot
be exported runs unstored. The store never raises.

**LAPACK.** A program whose custom calls are jaxlib's LAPACK kernels needs their function
table filled in before it runs, which a process does only when it lowers a linear solve; the
call of a deserialized program lowers none, so the table is filled in first
(`_prepare_custom_calls`). Programs with any other custom call are not stored.

**Memory.** The most recently used `MEMORY_SLOTS` compiled programs are kept in the process;
`clear_memory()` drops them (with `jax.clear_caches()`, it frees every compiled program).
"""

from __future__ import annotations

import collections
import functools
import hashlib
import importlib
import json
import logging
import os
import re
import sys
import tempfile
from pathlib import Path

import equinox as eqx
import jax

from jaxcrash import _runtime

FORMAT = 3  # of the stored files; a change invalidates every stored program
MAGIC = b"jaxcrash-program\n"  # first line of a stored file
MEMORY_SLOTS = 16  # compiled programs kept in this process (most recently used)
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_CUSTOM_CALL = re.compile(r"custom_call @([\w.$-]+)")
_PREPARED_CUSTOM_CALLS = re.compile(r"lapack_\w+")  # see `_prepare_custom_calls`
_LIBRARIES = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix")
_PACKAGE = __name__.partition(".")[0]  # "jaxcrash": the only home of a stored node type
# JAX settings that change what a trace produces.
_TRACE_CONFIG = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
)

log = logging.getLogger(__name__)
_compiled: collections.OrderedDict = collections.OrderedDict()
_failed: set[str] = set()  # keys whose export failed in this process
_keys: dict = {}  # the keys of the calls seen in this process (`_memo_key`)
_registered: dict[type, str] = {}  # node types registered for jax.export's serialization
# "exported", "loaded" (a stored program), "reused" (in memory), "unkeyed", "failed",
# "refused" (a stored file that was not used)
counts = collections.Counter()


def store_dir() -> Path | None:
    """The folder of stored programs, or None where the cache is off or not trusted
    (`jaxcrash._runtime.trusted_cache_folder`)."""
    return _runtime.trusted_cache_folder("programs")


def clear_memory() -> None:
    """Forget the compiled programs and keys this process holds (the stored files stay)."""
    _compiled.clear()
    _keys.clear()
    _failed.clear()


# What a stored program is traced from: the model's and the engine's subpackages and the
# modules of the package that they import (the shared helpers below them, such as
# `jaxcrash._units`, whose constants enter a traced program; `tests/test_program_store.py`
# checks that none is missing). An edit there makes stored programs stale; an edit anywhere
# else (the studies, the command line, the docs) does not.
TRACED_SOURCES = ("_model", "_engine", "_units.py", "_bounds.py", "_runtime.py", "_xla_cache.py")
PACKAGE_ROOT = Path(__file__).resolve().parent.parent  # the `jaxcrash` folder


def traced_sources(package: Path | None = None) -> list[Path]:
    """The source files of `TRACED_SOURCES` in `package` (default `PACKAGE_ROOT`): every
    `.py` file of the subpackages, then the modules, in that order."""
    package = PACKAGE_ROOT if package is None else package
    files = []
    for name in TRACED_SOURCES:
        path = package / name
        if path.is_dir():
            files += sorted(path.rglob("*.py"))
        elif path.is_file():
            files.append(path)
    return files


def source_digest(package: Path | None = None) -> str:
    """SHA-256 of `traced_sources(package)`: each file's path in the package and its bytes.
    An edit of any other file (a study, the command line, a document) leaves it unchanged."""
    package = PACKAGE_ROOT if package is None else package
    digest = hashlib.sha256()
    for path in traced_sources(package):
        digest.update(path.relative_to(package).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


@functools.cache
def _environment_digest() -> str:
    """Digest of the traced sources (`source_digest`) and the libraries' versions, fixed for a
    process (computed once)."""
    digest = hashlib.sha256(f"format {FORMAT}".encode())
    digest.update(source_digest().encode())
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


# Top-level packages whose code a key covers by their versions (`_LIBRARIES`) or that do not
# change: their node types and functions need no source digest.
_VERSIONED = frozenset((*_LIBRARIES, "jaxcrash", "builtins", "numpy", "ml_dtypes"))


def _tree_types(treedef, found: set) -> set:
    """The node types of a tree structure, all levels."""
    node = treedef.node_data()
    if node is not None:
        found.add(node[0])
    for child in treedef.children():
        _tree_types(child, found)
    return found


def _foreign_sources(fn, arrays, static) -> str | None:
    """Digest of the source files of the modules outside jaxcrash and the versioned libraries
    whose code the call traces (the function, static functions, node types and their bases),
    or None where such a module has no source file (then the call is not stored)."""
    objects = [fn, *(leaf for leaf in jax.tree.leaves(static) if callable(leaf))]
    for tree in (static, arrays):
        for cls in _tree_types(jax.tree.structure(tree), set()):
            objects += list(cls.__mro__)
    modules = {getattr(obj, "__module__", None) or "builtins" for obj in objects}
    digest = hashlib.sha256()
    skip = _VERSIONED | sys.stdlib_module_names
    for name in sorted(m for m in modules if m.partition(".")[0] not in skip):
        path = getattr(sys.modules.get(name), "__file__", None)
        if not path or not os.path.isfile(path):
            return None
        digest.update(f"{name}\n".encode())
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()


def _call_key(fn, device, arrays, static) -> str | None:
    """The key of a call (see the module doc), or None where its static part has no stable
    text or it traces code without a source file."""
    foreign = _foreign_sources(fn, arrays, static)
    if foreign is None:
        return None
    text = "\n".join(
        [
            foreign,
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


def _export(fn, arrays, static) -> jax.export.Exported:
    """Export `fn(*combined inputs)`, called with the array leaves of the inputs."""
    leaves, treedef = jax.tree.flatten(arrays)

    def flat(*leaves):
        return fn(*eqx.combine(jax.tree.unflatten(treedef, leaves), static))

    return jax.export.export(jax.jit(flat))(*leaves)


# ---- the output structure: jaxcrash's node types in jax.export's serialization ---------------

try:  # the placeholder of an unset field in an Equinox module's static data
    from equinox._module._flatten import MISSING as _EQX_MISSING
except ImportError:  # another equinox: modules with such placeholders are not stored
    _EQX_MISSING = object()


def _to_plain(value):
    """JSON-ready form of a node's static data: numbers, strings, None, lists (tuples are
    marked), Equinox's unset-field placeholder. Anything else raises TypeError (not stored)."""
    if value is _EQX_MISSING:
        return {"missing": True}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (tuple, list)):
        return {"tuple" if isinstance(value, tuple) else "list": [_to_plain(v) for v in value]}
    raise TypeError(f"static data of type {type(value).__name__} is not stored")


def _from_plain(value):
    if isinstance(value, dict):
        (kind, inner), = value.items()
        if kind == "missing":
            return _EQX_MISSING
        items = [_from_plain(v) for v in inner]
        return tuple(items) if kind == "tuple" else items
    return value


def _serialized_name(nodetype: type) -> str:
    return f"{nodetype.__module__}:{nodetype.__qualname__}"


def _register(nodetype: type) -> str:
    """Register one of jaxcrash's node types for jax.export's serialization (once); returns
    its serialized name. A type from outside the package raises ValueError."""
    if nodetype in _registered:
        return _registered[nodetype]
    module = nodetype.__module__
    if module != _PACKAGE and not module.startswith(_PACKAGE + "."):
        raise ValueError(f"output node type {module}.{nodetype.__qualname__} is not jaxcrash's")
    name = _serialized_name(nodetype)
    if issubclass(nodetype, tuple) and hasattr(nodetype, "_fields"):
        jax.export.register_namedtuple_serialization(nodetype, serialized_name=name)
    else:
        jax.export.register_pytree_node_serialization(
            nodetype,
            serialized_name=name,
            serialize_auxdata=lambda aux: json.dumps(_to_plain(aux)).encode(),
            deserialize_auxdata=lambda data: _from_plain(json.loads(data)),
        )
    _registered[nodetype] = name
    return name


def _node_types(treedef) -> set[type]:
    """The custom node types in a tree structure (not tuple, list, dict or None)."""
    data = treedef.node_data()
    if data is None:  # a leaf
        return set()
    found = set() if data[0] in (tuple, list, dict, type(None)) else {data[0]}
    for child in treedef.children():
        found |= _node_types(child)
    return found


def _resolve(name: str) -> type:
    """The jaxcrash class a serialized name gives ("jaxcrash.module:Qual.Name"); a name outside
    the package, or that is not a class, raises ValueError."""
    module, _, qualname = name.partition(":")
    if module != _PACKAGE and not module.startswith(_PACKAGE + "."):
        raise ValueError(f"node type {name!r} is not jaxcrash's")
    target = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part)
    if not isinstance(target, type) or _serialized_name(target) != name:
        raise ValueError(f"node type {name!r} is not a class of jaxcrash")
    return target


# ---- stored files --------------------------------------------------------------------------


def _payload(key: str, exported: jax.export.Exported) -> bytes:
    """The stored form of a program (see the module doc); raises where it cannot be stored."""
    names = sorted(_register(t) for t in _node_types(exported.out_tree))
    program = bytes(exported.serialize())
    header = {
        "format": FORMAT,
        "key": key,
        "sha256": hashlib.sha256(program).hexdigest(),
        "node_types": names,
    }
    return MAGIC + json.dumps(header).encode() + b"\n" + program


def _load(data: bytes, key: str) -> jax.export.Exported:
    """The program of a stored file looked up under `key`; raises ValueError where the file is
    not one, is of another format or call, or is damaged."""
    if not data.startswith(MAGIC):
        raise ValueError("not a stored program")
    line, sep, program = data[len(MAGIC) :].partition(b"\n")
    header = json.loads(line) if sep else None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError("another format")
    if header.get("key") != key:
        raise ValueError("it is the program of another call")
    if hashlib.sha256(program).hexdigest() != header.get("sha256"):
        raise ValueError("damaged (its SHA-256 does not match)")
    for name in header.get("node_types", []):
        _register(_resolve(name))
    return jax.export.deserialize(bytearray(program))


def _refuse(path: Path, reason) -> None:
    """A stored file that is not used: one warning, and the file removed (it is made again)."""
    counts["refused"] += 1
    log.warning("jaxcrash: stored program %s is not used (%s); making it again", path, reason)
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def _read(path: Path, key: str) -> jax.export.Exported | None:
    """The stored program at `path`, or None where there is none or it is refused."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as error:
        _refuse(path, error)
        return None
    try:
        return _load(data, key)
    except Exception as error:  # noqa: BLE001  (a damaged or foreign file: make it again)
        _refuse(path, f"{type(error).__name__}: {error}")
        return None


def _write(path: Path, payload: bytes) -> None:
    """`payload` at `path`, complete or not at all (written under a temporary name, then
    renamed), readable by the owner only."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _store(path: Path, key: str, exported) -> None:
    try:
        _write(path, _payload(key, exported))
    except Exception as error:  # noqa: BLE001  (not storable, or a read-only folder: run on)
        log.info("jaxcrash: program not stored (%s: %s)", type(error).__name__, error)


# ---- compiling -----------------------------------------------------------------------------


def _prepare_custom_calls() -> None:
    """Fill in jaxlib's LAPACK function table, as lowering a linear solve does (private to
    jax; a jax without it raises, and the program is then not used)."""
    from jax._src.lax import linalg

    linalg.initialize_lapack()


def _custom_calls(exported) -> list[str]:
    """The targets of a program's custom calls. Its bytecode names every kind of operation it
    holds, so a program without the words "custom_call" there has none, and its module is not
    printed as text to look for them."""
    if b"custom_call" not in exported.mlir_module_serialized:
        return []
    return sorted(set(_CUSTOM_CALL.findall(exported.mlir_module())))


def _storable(targets: list[str]) -> bool:
    """Whether a program with custom calls to `targets` can be stored: not where a new process
    cannot prepare one of them (`_prepare_custom_calls`)."""
    return all(_PREPARED_CUSTOM_CALLS.fullmatch(target) for target in targets)


def _lookup(key, fn, device, arrays, static, compiler_options, folder: Path):
    """A call's compiled program: from this process's memory, else compiled from its stored
    program, else exported now (and stored) and compiled. JAX's persistent cache answers the
    compilation where it holds it. A stored program that does not compile for these inputs is
    refused (`_refuse`) and the call exported again."""
    slot = (key, repr(sorted((compiler_options or {}).items())))
    if slot in _compiled:
        _compiled.move_to_end(slot)
        counts["reused"] += 1
        return _compiled[slot]
    leaves = jax.tree.leaves(arrays)
    path = folder / f"{key}.jaxprogram"
    exported = _read(path, key)
    if exported is not None:
        try:
            compiled = _compile(exported, leaves, compiler_options)
            counts["loaded"] += 1
        except Exception as error:  # noqa: BLE001  (a foreign or damaged program)
            _refuse(path, f"{type(error).__name__}: {error}")
            exported = None
    if exported is None:
        exported = _export(fn, arrays, static)
        counts["exported"] += 1
        if _storable(_custom_calls(exported)):
            _store(path, key, exported)
        compiled = _compile(exported, leaves, compiler_options)
    _compiled[slot] = compiled
    while len(_compiled) > MEMORY_SLOTS:
        _compiled.popitem(last=False)
    return compiled


def _compile(exported, leaves, compiler_options):
    """The compiled call of a program for inputs `leaves` (arrays or ShapeDtypeStructs)."""
    if _custom_calls(exported):
        _prepare_custom_calls()
    return jax.jit(exported.call).lower(*leaves).compile(compiler_options)


def _output_spec(compiled) -> object:
    """The outputs of a compiled call as ShapeDtypeStructs, without running it. Weak types are
    dropped, so the next stage's key is the same in every process. (Its program then treats a
    weakly typed input as strongly typed, which changes nothing for the engine's stages: the
    weak ones are integer status codes and step counts, only compared.)"""
    info = compiled.out_info
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), info)


def _is_input(leaf) -> bool:
    """An array input of a call, or a stand-in for one (the outputs of an earlier stage)."""
    return eqx.is_array(leaf) or isinstance(leaf, jax.ShapeDtypeStruct)


def _usable(device) -> Path | None:
    """The store folder where a call on `device` can go through it, else None."""
    if jax.config.jax_disable_jit or device != jax.devices()[0]:
        return None
    return store_dir()


def stored_call(fn, device, args, compiler_options=None, fallback=None):
    """`fn(*args)` on `device` through a stored program (see the module doc).

    `args` is a tuple of pytrees (arrays and static leaves). Where the call cannot be stored
    (caching off or not trusted, jit disabled, a device other than the default one, inputs
    without a stable key), or exporting it fails, `fallback(*args)` runs instead (default:
    `fn`)."""
    fallback = fallback or fn
    return stored_stages([(fn, args)], device, compiler_options, lambda: fallback(*args))


def stored_stages(stages, device, compiler_options, fallback):
    """The last output of calls that run one after the other, each through a stored program.

    `stages` is [(fn, args)]; every stage after the first is called as `fn(*args, previous
    stage's output)`. Its program is found or exported from the previous outputs' types, so
    nothing runs before all are compiled. Where any stage cannot be stored (as in
    `stored_call`), `fallback()` runs instead."""
    folder = _usable(device)
    if folder is None:
        return fallback()
    compiled, keys, previous = [], [], None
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
            compiled.append(_lookup(key, fn, device, arrays, static, compiler_options, folder))
            previous = _output_spec(compiled[-1])
    except Exception as error:  # noqa: BLE001  (not exportable: the fallback raises what is real)
        counts["failed"] += 1
        _failed.update(keys)  # not tried again in this process
        log.info("jaxcrash: call not stored (%s: %s)", type(error).__name__, error)
        return fallback()
    out = None
    for index, ((_, args), program) in enumerate(zip(stages, compiled, strict=True)):
        inputs = args if index == 0 else (*args, out)
        out = program(*jax.tree.leaves(eqx.filter(inputs, eqx.is_array)))
    return out
