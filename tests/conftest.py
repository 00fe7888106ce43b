"""Test configuration: float64 JAX, the tests folder importable (for `reference`), and a
summary of the worst errors seen against the reference oracle."""

import os
import sys

# The scipy oracle does many tiny (8x8, 13x13) linear-algebra operations; OpenBLAS threading
# only adds overhead there and, on a loaded 2-core machine, spin-wait contention (a 6001-point
# batched expm was seen to go from 0.1 s to 9 s). Set before numpy is first imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

_HERE = os.path.dirname(os.path.abspath(__file__))
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import reference  # noqa: E402


def pytest_terminal_summary(terminalreporter):
    lines = reference.worst_error_lines()
    if lines:
        terminalreporter.section("worst errors against the reference")
        for line in lines:
            terminalreporter.write_line(line)
