"""Test configuration: a private cache folder for the session, float64 JAX, the tests folder
importable (for `reference`), compiled code freed after each module, and a summary of the peak
memory and of the worst errors seen against the reference oracle."""

import atexit
import gc
import os
import resource
import shutil
import sys
import tempfile

# The scipy oracle does many tiny (8x8, 13x13) linear-algebra operations; OpenBLAS threading
# only adds overhead there and, on a loaded 2-core machine, spin-wait contention (a 6001-point
# batched expm was seen to go from 0.1 s to 9 s). Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# The suite never touches the user's cache folder: the session (and the subprocesses it
# starts, which inherit the variable) caches in a fresh owner-only folder, removed at exit.
# Set before jaxcrash is first imported, which configures JAX's compilation cache from it.
_CACHE = tempfile.mkdtemp(prefix="jaxcrash-test-cache-")
os.environ["JAXCRASH_CACHE"] = _CACHE
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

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
    from jaxcrash import _program_store

    _program_store.clear_memory()
    jax.clear_caches()
    gc.collect()


def pytest_terminal_summary(terminalreporter):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    terminalreporter.write_line(f"peak memory of the test process: {peak:,.0f} MB")
    lines = reference.worst_error_lines()
    if lines:
        terminalreporter.section("worst errors against the reference")
        for line in lines:
            terminalreporter.write_line(line)
