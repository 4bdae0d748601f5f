"""The fork server process (`python -m app.forkserver_process FD`): preloads, then forks a role per request
on the socket FD. The launcher's side, and why, are in `app.forkserver`."""

from __future__ import annotations

import ctypes
import gc
import json
import os
import socket
import sys
from pathlib import Path
from typing import Any

from app.forkserver import libc
from common.role import set_process_title, tie_to_launcher

CLONE_NEWNET = 0x40000000
NETNS_DIR = Path("/run/netns")


def preload() -> None:
    """Import every role's modules and run what would otherwise be paid per process on first use: a CCQ
    learner's update pulls in torch.optim, torch._dynamo and the autograd kernels."""
    import numpy as np

    import app.cli  # noqa: F401  (every role's process class and what it imports)
    from policy.ccq import CCQLearner, LearnerConfig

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
        if libc().setns(fd, CLONE_NEWNET) != 0:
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


def serve(control_fd: int, title: str = "bjot forkserver") -> int:
    """The server's loop: preload, say ready, then fork a role per request until the launcher goes away (the
    socket's end of file; killed -9, the launcher's death also sends this process SIGTERM: PR_SET_PDEATHSIG)."""
    set_process_title(title)
    tie_to_launcher(watch=False)  # no thread: it forks only while single-threaded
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
    sys.exit(serve(int(sys.argv[1]), *sys.argv[2:3]))
