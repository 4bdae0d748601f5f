"""The layers point one way (app -> experiments -> edge | robot | scanner -> policy -> common), and the three
roles never import each other: `lint-imports` checks the contracts of pyproject.toml's [tool.importlinter], so CI
fails on an upward import, an import between roles, or a cycle."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "common", "edge", "experiments", "policy", "robot", "scanner")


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
