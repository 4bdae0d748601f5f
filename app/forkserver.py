"""A fork server for `bjot up`: the roles' heavy modules are imported once, and every role process is forked from
that warm image instead of starting a fresh interpreter (the launcher's side; the server is
`app.forkserver_process`). Why, how a forked role stays its own process, and the protocol: docs/architecture.md,
"The fork server".
"""

from __future__ import annotations

import ctypes
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from app.netns import pid_alive
from common.errors import BjotError

__all__ = ["ForkServer", "ForkServerError", "ForkedProcess", "become_subreaper", "libc"]

PR_SET_CHILD_SUBREAPER = 36
READY_TIMEOUT_S = 180.0  # the server's imports and warm-up; a loaded 2-core machine takes tens of seconds


class ForkServerError(BjotError):
    """The fork server could not start a role (or could not start at all)."""


def libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def become_subreaper() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux >= 3.4); False where that fails."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        return libc().prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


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
                self.returncode = -1 if not pid_alive(self.pid) else None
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


class ForkServer:
    """The launcher's handle on one fork server process (started by `start`, ended by `close`)."""

    def __init__(self, env: dict[str, str], log_path: Path, title: str = "bjot forkserver") -> None:
        """`title`: the server's process title (`ps`, `pgrep -f`), e.g. `bjot forkserver [m1]`."""
        self.env = env
        self.log_path = log_path
        self.title = title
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
            self.proc = subprocess.Popen([sys.executable, "-m", "app.forkserver_process", str(theirs.fileno()),
                                          self.title],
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
