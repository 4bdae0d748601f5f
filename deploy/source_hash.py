"""The hash of the code an image is built from (its `bjot.source` label): the project's Python packages, its static
files and pyproject.toml, in path order. tests/test_containers.py runs the real tier only on an image whose label
matches the working tree, so a test never drives a container with code older than the tests."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "common", "edge", "experiments", "policy", "robot", "scanner")


def source_hash(root: Path = ROOT) -> str:
    digest = hashlib.sha256()
    files = [root / "pyproject.toml", *(p for pkg in PACKAGES for p in (root / pkg).rglob("*") if p.is_file())]
    for path in sorted(f for f in files if "__pycache__" not in f.parts):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


if __name__ == "__main__":
    sys.stdout.write(source_hash() + "\n")
