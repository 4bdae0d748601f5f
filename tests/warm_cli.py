"""`bjot ARGS` as a process of its own, forked from one warm interpreter that has imported `app.cli` once.

A test of the command line wants what an operator gets: the exit code, stdout and stderr of a real process. A fresh
`python -m app.cli` pays the imports (about half a second of CPU) on every call, and the fast tier makes dozens of
them; the fork server here pays them once per pytest process, as `bjot up`'s own fork server does for its roles
(app/forkserver.py). Each call is still a separate process: a fork of a single-threaded interpreter that has only
imported, with the caller's environment and working folder, its own stdout and stderr files, and the interpreter's
exit path (SystemExit, an uncaught exception's traceback on stderr and exit code 1, atexit handlers). What a fresh
interpreter adds, the entry point `python -m app.cli` itself, stays covered by the tests that start one
(`fresh_bjot`).
"""

from __future__ import annotations

import atexit
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

# The server: imports app.cli, then for each request line forks a child that runs `bjot ARGV` and exits, and answers
# the child's pid, then its exit code (as subprocess reports it: negative for a signal).
_SERVER = r"""
import atexit, json, os, sys, traceback
import app.cli

def child(req):
    code = 1
    try:
        os.environ.clear()
        os.environ.update(req["env"])
        os.chdir(req["cwd"])
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        for fd, path in ((1, req["out"]), (2, req["err"])):
            f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, fd)
            os.close(f)
        sys.argv = [app.cli.__file__, *req["argv"]]
        code = app.cli.main(list(req["argv"]))
    except SystemExit as e:
        if isinstance(e.code, int) or e.code is None:
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        try:
            atexit._run_exitfuncs()
        finally:
            for stream in (sys.stdout, sys.stderr):
                try:
                    stream.flush()
                except (OSError, ValueError):
                    pass
            os._exit(code if isinstance(code, int) else 1)

sys.stdout.write("ready\n")
sys.stdout.flush()
for line in sys.stdin:
    req = json.loads(line)
    pid = os.fork()
    if pid == 0:
        child(req)
    sys.stdout.write(json.dumps({"pid": pid}) + "\n")
    sys.stdout.flush()
    _, status = os.waitpid(pid, 0)
    sys.stdout.write(json.dumps({"code": os.waitstatus_to_exitcode(status)}) + "\n")
    sys.stdout.flush()
"""

_lock = threading.Lock()
_server: subprocess.Popen[bytes] | None = None
_pending = bytearray()
_READY_S = 120.0


def _read_line(proc: subprocess.Popen[bytes], timeout: float | None) -> str:
    """One line of the server's answers, within `timeout` seconds (its pipe is unbuffered: select sees it all)."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    while b"\n" not in _pending:
        if timeout is not None and not select.select([fd], [], [], timeout)[0]:
            raise TimeoutError
        chunk = os.read(fd, 4096)
        if not chunk:
            raise RuntimeError(f"the warm bjot server ended (exit {proc.wait()})")
        _pending.extend(chunk)
    line, _, rest = bytes(_pending).partition(b"\n")
    _pending[:] = rest
    return line.decode()


def _start() -> subprocess.Popen[bytes]:
    global _server
    if _server is None or _server.poll() is not None:
        _pending.clear()
        proc = subprocess.Popen([sys.executable, "-c", _SERVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                bufsize=0)
        try:
            if _read_line(proc, _READY_S).strip() != "ready":
                raise RuntimeError("the warm bjot server did not say ready")
        except TimeoutError:
            proc.kill()
            raise RuntimeError(f"the warm bjot server was not ready within {_READY_S:.0f} s") from None
        _server = proc
        atexit.register(_stop)
    return _server


def _stop() -> None:
    if _server is not None and _server.poll() is None:
        assert _server.stdin is not None
        _server.stdin.close()  # its loop ends at end of file
        try:
            _server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            _server.kill()


def bjot(*args: str, timeout: float = 60, cwd: Path | str | None = None) -> subprocess.CompletedProcess[str]:
    """Run `bjot ARGS` in a forked process of its own; as `subprocess.run([python, -m, app.cli, *ARGS],
    capture_output=True, text=True, timeout=timeout, cwd=cwd)` would, TimeoutExpired included."""
    with _lock, tempfile.TemporaryDirectory(prefix="bjot-cli-") as d:
        server = _start()
        out, err = Path(d) / "stdout", Path(d) / "stderr"
        request = {"argv": list(args), "env": dict(os.environ), "cwd": str(cwd or os.getcwd()), "out": str(out),
                   "err": str(err)}
        assert server.stdin is not None
        server.stdin.write((json.dumps(request) + "\n").encode())
        pid = json.loads(_read_line(server, _READY_S))["pid"]
        try:
            code = json.loads(_read_line(server, timeout))["code"]
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)
            _read_line(server, _READY_S)
            raise subprocess.TimeoutExpired([sys.executable, "-m", "app.cli", *args], timeout) from None
        return subprocess.CompletedProcess([sys.executable, "-m", "app.cli", *args], code,
                                           out.read_text(errors="replace"), err.read_text(errors="replace"))


def fresh_bjot(*args: str, timeout: float = 60, cwd: Path | str | None = None) -> subprocess.CompletedProcess[str]:
    """`python -m app.cli ARGS` in a fresh interpreter: the entry point itself, imports and all."""
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)
