"""How JAX runs for jaxcrash, set once when the package is imported (before any computation).

- **Host devices.** XLA gives the CPU one device by default; the batch engine integrates one
  ensemble per device, so jaxcrash asks for one host device per available core
  (`--xla_force_host_platform_device_count`), unless `XLA_FLAGS` already sets a count or JAX
  has already started its backends (then nothing changes). `JAXCRASH_HOST_DEVICES=N` asks for
  N instead; `JAXCRASH_HOST_DEVICES=1` keeps XLA's single device. Other platforms (GPU) are not
  affected.
- **Caches.** Compiled solves are stored in the user's cache directory
  (`$XDG_CACHE_HOME/jaxcrash` or `~/.cache/jaxcrash` on Linux, `~/Library/Caches/jaxcrash` on
  macOS, `%LOCALAPPDATA%\\jaxcrash` on Windows): JAX's persistent compilation cache in `xla/`,
  so a second process skips XLA's compilation, and the engine's exported programs in
  `programs/` (`jaxcrash._program_store`), so it skips tracing as well; a first run finds
  `jaxcrash simulate`'s programs among those shipped with the package. `JAXCRASH_CACHE=0`
  turns both off, `JAXCRASH_CACHE=/some/dir` puts them in `/some/dir/xla` and
  `/some/dir/programs`; a compilation cache directory the user configured in JAX
  (`jax_compilation_cache_dir`) is left alone.
- **float64.** JAX's 64-bit mode is turned on (the peaks are only trustworthy in float64);
  `JAXCRASH_X64=0` leaves JAX's setting alone.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

_OFF = {"0", "off", "false", "no"}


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


def configure_host_devices() -> None:
    """Ask XLA for one host device per core (see the module doc); a no-op when too late."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or _backends_started():
        return
    setting = os.environ.get("JAXCRASH_HOST_DEVICES", "").strip()
    try:
        count = int(setting) if setting else available_cores()
    except ValueError:
        raise ValueError(
            f"JAXCRASH_HOST_DEVICES {setting!r} is invalid: must be a whole number >= 1"
        ) from None
    if count < 1:
        raise ValueError(f"JAXCRASH_HOST_DEVICES {setting!r} is invalid: must be >= 1")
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


def configure_compilation_cache(jax) -> Path | None:
    """Turn on JAX's persistent compilation cache (see the module doc); returns its folder,
    or None where it is off."""
    root = cache_root()
    if root is None:
        return None
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    path = root / "xla"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # read-only home, say: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every compile is worth keeping: a single scenario's small eager operations add up.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def configure_precision(jax) -> None:
    if os.environ.get("JAXCRASH_X64", "1") != "0":
        jax.config.update("jax_enable_x64", True)
