"""Bad input at the command line: one clear line naming the problem, exit code 2, no traceback."""

import subprocess

import numpy as np
import pytest
from warm_cli import bjot, fresh_bjot

from common.ports import free_port

# Each call is a process of its own, forked from a warm interpreter (tests/warm_cli.py); the help test starts a
# fresh one, so the entry point `python -m app.cli` stays covered too.


def assert_one_line_error(out: subprocess.CompletedProcess, *needles: str) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    lines = [line for line in out.stderr.splitlines() if "error" in line]
    assert len(lines) == 1, out.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_missing_and_corrupt_map(tmp_path):
    assert_one_line_error(bjot("up", "--map", str(tmp_path / "none.npy"), "--no-live"), "none.npy", "does not exist")
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    assert_one_line_error(bjot("up", "--map", str(tmp_path / "bad.npy"), "--no-live"), "bad.npy", "corrupt")
    np.save(tmp_path / "walls.npy", np.ones((16, 16), dtype=np.uint8))
    assert_one_line_error(bjot("up", "--map", str(tmp_path / "walls.npy"), "--no-live"), "free")


@pytest.mark.parametrize("override, needle", [
    ("links.wireless.bandwidth_kbps=-1", "links.wireless.bandwidth_kbps"),
    ("links.wireless.loss.p=1.5", "links.wireless.loss.p"),
    ("unknown_key=3", "unknown_key"),
])
def test_invalid_config_values(override, needle):
    assert_one_line_error(bjot("up", "--set", override, "--no-live"), needle)


def test_unreachable_router():
    port = free_port()
    assert_one_line_error(bjot("robot", "--id", "0", "--connect", f"tcp/127.0.0.1:{port}"), f"127.0.0.1:{port}")


def test_role_id_out_of_range():
    assert_one_line_error(bjot("robot", "--id", "99", "--robots", "3"), "robot id 99")


def test_help_lists_every_subcommand():
    out = fresh_bjot("--help")
    for sub in ("router", "scanner", "ap", "robot", "up", "report", "experiment"):
        assert sub in out.stdout
