"""A fork server for `bjot up`: the roles' heavy modules are imported once, and every role process is forked
from that warm image instead of starting a fresh interpreter.

Why: a CCQ robot that starts as its own interpreter holds about 230 MB of private memory (torch's Python
modules and C++ registries, torch.optim's import of torch._dynamo), so 128 of them cannot fit on a 23 GB
host, and each one spends seconds of CPU importing the same modules. Forked from a server that has imported
and exercised them (`preload`), a role shares those pages copy-on-write (`gc.freeze` keeps the collector
from touching them) and starts in a fraction of a second.

Each role stays its own OS process with its own session (process group), log file and, under `--netns`, its
own network namespace (entered with setns(2) before anything else runs, as `ip netns exec` would). The
server double-forks, so a role is re-parented to the launcher, which has made itself a child subreaper
(prctl PR_SET_CHILD_SUBREAPER): the launcher waits for, signals and reaps its roles exactly as it does
processes it started itself (`ForkedProcess` has the `subprocess.Popen` methods the launcher uses).

Roles started by hand on other hosts (`bjot ap`, `bjot robot`) are unaffected: this is only how one launcher
starts the processes of its own host. `bjot up --spawn exec` starts every role as a fresh interpreter.

Protocol (the launcher's end of a socketpair, one JSON object per line): a request
``{"argv": [...], "log": PATH, "netns": NAME | null}``; the answer ``{"pid": N}`` or ``{"error": TEXT}``.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common.errors import BjotError

__all__ = ["ForkServer", "ForkedProcess", "become_subreaper", "fork_available"]

PR_SET_CHILD_SUBREAPER = 36
CLONE_NEWNET = 0x40000000
NETNS_DIR = Path("/run/netns")
READY_TIMEOUT_S = 180.0  # the server's imports and warm-up; a loaded 2-core machine takes tens of seconds


class ForkServerError(BjotError):
    """The fork server could not start a role (or could not start at all)."""


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def become_subreaper() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux >= 3.4); False where that fails."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        return _libc().prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def fork_available() -> tuple[bool, str]:
    """Whether `bjot up` can fork its roles here, and why not."""
    if not hasattr(os, "fork") or not sys.platform.startswith("linux"):
        return False, "fork servers need Linux"
    return True, ""


class ForkedProcess:
    """A role forked by the server and re-parented to this process: the part of `subprocess.Popen` the
    launcher uses (pid, returncode, poll, wait)."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                done, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # not (or no longer) ours to reap: it is gone, its status unknown
                self.returncode = -1 if not _alive(self.pid) else None
                return self.returncode
            if done == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.02)
        assert self.returncode is not None
        return self.returncode


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class ForkServer:
    """The launcher's handle on one fork server process (started by `start`, ended by `close`)."""

    def __init__(self, env: dict[str, str], log_path: Path) -> None:
        self.env = env
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None
        self.sock: socket.socket | None = None
        self._reader: Any = None

    def start(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Start the server and wait until it has imported and warmed up what the roles use."""
        if not become_subreaper():
            raise ForkServerError("this process cannot become a child subreaper (prctl), so it could not "
                                  "wait for forked roles")
        ours, theirs = socket.socketpair()
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "app.forkserver", str(theirs.fileno())],
                                         stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                         env=self.env, pass_fds=(theirs.fileno(),), start_new_session=True)
        theirs.close()
        self.sock = ours
        self._reader = ours.makefile("r", encoding="utf-8")
        ours.settimeout(timeout)
        try:
            ready = self._answer()
        except (OSError, ForkServerError) as e:
            self.close()
            raise ForkServerError(f"the fork server did not get ready within {timeout:.0f} s: {e} "
                                  f"(log: {self.log_path})") from e
        if "ready" not in ready:
            self.close()
            raise ForkServerError(f"the fork server answered {ready!r} instead of ready (log: {self.log_path})")

    def spawn(self, argv: list[str], log_path: Path, netns: str | None = None, timeout: float = 60.0) -> ForkedProcess:
        """Fork one role: `argv` as for `bjot` (`["robot", "--id", "3", ...]`), its output to `log_path`."""
        if self.sock is None:
            raise ForkServerError("the fork server is not running")
        request = {"argv": list(argv), "log": str(log_path), "netns": netns}
        self.sock.settimeout(timeout)
        try:
            self.sock.sendall((json.dumps(request) + "\n").encode())
            answer = self._answer()
        except OSError as e:
            raise ForkServerError(f"the fork server did not answer: {e} (log: {self.log_path})") from e
        if "error" in answer:
            raise ForkServerError(f"the fork server could not start {' '.join(argv[:3])}: {answer['error']}")
        return ForkedProcess(int(answer["pid"]), ["bjot", *argv])

    def _answer(self) -> dict[str, Any]:
        line = self._reader.readline()
        if not line:
            raise ForkServerError("the fork server exited")
        answer = json.loads(line)
        if not isinstance(answer, dict):
            raise ForkServerError(f"unexpected answer {line!r}")
        return answer

    def close(self) -> None:
        """End the server (the roles it forked are not its children and keep running)."""
        for closable in (self._reader, self.sock):
            if closable is not None:
                closable.close()
        self._reader = self.sock = None
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.wait(timeout=5.0)  # it exits on the socket's end of file
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self.proc = None


# --------------------------------------------------------------------------- the server process


def preload() -> None:
    """Import every role's modules and run what would otherwise be paid per process on first use: a CCQ
    learner's update pulls in torch.optim, torch._dynamo and the autograd kernels."""
    import numpy as np

    import app.cli  # noqa: F401  (every role's process class and what it imports)
    from robot.ccq import CCQLearner, LearnerConfig

    dim = 13
    learner = CCQLearner(dim, LearnerConfig(batch_size=8, buffer_size=64, learning_starts=8))
    rng = np.random.default_rng(0)
    n = 16
    learner.add(rng.random((n, dim), dtype=np.float32), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.float32),
                rng.random((n, dim), dtype=np.float32), np.ones((n, 8), dtype=bool), np.zeros(n, dtype=bool),
                np.zeros(n, dtype=bool), np.ones((n, 8), dtype=bool))
    learner.update(2)
    learner.weights()
    del learner
    gc.collect()
    gc.freeze()  # what is imported now is never scanned again by the collector: its pages stay shared


