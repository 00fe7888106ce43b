"""Stored programs of the engine's untraced one-device calls, so a later process skips tracing.

The persistent compilation cache (`jaxcrash._runtime`) saves only XLA's compilation. Before
that, each new process traces the solve and lowers it to StableHLO. In a one-scenario
`jaxcrash simulate` on a 2-core machine, tracing takes about 1.8 s and lowering 0.7 s; XLA's
cached code then loads in 0.5 s. So the first untraced call of an ensemble on one device is
exported (`jax.export`) and its serialized program is stored in the cache folder
(`.../jaxcrash/programs`). A later process with the same call deserializes it, lowers only
the call of it (about 0.3 s) and takes the compiled code from XLA's cache.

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

**Safety.** A stored program is only StableHLO: it holds no machine code. Files are written
to a temporary name and then renamed into place. A file that does not load is removed, and the
call is exported again. `JAXCRASH_CACHE=0` turns the store off along with the compilation
cache. A program file is loaded with `pickle`, as JAX's own cache does with compiled code, so
the cache folder must be the user's own.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import logging
import os
import pickle
import re
import tempfile
from pathlib import Path

import equinox as eqx
import jax

from . import _runtime

FORMAT = 1  # of the stored files; a change invalidates every stored program
MEMORY_SLOTS = 16  # compiled programs kept in this process (most recently used)
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_LIBRARIES = ("jax", "jaxlib", "diffrax", "equinox", "lineax")
# JAX settings that change what a trace produces.
_TRACE_CONFIG = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
)

log = logging.getLogger(__name__)
_compiled: collections.OrderedDict = collections.OrderedDict()
_failed: set[str] = set()  # keys whose export or load failed in this process
_keys: dict = {}  # the keys of the calls seen in this process (`_memo_key`)
counts = collections.Counter()  # "exported", "loaded", "reused", "unkeyed", "failed"


def store_dir() -> Path | None:
    """The folder of stored programs, or None where `JAXCRASH_CACHE` turns caching off."""
    root = _runtime.cache_root()
    return None if root is None else root / "programs"


@functools.cache
def _environment_digest() -> str:
    """Digest of the package's sources and the libraries' versions (fixed for a process)."""
    from importlib import metadata

    digest = hashlib.sha256(f"format {FORMAT}".encode())
    package = Path(__file__).resolve().parent
    for path in sorted(package.rglob("*.py")):
        digest.update(str(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    for name in _LIBRARIES:
        try:
            digest.update(f"{name} {metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            digest.update(f"{name} absent".encode())
    return digest.hexdigest()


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


def _write(path: Path, exported, skeleton) -> None:
    payload = pickle.dumps(
        {"format": FORMAT, "program": bytes(exported.serialize()), "outputs": skeleton}
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read(path: Path):
    """(Exported, output skeleton) from a stored file, or None where there is none or it does
    not load (then it is removed)."""
    try:
        payload = pickle.loads(path.read_bytes())
        if payload.get("format") != FORMAT:
            raise ValueError(f"format {payload.get('format')!r}")
        return jax.export.deserialize(bytearray(payload["program"])), payload["outputs"]
    except FileNotFoundError:
        return None
    except Exception as error:  # noqa: BLE001  (a damaged or foreign file: export again)
        log.warning("jaxcrash: stored program %s does not load (%s); exporting again", path, error)
        path.unlink(missing_ok=True)
        return None


def _program(key, fn, arrays, static, compiler_options, folder: Path):
    """The compiled program of a call and its output structure: from this process's memory,
    from the store, or exported now (and stored)."""
    slot = (key, repr(sorted((compiler_options or {}).items())))
    if slot in _compiled:
        _compiled.move_to_end(slot)
        counts["reused"] += 1
        return _compiled[slot]
    path = folder / f"{key}.jaxprogram"
    found = _read(path)
    if found is None:
        exported, skeleton = _export(fn, arrays, static)
        try:
            _write(path, exported, skeleton)
        except OSError as error:  # a read-only cache folder: run without storing
            log.info("jaxcrash: cannot store program in %s (%s)", folder, error)
        counts["exported"] += 1
    else:
        exported, skeleton = found
        counts["loaded"] += 1
    leaves = jax.tree.leaves(arrays)
    compiled = jax.jit(exported.call).lower(*leaves).compile(compiler_options)
    entry = (compiled, jax.tree.structure(skeleton))
    _compiled[slot] = entry
    while len(_compiled) > MEMORY_SLOTS:
        _compiled.popitem(last=False)
    return entry


def stored_call(fn, device, args, compiler_options=None, fallback=None):
    """`fn(*args)` on `device` through a stored program (see the module doc).

    `args` is a tuple of pytrees (arrays and static leaves). Where the call cannot be stored
    (caching off, jit disabled, a device other than the default one, inputs without a stable
    key), or exporting it fails, `fallback(*args)` runs instead (default: `fn`)."""
    fallback = fallback or fn
    folder = store_dir()
    if folder is None or jax.config.jax_disable_jit or device != jax.devices()[0]:
        return fallback(*args)
    arrays, static = eqx.partition(args, eqx.is_array)
    key = _memo_key(fn, device, arrays, static)
    if key is None:
        counts["unkeyed"] += 1
        return fallback(*args)
    if key in _failed:
        return fallback(*args)
    try:
        compiled, out_tree = _program(key, fn, arrays, static, compiler_options, folder)
    except Exception as error:  # noqa: BLE001  (not exportable: the fallback raises what is real)
        counts["failed"] += 1
        _failed.add(key)  # not tried again in this process
        log.info("jaxcrash: call not stored (%s: %s)", type(error).__name__, error)
        return fallback(*args)
    return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(arrays)))
