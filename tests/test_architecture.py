"""The layers point one way (app -> experiments -> edge -> robot | scanner -> common): `lint-imports`
checks the contracts of pyproject.toml's [tool.importlinter], so CI fails on an upward import or a cycle."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "common", "edge", "experiments", "robot", "scanner")


def lint_imports(cwd: Path) -> subprocess.CompletedProcess[str]:
    """`lint-imports` from this venv, run on the tree at `cwd` (its pyproject.toml, its packages first on the path)."""
    exe = Path(sys.executable).with_name("lint-imports")
    return subprocess.run([str(exe), "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"})


def test_import_contracts_are_kept() -> None:
    result = lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_an_upward_import_breaks_a_contract(tmp_path: Path) -> None:
    """The check has teeth: a robot module that imports edge fails it."""
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    for package in PACKAGES:
        skip = shutil.ignore_patterns("__pycache__", "*.safetensors")
        shutil.copytree(ROOT / package, tmp_path / package, ignore=skip)
    body = tmp_path / "robot" / "body.py"
    body.write_text(body.read_text() + "\nimport edge.ap  # noqa: E402,F401\n")
    result = lint_imports(tmp_path)
    assert result.returncode != 0
    assert "robot.body -> edge.ap" in result.stdout, result.stdout
