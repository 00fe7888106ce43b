"""Makes the stored programs that come with the package (`jaxcrash/programs`), so that a first
`jaxcrash simulate` on a new machine skips tracing (`jaxcrash._program_store`).

Run it after any change to the package's sources or to the libraries it was made with:

    python -m jaxcrash._shipped_programs

Each of `CALLS` runs as a `jaxcrash` command in a new process with an empty cache folder. The
programs those runs store replace the shipped ones, and `programs/VERSIONS` records the
libraries' versions they were made with. (Their keys already hold those versions; the file is
for people, and for the test that checks the shipped programs are current.) Only programs are
shipped, never executables: a program is StableHLO, which any machine compiles, while an
executable is for one CPU model.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from jaxcrash._program_store import SHIPPED_DIR, library_versions

# `jaxcrash` command lines whose programs are shipped (each stores two: its solve and its
# metrics, `jaxcrash._solve.StagedChunk`). One call per model serves every speed, voltage and
# parameter value: they are arrays, not part of a program's key.
CALLS = (
    ("simulate", "--model", "proposed", "--speed-kmh", "35", "--voltage", "2.5"),
    ("simulate", "--model", "base", "--speed-kmh", "35"),
)
VERSIONS_FILE = SHIPPED_DIR / "VERSIONS"


def shipped_versions() -> dict[str, str]:
    """The versions the shipped programs were made with (empty where there are none)."""
    if not VERSIONS_FILE.exists():
        return {}
    pairs = (line.split() for line in VERSIONS_FILE.read_text().splitlines() if line.strip())
    return {name: version for name, version in pairs}


def run_in_new_process(call, cache: str) -> subprocess.CompletedProcess:
    """`jaxcrash <call>` in a new process with `JAXCRASH_CACHE=cache`, output captured."""
    env = dict(os.environ, JAXCRASH_CACHE=cache)
    command = [sys.executable, "-m", "jaxcrash.cli", *call]
    return subprocess.run(command, env=env, capture_output=True, text=True, check=True)


def make(folder: Path = SHIPPED_DIR) -> list[Path]:
    """Replace the programs in `folder` with those `CALLS` store now; returns their paths."""
    with tempfile.TemporaryDirectory() as cache:
        for call in CALLS:
            run_in_new_process(call, cache)
        made = sorted(Path(cache, "programs").glob("*.jaxprogram"))
        if len(made) < len(CALLS):
            raise RuntimeError(f"{len(CALLS)} calls stored only {len(made)} programs")
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("*.jaxprogram"):
            old.unlink()
        paths = [Path(shutil.copyfile(path, folder / path.name)) for path in made]
    lines = [f"{name} {version}" for name, version in library_versions().items()]
    (folder / "VERSIONS").write_text("\n".join(lines) + "\n")
    return paths


def main() -> None:
    for path in make():
        print(f"{path.name}  {path.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
