"""Test configuration: a private cache folder for the session, float64 JAX, the tests folder
importable (for `reference`), compiled code freed after each module, and a summary of the peak
memory and of the worst errors seen against the reference oracle."""

import atexit
import gc
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

# The scipy oracle does many tiny (8x8, 13x13) linear-algebra operations; OpenBLAS threading
# only adds overhead there and, on a loaded 2-core machine, spin-wait contention (a 6001-point
# batched expm was seen to go from 0.1 s to 9 s). Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# The suite never touches the user's cache folder: the session caches in a fresh owner-only
# folder, removed at exit by the process that made it. Its test workers and the subprocesses
# the tests start inherit the variables, and so share that folder (its entries are written
# atomically or checked on reading: `jaxcrash._xla_cache`). Set before jaxcrash is first
# imported, which configures JAX's compilation cache from it.
_CACHE = os.environ.get("JAXCRASH_TEST_CACHE")
if not _CACHE:
    _CACHE = tempfile.mkdtemp(prefix="jaxcrash-test-cache-")
    os.environ["JAXCRASH_TEST_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ["JAXCRASH_CACHE"] = _CACHE

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

_HERE = os.path.dirname(os.path.abspath(__file__))
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import pytest  # noqa: E402
import reference  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_code():
    """Drop every compiled executable after each test module: a long session otherwise keeps
    them all, and the big reverse-mode compiles of the gradient tests then run with several
    GB already held (the persistent cache keeps later compiles cheap)."""
    yield
    from jaxcrash.studies.gsa import run as _gsa
    from jaxcrash._engine import program_store as _program_store

    _program_store.clear_memory()
    _gsa._COMPILED.clear()
    jax.clear_caches()
    gc.collect()


def _rss_mb() -> float:
    """The process's resident memory now [MB] (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


_MEMORY_LOG = os.environ.get("JAXCRASH_TEST_MEMORY_LOG")  # a file: one line per test


@pytest.fixture(autouse=True)
def _log_memory(request):
    """With JAXCRASH_TEST_MEMORY_LOG=FILE, append a line per test to FILE: its id, its
    resident memory before and after it and the process's peak so far [MB], and its wall
    time [s] (to find what holds memory, and what takes time)."""
    if not _MEMORY_LOG:
        yield
        return
    before, start = _rss_mb(), time.perf_counter()
    yield
    took = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    with open(_MEMORY_LOG, "a") as handle:
        handle.write(
            f"{request.node.nodeid}\t{before:.0f}\t{_rss_mb():.0f}\t{peak:.0f}\t{took:.1f}\n"
        )


def pytest_sessionfinish(session):
    """A test worker (pytest-xdist) leaves its worst errors for the summary of the session."""
    if hasattr(session.config, "workerinput"):
        path = Path(_CACHE) / f"worst-errors-{os.getpid()}.json"
        path.write_text(json.dumps(reference._WORST_ERRORS))


def pytest_terminal_summary(terminalreporter):
    # With test workers (pytest-xdist) the largest is a finished child of this process.
    peak = max(
        resource.getrusage(who).ru_maxrss / 1024
        for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    terminalreporter.write_line(f"peak memory of a test process: {peak:,.0f} MB")
    for path in Path(_CACHE).glob("worst-errors-*.json"):  # the test workers' (below)
        for quantity, (error, case) in json.loads(path.read_text()).items():
            reference.record_error(quantity, error, case)
    lines = reference.worst_error_lines()
    if lines:
        terminalreporter.section("worst errors against the reference")
        for line in lines:
            terminalreporter.write_line(line)
