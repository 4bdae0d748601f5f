"""The layers point one way (app -> experiments -> edge | robot | scanner -> policy -> common), and the three
roles never import each other: `lint-imports` checks the contracts of pyproject.toml's [tool.importlinter], so CI
fails on an upward import, an import between roles, or a cycle. And no class grows past `MAX_METHODS` methods
(issue 25): a class that does, does more than one thing."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "common", "edge", "experiments", "policy", "robot", "scanner")

#: The most methods (every `def` directly in a class body, properties included) a class may have.
MAX_METHODS = 25
#: Classes over MAX_METHODS for now, with the count they may not exceed. Only until its split lands; then it goes.
OVER_MAX: dict[tuple[str, str], int] = {}


def lint_imports(cwd: Path) -> subprocess.CompletedProcess[str]:
    """`lint-imports` from this venv, run on the tree at `cwd` (its pyproject.toml, its packages first on the path)."""
    exe = Path(sys.executable).with_name("lint-imports")
    return subprocess.run([str(exe), "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"})


def test_import_contracts_are_kept() -> None:
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def copy_tree(dest: Path) -> None:
    """The packages and pyproject.toml, without caches and weights, for a lint run on an altered copy."""
    shutil.copy(ROOT / "pyproject.toml", dest)
    for package in PACKAGES:
        skip = shutil.ignore_patterns("__pycache__", "*.safetensors")
        shutil.copytree(ROOT / package, dest / package, ignore=skip)


def add_import(module: Path, target: str) -> None:
    module.write_text(module.read_text() + f"\nimport {target}  # noqa: E402,F401\n")


def test_an_upward_import_breaks_a_contract(tmp_path: Path) -> None:
    """The check has teeth: a robot module that imports edge fails it."""
    copy_tree(tmp_path)
    add_import(tmp_path / "robot" / "body.py", "edge.ap")
    result = lint_imports(tmp_path)
    assert result.returncode != 0
    assert "robot.body -> edge.ap" in result.stdout, result.stdout


def test_the_roles_stay_independent_and_the_policy_below_them(tmp_path: Path) -> None:
    """edge importing robot breaks the roles' independence; the policy layer importing robot breaks the layers."""
    copy_tree(tmp_path)
    add_import(tmp_path / "edge" / "joint.py", "robot.body")
    add_import(tmp_path / "policy" / "ccq.py", "robot.executor")
    result = lint_imports(tmp_path)
    assert result.returncode != 0
    assert "the roles never import each other BROKEN" in result.stdout, result.stdout
    assert "edge.joint -> robot.body" in result.stdout, result.stdout
    assert "policy.ccq -> robot.executor" in result.stdout, result.stdout


def method_counts(root: Path) -> dict[tuple[str, str], int]:
    """(file relative to `root`, class name) -> how many methods it defines directly in its body, for every
    class (nested ones too) in every Python file of the project (hidden folders, caches and virtualenvs skipped)."""
    counts: dict[tuple[str, str], int] = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if any(part.startswith(".") or part in ("__pycache__", "node_modules") for part in rel.parts):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(rel))):
            if isinstance(node, ast.ClassDef):
                defs = sum(isinstance(b, ast.FunctionDef | ast.AsyncFunctionDef) for b in node.body)
                counts[(rel.as_posix(), node.name)] = defs
    return counts


def test_no_class_has_more_than_max_methods() -> None:
    counts = method_counts(ROOT)
    assert counts, "no classes found: the scan looked in the wrong place"
    too_many = {k: n for k, n in counts.items() if n > OVER_MAX.get(k, MAX_METHODS)}
    assert not too_many, f"classes over {MAX_METHODS} methods (split them): {too_many}"
    stale = {k for k, n in OVER_MAX.items() if counts.get(k, 0) <= MAX_METHODS}
    assert not stale, f"allowed over {MAX_METHODS} but no longer are: remove them from OVER_MAX: {stale}"


def test_the_method_count_sees_methods_and_properties(tmp_path: Path) -> None:
    """The scan counts a class's own defs (methods, properties, static methods), not nested functions."""
    (tmp_path / "m.py").write_text(
        "class A:\n"
        "    def f(self):\n        def inner():\n            pass\n"
        "    @property\n    def p(self):\n        return 1\n"
        "    @staticmethod\n    async def s():\n        pass\n"
        "    class B:\n        def g(self):\n            pass\n"
        "    x = 1\n")
    (tmp_path / ".hidden").mkdir()
    (tmp_path / ".hidden" / "h.py").write_text("class H:\n    def f(self):\n        pass\n")
    assert method_counts(tmp_path) == {("m.py", "A"): 3, ("m.py", "B"): 1}
