"""How JAX runs for jaxcrash, set once when the package is imported (before any computation).

- **Host devices.** XLA gives the CPU one device by default; the batch engine integrates one
  ensemble per device, so jaxcrash asks for one host device per available core
  (`--xla_force_host_platform_device_count`), unless `XLA_FLAGS` already sets a count or JAX
  has already started its backends (then nothing changes). `JAXCRASH_HOST_DEVICES=N` asks for
  N instead; `JAXCRASH_HOST_DEVICES=1` keeps XLA's single device. Other platforms (GPU) are not
  affected.
- **Caches.** Compiled solves are kept in the user's cache folder (`$XDG_CACHE_HOME/jaxcrash`
  or `~/.cache/jaxcrash` on Linux, `~/Library/Caches/jaxcrash` on macOS,
  `%LOCALAPPDATA%\\jaxcrash` on Windows): JAX's persistent compilation cache in `xla/`, so a
  second process skips XLA's compilation (each entry naming its key: `jaxcrash._xla_cache`),
  and the engine's exported programs in `programs/`
  (`jaxcrash._engine.program_store`), so it skips tracing as well. `JAXCRASH_CACHE=0` turns
  both off,
  `JAXCRASH_CACHE=/some/dir` puts them in `/some/dir/xla` and `/some/dir/programs`; a
  compilation cache folder the user configured in JAX (`jax_compilation_cache_dir`) is left
  alone.
- **The cache folder is a trust boundary.** What is read back from it is compiled and run, so
  it must be the user's own: the folders are created readable and writable by their owner
  only (mode 700), and a folder that is not a folder, is owned by another user, or is
  writable by its group or by others is not used (one warning; the process runs without that
  cache, as with `JAXCRASH_CACHE=0`). (On Windows, where there are no such modes, the check is
  only that it is a folder.)
- **float64.** JAX's 64-bit mode is turned on (the peaks are only trustworthy in float64);
  `JAXCRASH_X64=0` leaves JAX's setting alone.
"""

from __future__ import annotations

import functools
import logging
import os
import stat
import sys
from pathlib import Path

from jaxcrash import _xla_cache

_OFF = {"0", "off", "false", "no"}
log = logging.getLogger("jaxcrash")
# A setting that could not be applied (`configure_host_devices`), reported by the CLI as a
# usage error and by `import jaxcrash` as a warning.
setting_error: str | None = None


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def _backends_started() -> bool:
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return bool(getattr(xla_bridge, "_backends", None))


def _command_line() -> bool:
    """Whether this process is the `jaxcrash` command (the script, or `python -m jaxcrash...`,
    whose `sys.argv[0]` is still "-m" while the package is imported)."""
    return os.path.basename(sys.argv[0]) in {"jaxcrash", "jaxcrash.exe", "-m"}


def configure_host_devices() -> None:
    """Ask XLA for one host device per core (see the module doc); a no-op when too late. An
    invalid `JAXCRASH_HOST_DEVICES` is not applied: it is recorded in `setting_error` and
    logged as one warning (the command line stops on it with exit code 2)."""
    global setting_error
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or _backends_started():
        return
    setting = os.environ.get("JAXCRASH_HOST_DEVICES", "").strip()
    count = available_cores()
    if setting:
        try:
            count = int(setting)
        except ValueError:
            count = 0
        if count < 1:
            setting_error = (
                f"JAXCRASH_HOST_DEVICES {setting!r} is invalid: must be a whole number >= 1 "
                "(the number of host devices; unset it for one per core)"
            )
            if not _command_line():  # the command stops on it with this line alone
                log.warning("jaxcrash: %s; using one host device", setting_error)
            return
    if count > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def user_cache_dir() -> Path:
    """The platform's per-user cache directory for jaxcrash."""
    if sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    elif os.name == "nt":
        base = Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local"))
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "jaxcrash"


def cache_root() -> Path | None:
    """The folder of jaxcrash's caches (see the module doc), or None where `JAXCRASH_CACHE`
    turns them off."""
    setting = os.environ.get("JAXCRASH_CACHE", "").strip()
    if setting.lower() in _OFF:
        return None
    if setting and setting.lower() not in {"1", "on"}:
        return Path(setting)
    return user_cache_dir()


def untrusted_reason(path: Path) -> str | None:
    """Why the folder `path` cannot hold caches (see the module doc), or None where it can.
    A missing folder is created first, owner-only (mode 700)."""
    if path.exists() and not path.is_dir():
        return "it is not a folder"
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = path.stat()
    except OSError as error:
        return f"it cannot be created or read ({error.strerror or error})"
    if hasattr(os, "getuid"):
        if info.st_uid != os.getuid():
            return f"it is owned by user id {info.st_uid}, not by this user ({os.getuid()})"
        if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return f"others can write to it (mode {stat.S_IMODE(info.st_mode):o}; use chmod 700)"
    return None


@functools.cache
def _trusted(path: Path) -> bool:
    """Whether the folder `path` passes `untrusted_reason` (remembered for the process, so a
    folder that does not is reported once)."""
    reason = untrusted_reason(path)
    if reason is not None:
        log.warning("jaxcrash: cache folder %s is not used: %s; running without it", path, reason)
    return reason is None


def trusted_cache_folder(name: str) -> Path | None:
    """The cache subfolder `name` (`xla`, `programs`), or None where caching is off or the
    cache folder or the subfolder is not trusted (see the module doc)."""
    root = cache_root()
    if root is None or not _trusted(root):
        return None
    folder = root / name
    return folder if _trusted(folder) else None


def configure_compilation_cache(jax) -> Path | None:
    """Turn on JAX's persistent compilation cache (see the module doc); returns its folder,
    or None where it is off or not trusted."""
    configured = jax.config.jax_compilation_cache_dir
    if configured and cache_root() is not None:
        return Path(configured)
    path = trusted_cache_folder("xla")
    if path is None or not _xla_cache.install(str(path)):  # entries keyed (`_xla_cache`)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every compile is worth keeping: a single scenario's small eager operations add up.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def configure_precision(jax) -> None:
    if os.environ.get("JAXCRASH_X64", "1") != "0":
        jax.config.update("jax_enable_x64", True)
