"""The cache folder is a trust boundary (`jaxcrash._runtime`, `jaxcrash._xla_cache`): it is
made owner-only, refused when another user owns it or others can write to it, and nothing in
JAX's compilation cache is used unless it names the key it is looked up under."""

import json
import os
import pickle
import subprocess
import sys

import pytest

from jaxcrash import _runtime, _xla_cache


@pytest.fixture
def fresh_trust(monkeypatch):
    """`_runtime`'s per-process memory of trusted folders, emptied for the test."""
    _runtime._trusted.cache_clear()
    yield
    _runtime._trusted.cache_clear()


def test_a_new_cache_folder_is_owner_only(tmp_path, monkeypatch, fresh_trust):
    monkeypatch.setenv("JAXCRASH_CACHE", str(tmp_path / "cache"))
    folder = _runtime.trusted_cache_folder("programs")
    assert folder == tmp_path / "cache" / "programs"
    for path in (folder, folder.parent):
        assert path.stat().st_mode & 0o777 == 0o700


@pytest.mark.skipif(not hasattr(os, "getuid"), reason="POSIX ownership and modes")
@pytest.mark.parametrize("problem", ["group-writable", "world-writable", "other owner", "file"])
def test_an_untrusted_cache_folder_is_not_used(tmp_path, monkeypatch, fresh_trust, caplog, problem):
    root = tmp_path / "cache"
    if problem == "file":
        root.write_text("not a folder")
    else:
        root.mkdir(mode=0o700)
    if problem == "group-writable":
        root.chmod(0o770)
    elif problem == "world-writable":
        root.chmod(0o707)
    elif problem == "other owner":
        owner = root.stat().st_uid
        monkeypatch.setattr(os, "getuid", lambda: owner + 1)
    monkeypatch.setenv("JAXCRASH_CACHE", str(root))
    with caplog.at_level("WARNING", logger="jaxcrash"):
        assert _runtime.trusted_cache_folder("programs") is None
        assert _runtime.trusted_cache_folder("xla") is None
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and str(root) in warnings[0].getMessage()
    assert "\n" not in warnings[0].getMessage()
    if problem != "file":
        assert not (root / "programs").exists() and not (root / "xla").exists()


def test_an_untrusted_subfolder_is_not_used(tmp_path, monkeypatch, fresh_trust):
    root = tmp_path / "cache"
    (root / "xla").mkdir(parents=True, mode=0o700)
    root.chmod(0o700)
    (root / "xla").chmod(0o777)
    monkeypatch.setenv("JAXCRASH_CACHE", str(root))
    assert _runtime.trusted_cache_folder("xla") is None
    assert _runtime.trusted_cache_folder("programs") == root / "programs"


def test_keyed_entries_refuse_another_key_damage_and_bare_entries():
    store = {}

    class Base:
        _path = "somewhere"

        def get(self, key):
            return store.get(key)

        def put(self, key, value):
            store[key] = value

    cache = _xla_cache.KeyedEntries(Base())
    cache.put("a", b"executable of a")
    cache.put("b", b"executable of b")
    assert cache.get("a") == b"executable of a" and cache._path == "somewhere"
    store["b"] = store["a"]  # a valid entry of another computation under b's name
    assert cache.get("b") is None
    store["a"] = store["a"][:-1] + b"!"  # one byte changed
    assert cache.get("a") is None
    store["a"] = b"a bare entry, or anything else"
    assert cache.get("a") is None and cache.get("missing") is None


_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp
import jaxcrash
which = sys.argv[1]
if which == "a":
    out = jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.arange(3.0))
else:
    out = jax.jit(lambda x, y: (x @ y).sum(axis=0))(jnp.ones((4, 4)), jnp.ones((4, 2)))
print(json.dumps(out.tolist()))
"""


def _run(which, cache):
    env = dict(os.environ, JAXCRASH_CACHE=str(cache))
    return subprocess.run(
        [sys.executable, "-c", _SCRIPT, which], env=env, capture_output=True, text=True
    )


def test_a_foreign_or_malicious_compilation_cache_entry_falls_back(tmp_path):
    """In new processes: a valid executable of another computation copied under this one's
    name (which a bare JAX cache loads and runs, failing on every later call), and a pickle
    that would create a file when unpickled, are both passed over; the computation is compiled
    again, with the right answer, and the entry replaced."""
    cache = tmp_path / "cache"
    assert _run("a", cache).returncode == 0
    xla = cache / "xla"
    entries_a = {p.name for p in xla.iterdir()}
    expected = _run("b", cache)
    assert expected.returncode == 0
    entries_b = sorted(p for p in xla.iterdir() if p.name not in entries_a)
    assert entries_b
    some_a = xla / sorted(entries_a)[0]
    for path in entries_b:
        path.write_bytes(some_a.read_bytes())
    foreign = _run("b", cache)
    assert foreign.returncode == 0, foreign.stderr[-2000:]
    assert json.loads(foreign.stdout) == json.loads(expected.stdout)
    assert "another computation" in foreign.stderr

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    for path in entries_b:
        path.write_bytes(pickle.dumps(Payload()))
    planted = _run("b", cache)
    assert planted.returncode == 0, planted.stderr[-2000:]
    assert json.loads(planted.stdout) == json.loads(expected.stdout)
    assert not marker.exists()
    again = _run("b", cache)  # the entries were replaced: no warning now
    assert again.returncode == 0 and "not used" not in again.stderr
