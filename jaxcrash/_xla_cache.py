"""JAX's persistent compilation cache, with entries that name their own key.

JAX stores each compiled executable in a file named by its key and trusts the name: a valid
executable of another computation copied under that name is loaded and run, and every later
call of the computation fails (an output layout or shape error) or, where the shapes happen to
match, computes something else. In the folder jaxcrash configures (`jaxcrash._runtime`),
every entry is therefore written as

    b"jaxcrash-xla 1\\n" + key + b"\\n" + SHA-256 of the entry (hex) + b"\\n" + JAX's entry

and read back only where the key and the digest match; any other file under that name (another
computation's entry, a damaged one, a bare JAX entry or anything else) is passed over with one
warning, as a cache miss, and removed: JAX compiles again and writes the entry anew (its file
cache never replaces a file that exists). JAX's own entry is
compressed machine code with its compilation time, parsed by XLA; nothing in it is unpickled.

The wrapper goes where JAX builds its file cache (`compilation_cache.get_file_cache`, private
to jax). A jax without that hook gets no persistent cache from jaxcrash (`install` returns
False): compiling again is slower, never wrong.
"""

from __future__ import annotations

import hashlib
import logging
import os

log = logging.getLogger("jaxcrash")
MAGIC = b"jaxcrash-xla 1\n"
_SUFFIX = "-cache"  # of the files of JAX's file cache (`jax._src.lru_cache`)
_FOLDERS: set[str] = set()  # the cache folders whose entries are keyed (`install`)


class KeyedEntries:
    """A JAX cache (`get`, `put` of bytes by key) whose entries hold their key and digest."""

    def __init__(self, base):
        self._base = base
        self._warned: set[str] = set()

    @property
    def _path(self):  # JAX reads the folder from its cache object
        return self._base._path

    @_path.setter
    def _path(self, value):
        self._base._path = value

    @staticmethod
    def wrap(key: str, value: bytes) -> bytes:
        digest = hashlib.sha256(value).hexdigest().encode()
        return MAGIC + key.encode() + b"\n" + digest + b"\n" + value

    @staticmethod
    def unwrap(key: str, data: bytes) -> bytes:
        """JAX's entry inside `data` stored under `key`; raises ValueError where it is not one."""
        if not data.startswith(MAGIC):
            raise ValueError("not an entry written by jaxcrash")
        stored_key, _, rest = data[len(MAGIC) :].partition(b"\n")
        digest, _, value = rest.partition(b"\n")
        if stored_key != key.encode():
            raise ValueError("it is the entry of another computation")
        if hashlib.sha256(value).hexdigest().encode() != digest:
            raise ValueError("damaged (its SHA-256 does not match)")
        return value

    def get(self, key: str) -> bytes | None:
        data = self._base.get(key)
        if data is None:
            return None
        try:
            return self.unwrap(key, data)
        except ValueError as reason:
            if key not in self._warned:
                self._warned.add(key)
                log.warning(
                    "jaxcrash: compilation cache entry %s is not used (%s); compiling again",
                    key,
                    reason,
                )
            self._remove(key)
            return None

    def _remove(self, key: str) -> None:
        """Remove the file of a refused entry (JAX's file cache names it `<key>-cache`)."""
        folder = getattr(self._base, "path", None)
        if folder is None:
            return
        try:
            os.unlink(os.path.join(os.fspath(folder), f"{key}{_SUFFIX}"))
        except OSError:
            pass

    def put(self, key: str, value: bytes) -> None:
        self._base.put(key, self.wrap(key, value))


def install(folder: str) -> bool:
    """Key the entries of JAX's file cache in `folder` (see the module doc); False where this
    jax has no place to do it (then the caller leaves the persistent cache off)."""
    try:
        from jax._src import compilation_cache
    except ImportError:
        return False
    build = getattr(compilation_cache, "get_file_cache", None)
    if build is None:
        return False
    _FOLDERS.add(str(folder))
    if not getattr(build, "keys_entries", False):

        def get_file_cache(path):
            made = build(path)
            if made is not None and str(path) in _FOLDERS:
                cache, where = made
                return KeyedEntries(cache), where
            return made

        get_file_cache.keys_entries = True
        compilation_cache.get_file_cache = get_file_cache
    return True
