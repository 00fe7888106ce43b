"""The package's structure is checked, not described (docs/architecture.md):

- the import-linter contracts in `pyproject.toml` (layers, no cycles, a pure model) hold;
- no module of the package takes another module's private name (`from m import _x`, `m._x`);
- `experiments/` and `benchmarks/` use public names only.

These tests read source files; they import nothing of the package.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "jaxcrash"


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_path(module: str) -> Path | None:
    """The file or package folder of a `jaxcrash...` module name, or None."""
    path = ROOT.joinpath(*module.split("."))
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    if (path / "__init__.py").is_file():
        return path
    return None


def _is_module(module: str) -> bool:
    return module.startswith("jaxcrash") and _module_path(module) is not None


def _own_module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _private_uses(source: str, own: str) -> list[str]:
    """Each place where module `own`, of text `source`, takes a private name of another
    jaxcrash module."""
    tree = ast.parse(source)
    modules: dict[str, str] = {}  # local name -> jaxcrash module it is bound to
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("jaxcrash"):
                    modules[alias.asname or alias.name.split(".")[0]] = (
                        alias.name if alias.asname else alias.name.split(".")[0]
                    )
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxcrash"):
            for alias in node.names:
                target = f"{node.module}.{alias.name}"
                if _is_module(target):  # a module of a package: its own boundary is the package
                    modules[alias.asname or alias.name] = target
                elif _is_private(alias.name) and node.module != own:
                    found.append(f"line {node.lineno}: from {node.module} import {alias.name}")
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in modules
            and _is_private(node.attr)
            and not _is_module(f"{modules[node.value.id]}.{node.attr}")
            and modules[node.value.id] != own
        ):
            found.append(f"line {node.lineno}: {node.value.id}.{node.attr}")
    return found


def _private_imports(path: Path) -> list[str]:
    """Each import in `path` of a private jaxcrash module or name (for scripts outside the
    package, which must use its public names)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.startswith("jaxcrash")]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxcrash"):
            names = [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            if any(_is_private(part) for part in name.split(".")):
                found.append(f"line {node.lineno}: {name}")
    return found


def test_the_import_contracts_in_pyproject_hold():
    pytest.importorskip("importlinter")
    lint = Path(sys.executable).with_name("lint-imports")
    if not lint.exists():
        pytest.fail(f"lint-imports is not installed beside {sys.executable} (test extra)")
    done = subprocess.run(
        [str(lint), "--no-cache", "--no-logo"], cwd=ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize(
    "path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT))
)
def test_no_module_takes_another_modules_private_names(path):
    assert _private_uses(path.read_text(encoding="utf-8"), _own_module(path)) == []


@pytest.mark.parametrize(
    "path",
    sorted([*ROOT.joinpath("experiments").glob("*.py"), *ROOT.joinpath("benchmarks").glob("*.py")]),
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_experiments_and_benchmarks_use_public_names_only(path):
    assert _private_imports(path) == []


def test_the_checks_find_what_they_look_for(tmp_path):
    """The source checks above are not vacuous: each flags a planted violation and passes
    the allowed forms (a private module of a package, a module's own private names)."""
    source = (
        "from jaxcrash._engine.solve import _chunk_runner\n"
        "from jaxcrash._engine import solve\n"
        "from jaxcrash import _runtime\n"
        "solve._similarity_order\n"
        "solve.run_in_chunks\n"
        "_runtime.trusted_cache_folder\n"
    )
    assert _private_uses(source, "jaxcrash.studies.planted") == [
        "line 1: from jaxcrash._engine.solve import _chunk_runner",
        "line 4: solve._similarity_order",
    ]
    own_names = "from jaxcrash._engine.solve import _chunk_runner\n"
    assert _private_uses(own_names, "jaxcrash._engine.solve") == []
    script = tmp_path / "script.py"
    script.write_text("from jaxcrash._engine.api import simulate\nimport jaxcrash\n")
    assert _private_imports(script) == ["line 1: jaxcrash._engine.api.simulate"]
