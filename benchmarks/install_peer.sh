#!/usr/bin/env bash
# Installs the compiled CPU peer of benchmarks/peer.py into the current Python environment:
# numba (the `peer` extra of pyproject.toml) and numbalsoda, a compiled LSODA callable from
# numba code.
#
#     bash benchmarks/install_peer.sh            # uses `python` on PATH (an active venv)
#     PYTHON=.venv/bin/python bash benchmarks/install_peer.sh
#
# numbalsoda's sdist builds three libraries with scikit-build and CMake: LSODA (C++) and two
# DOP853 drivers (Fortran). Where a Fortran compiler is found, the sdist is installed as it
# comes (`pip install numbalsoda`). Otherwise the script builds LSODA alone with a C++
# compiler (`-O3 -fPIC -shared`, as CMake's Release build) and installs the package with that
# library: `numbalsoda.lsoda` works, the DOP853 and `solve_ivp` drivers are left out (their
# names are then missing from the package, and importing them raises ImportError).
#
# Needs: a C++ compiler (`CXX`, default g++) and the package index. The project's numpy is
# kept: numba's wheel accepts it (pyproject.toml); pip is told not to change other packages.
set -euo pipefail

PYTHON="${PYTHON:-python}"
CXX="${CXX:-g++}"
NUMBALSODA="${NUMBALSODA:-numbalsoda==0.3.4}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

numpy_before="$("$PYTHON" -c 'import numpy; print(numpy.__version__)')"
"$PYTHON" -m pip install -e "$ROOT[peer]"

if command -v gfortran >/dev/null 2>&1; then
    "$PYTHON" -m pip install --no-deps "$NUMBALSODA"
else
    work="$(mktemp -d)"
    trap 'rm -rf "$work"' EXIT
    "$PYTHON" -m pip download --no-deps --no-binary numbalsoda -d "$work" "$NUMBALSODA"
    tar -xzf "$work"/numbalsoda-*.tar.gz -C "$work"
    src="$(find "$work" -maxdepth 1 -type d -name 'numbalsoda-*' | head -n 1)"
    "$CXX" -O3 -fPIC -shared -std=c++11 -o "$src/numbalsoda/liblsoda.so" \
        "$src/src/LSODA.cpp" "$src/src/wrapper.cpp"
    # The package's __init__ imports the DOP853 drivers, which load their Fortran libraries:
    # import them only where those libraries exist.
    cat > "$src/numbalsoda/__init__.py" <<'EOF'
from .driver import lsoda_sig, lsoda, address_as_void_pointer

try:  # DOP853 and solve_ivp need the Fortran libraries, not built without a Fortran compiler
    from .driver_dop853 import dop853
    from .driver_solve_ivp import solve_ivp, ODEResult
except OSError:
    pass
EOF
    # A plain setuptools build of the same package with the library as package data, in
    # place of the sdist's scikit-build one (which needs CMake with Fortran).
    version="$(basename "$src" | sed 's/^numbalsoda-//')"
    rm -rf "$src/pyproject.toml" "$src/setup.cfg" "$src"/*.egg-info
    cat > "$src/setup.py" <<EOF
from setuptools import setup

setup(
    name="numbalsoda",
    version="$version",
    packages=["numbalsoda"],
    package_data={"numbalsoda": ["liblsoda.so"]},
    install_requires=["numpy", "numba"],
    license="MIT",
    description="Python wrapper of LSODA (LSODA only: built without Fortran)",
    zip_safe=False,
)
EOF
    "$PYTHON" -m pip install --no-deps "$src"
fi

"$PYTHON" - "$numpy_before" <<'EOF'
import sys

import numba
import numpy
from numbalsoda import lsoda, lsoda_sig

assert numpy.__version__ == sys.argv[1], f"numpy changed: {sys.argv[1]} -> {numpy.__version__}"


@numba.cfunc(lsoda_sig)
def decay(t, u, du, p):
    du[0] = -u[0]


t = numpy.linspace(0.0, 1.0, 11)
usol, ok = lsoda(decay.address, numpy.array([1.0]), t, rtol=1e-10, atol=1e-12)
assert ok and abs(usol[-1, 0] - numpy.exp(-1.0)) < 1e-8, usol[-1, 0]
print(f"peer installed: numba {numba.__version__}, numpy {numpy.__version__}, numbalsoda LSODA")
EOF