def reseed_after_fork() -> None:
    """Give a forked role fresh unseeded generators, as a new interpreter has (Python's `random` does this
    itself at fork): otherwise every role would share the server's torch and numpy global streams. Seeded
    generators (every plan, every learner) are untouched."""
    import numpy as np
    import torch

    torch.seed()
    np.random.seed()


def _thread_count() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 1


def _enter_netns(name: str) -> None:
    fd = os.open(NETNS_DIR / name, os.O_RDONLY)
    try:
        if _libc().setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into network namespace {name}: {os.strerror(err)}")
    finally:
        os.close(fd)


def _run_role(request: dict[str, Any], control_fd: int) -> None:
    """In the forked role: a new session, its namespace, its log as stdout and stderr, then `bjot ARGV`."""
    code = 1
    try:
        os.close(control_fd)
        os.setsid()
        if request.get("netns"):
            _enter_netns(str(request["netns"]))
        log_fd = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
        reseed_after_fork()
        from app import cli

        sys.argv = [cli.__file__, *request["argv"]]
        code = cli.main(list(request["argv"]))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001 - a role's crash ends its own process with a traceback in its log
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def _fork_role(request: dict[str, Any], control_fd: int) -> int:
    """Double fork: the role's parent exits at once, so the role is re-parented to the launcher (a subreaper)."""
    if not isinstance(request.get("argv"), list) or not isinstance(request.get("log"), str):
        raise ValueError("a request needs argv (a list) and log (a path)")
    if _thread_count() != 1:  # fork copies one thread: a lock held by another would stay locked forever
        raise RuntimeError(f"the fork server has {_thread_count()} threads; it forks only single-threaded")
    read_end, write_end = os.pipe()
    middle = os.fork()
    if middle == 0:
        os.close(read_end)
        role = os.fork()
        if role == 0:
            os.close(write_end)
            _run_role(request, control_fd)
        os.write(write_end, str(role).encode())
        os._exit(0)
    os.close(write_end)
    os.waitpid(middle, 0)
    with os.fdopen(read_end, "rb") as r:
        return int(r.read().decode())


def serve(control_fd: int) -> int:
    """The server's loop: preload, say ready, then fork a role per request until the launcher goes away."""
    preload()
    sock = socket.socket(fileno=control_fd)
    reader = sock.makefile("r", encoding="utf-8")
    sock.sendall(b'{"ready": true}\n')
    for line in reader:
        try:
            answer: dict[str, Any] = {"pid": _fork_role(json.loads(line), control_fd)}
        except (ValueError, OSError, RuntimeError) as e:
            answer = {"error": f"{type(e).__name__}: {e}"}
        sock.sendall((json.dumps(answer) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(serve(int(sys.argv[1])))
