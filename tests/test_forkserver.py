"""The fork server `bjot up` starts its roles from: real forks of a real warm server, no mission needed."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from app.forkserver import ForkServer, ForkServerError
from app.forkserver_process import _fork_role
from app.launcher import role_env, wait_for_port
from common.ports import free_port


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    fs = ForkServer(role_env(), tmp_path_factory.mktemp("fs") / "forkserver.log")
    fs.start()
    yield fs
    fs.close()


def _stat(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def test_a_forked_role_is_this_process_child_in_its_own_session(server: ForkServer, tmp_path: Path) -> None:
    port = free_port()
    proc = server.spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "router.log")
    try:
        wait_for_port(port, 60.0)
        fields = _stat(proc.pid)
        assert int(fields[1]) == os.getpid(), "the role should be re-parented to the launcher (a subreaper)"
        assert int(fields[2]) == proc.pid, "the role should lead its own process group (killpg reaches it)"
        assert proc.poll() is None
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=30) is not None and proc.poll() is not None
    assert not Path(f"/proc/{proc.pid}").exists(), "the launcher reaped it: no zombie left"


def test_exit_code_and_output_of_a_forked_command(server: ForkServer, tmp_path: Path) -> None:
    log = tmp_path / "bad.log"
    proc = server.spawn(["experiment", "no-such-experiment"], log)
    assert proc.wait(timeout=60) == 2
    assert "invalid choice" in log.read_text()
    proc = server.spawn(["--help"], tmp_path / "help.log")
    assert proc.wait(timeout=60) == 0 and "usage" in (tmp_path / "help.log").read_text()


def test_kill_9_reads_as_a_signal_exit(server: ForkServer, tmp_path: Path) -> None:
    port = free_port()
    proc = server.spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "r.log")
    wait_for_port(port, 60.0)
    os.killpg(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    running = server.spawn(["router", "--listen", f"tcp/127.0.0.1:{free_port()}"], tmp_path / "r2.log")
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            running.wait(timeout=0.2)
    finally:  # not left running after the test (under xdist it outlived its worker)
        os.killpg(running.pid, signal.SIGKILL)
        running.wait(timeout=30)


def test_malformed_requests_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="argv"):
        _fork_role({"argv": "robot --id 1", "log": "/tmp/x"}, -1)
    with pytest.raises(ValueError, match="log"):
        _fork_role({"argv": ["robot"]}, -1)


def test_a_closed_server_says_so(tmp_path: Path) -> None:
    fs = ForkServer(role_env(), tmp_path / "fs.log")
    with pytest.raises(ForkServerError, match="not running"):
        fs.spawn(["--help"], tmp_path / "h.log")


def test_forked_roles_get_their_own_unseeded_streams_and_seeded_ones_stay_exact() -> None:
    """Two roles forked from one server draw different unseeded numbers (as two fresh interpreters do), and a
    seeded draw after the warm-up is the number a fresh interpreter draws with that seed."""
    script = """
import os, sys
from app.forkserver_process import preload, reseed_after_fork
preload()
import numpy as np, torch
for _ in range(2):
    pid = os.fork()
    if pid == 0:
        reseed_after_fork()
        print(torch.rand(2).tolist(), np.random.rand(2).tolist(), flush=True)
        torch.manual_seed(5)
        print("seeded", torch.rand(2).tolist(), flush=True)
        os._exit(0)
    os.waitpid(pid, 0)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True,
                         env=role_env()).stdout.splitlines()
    unseeded = [line for line in out if not line.startswith("seeded")]
    seeded = {line for line in out if line.startswith("seeded")}
    assert len(unseeded) == 2 and unseeded[0] != unseeded[1], out
    # What a fresh interpreter draws after torch.manual_seed(5): its default generator is then a new CPU generator
    # seeded 5, so a new generator seeded 5 here draws the same (no second interpreter and torch import needed).
    import torch

    fresh = f"seeded {torch.rand(2, generator=torch.Generator().manual_seed(5)).tolist()}"
    assert seeded == {fresh}, (seeded, fresh)


def test_a_forked_role_is_named_for_ps_and_pgrep(server: ForkServer, tmp_path: Path) -> None:
    """Its command line (`pgrep -f`) and comm name (`top`) are its own, not the fork server's."""
    port = free_port()
    proc = server.spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "router.log")
    try:
        wait_for_port(port, 60.0)
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
        assert cmdline == f"bjot router tcp/127.0.0.1:{port}"
        assert Path(f"/proc/{proc.pid}/comm").read_text().strip() == "bjot router tcp"
        assert "bjot forkserver" in Path(f"/proc/{server.proc.pid}/cmdline").read_bytes().decode()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=30)
