"""Stopping a mission the way `kill`, `timeout`, systemd and CI do, and a launcher that dies by kill -9: real
`bjot up` processes, real roles; every wait polls with a generous deadline (the machine may be loaded)."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from app.report import load_report
from common.role import LAUNCHER_ENV, launcher_identity

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # whole missions

#: A mission that runs long enough to be stopped mid-way: many victims on a big map, no stall stop.
LONG_MISSION = ["--robots", "3", "--aps", "2", "--victims", "150", "--map-size", "64", "--allocator", "greedy",
                "--pathfinder", "astar-replan", "--set", "timeout_s=900", "--set", "stall_s=900",
                "--set", "join_timeout_s=60"]
ROLES = {"scanner", "ap 0", "ap 1", "robot 0", "robot 1", "robot 2"}


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def processes_of(mission: str, run_dir: Path) -> dict[int, str]:
    """pid -> command line of every live process of this run: titled `... [MISSION]` (forked roles, the fork
    server), or with the run folder on its command line (a role before it sets its title, --spawn exec)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        line = cmdline(int(entry.name))
        if f"[{mission}]" in line or str(run_dir) in line:
            try:
                state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if state != "Z":  # a zombie has exited; only its parent's wait is missing
                found[int(entry.name)] = line
    return found


def _accepts(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:`port`."""
    import socket

    with socket.socket() as sock:
        sock.settimeout(1.0)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def poll(condition: Callable[[], object], timeout: float, what: str) -> object:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = condition()
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"not within {timeout:.0f} s: {what}")


def start_mission(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, str, Path]:
    mission = f"sig{secrets.token_hex(3)}"
    run_dir = tmp_path / "run"
    log = open(tmp_path / "launcher.log", "wb")  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "up", *LONG_MISSION, "--mission", mission,
                             "--run-dir", str(run_dir), "--no-live", "--no-view", *extra],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, mission, run_dir


def role_titles(mission: str, run_dir: Path) -> set[str]:
    titles = processes_of(mission, run_dir).values()
    return {role for role in ROLES if any(line.startswith(f"bjot {role} [{mission}]") for line in titles)}


@pytest.mark.parametrize("sig, spawner", [(signal.SIGTERM, "fork"), (signal.SIGHUP, "exec")])
def test_a_stop_signal_stops_every_role_and_writes_the_report(tmp_path: Path, sig: int, spawner: str) -> None:
    proc, mission, run_dir = start_mission(tmp_path, "--spawn", spawner)
    try:
        # mid-way: every role runs and the mission has started moving (a robot reported its status)
        poll(lambda: role_titles(mission, run_dir) == ROLES, 240, f"every role of {mission} running")
        timeline = run_dir / "timeline.jsonl"
        poll(lambda: timeline.exists() and '"status"' in timeline.read_text(), 240, "a robot's status")
        proc.send_signal(sig)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    out = (tmp_path / "launcher.log").read_text()
    assert code == 128 + sig, out[-3000:]
    assert f"stopped by {signal.Signals(sig).name}" in out
    assert not processes_of(mission, run_dir), "a role outlived its launcher"
    report = load_report(run_dir)
    assert signal.Signals(sig).name in report["stop_reason"], report["stop_reason"]
    assert not report["mission"]["completed"]
    reported = {(p["role"], p["id"]) for p in report["processes"] if p["reported"]}
    assert reported == {("scanner", 0), ("ap", 0), ("ap", 1), ("robot", 0), ("robot", 1), ("robot", 2)}
    assert json.loads((run_dir / "config.json").read_text())["mission"] == mission
    for name in ("bytes.csv", "mission.png"):
        assert (run_dir / name).exists(), name


def test_roles_end_when_their_launcher_is_killed_9(tmp_path: Path) -> None:
    proc, mission, run_dir = start_mission(tmp_path)
    try:
        poll(lambda: role_titles(mission, run_dir) == ROLES, 240, f"every role of {mission} running")
        left = processes_of(mission, run_dir)
        assert any("forkserver" in line for line in left.values()), left
        # each role is found by its name, as an operator would (`pgrep -f`, then `kill`)
        found = subprocess.run(["pgrep", "-f", f"bjot robot 2 \\[{mission}\\]"], capture_output=True, text=True)
        assert len(found.stdout.split()) == 1, found
        assert cmdline(int(found.stdout)).startswith(f"bjot robot 2 [{mission}]")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        # "within seconds": the parent-death signal; the deadline is generous for a loaded machine
        poll(lambda: not processes_of(mission, run_dir), 30, "every role and the fork server gone")
    finally:
        for pid in processes_of(mission, run_dir):
            os.kill(pid, signal.SIGKILL)


def _tied_child(launcher: str) -> subprocess.Popen:
    """A process that ties itself to `launcher` (a LAUNCHER_ENV value) and then waits forever."""
    script = ("import sys, time\nfrom common.role import tie_to_launcher\n"
              "print(tie_to_launcher(), flush=True)\ntime.sleep(600)\n")
    env = {k: v for k, v in os.environ.items() if k != LAUNCHER_ENV}
    if launcher:
        env[LAUNCHER_ENV] = launcher
    return subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, text=True)


def test_the_watch_ends_a_role_whose_launcher_is_not_its_parent() -> None:
    """The fallback to the parent-death signal: a launcher that is not the direct parent (a wrapper between)."""
    fake = subprocess.Popen(["sleep", "600"])
    child = _tied_child(launcher_identity(fake.pid))
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "True"
        time.sleep(0.5)
        assert child.poll() is None, "tied to a live launcher, it keeps running"
        fake.kill()
        fake.wait()
        assert child.wait(timeout=30) == -signal.SIGTERM
    finally:
        for p in (fake, child):
            if p.poll() is None:
                p.kill()


def test_a_role_started_by_hand_is_tied_to_nothing() -> None:
    child = _tied_child("")
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "False"
    finally:
        child.kill()
        child.wait()


def test_ps_lists_a_running_mission_and_stop_ends_it_cleanly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BJOT_RUNTIME_DIR", str(tmp_path / "runtime"))
    proc, mission, run_dir = start_mission(tmp_path)
    try:
        poll(lambda: role_titles(mission, run_dir) == ROLES, 240, f"every role of {mission} running")

        def listed() -> list[dict]:
            out = subprocess.run([sys.executable, "-m", "app.cli", "ps", "--json"], capture_output=True, text=True,
                                 timeout=60)
            missions = [m for m in json.loads(out.stdout) if m["mission"] == mission]
            return missions if missions and len(missions[0]["roles"]) >= len(ROLES) else []

        (record,) = poll(listed, 120, "the mission in bjot ps, with its roles")
        assert record["pid"] == proc.pid and record["run_dir"] == str(run_dir.resolve()) and record["phase"]
        by_name = {f"{r['role']} {r['id']}": r for r in record["roles"]}
        assert all(by_name[f"{role} 0" if role == "scanner" else role]["alive"] for role in ROLES), by_name
        assert f"[{mission}]" in cmdline(by_name["robot 2"]["pid"])
        table = subprocess.run([sys.executable, "-m", "app.cli", "ps"], capture_output=True, text=True, timeout=60)
        assert mission in table.stdout and str(run_dir.resolve()) in table.stdout
        out = subprocess.run([sys.executable, "-m", "app.cli", "stop", str(run_dir)], capture_output=True,
                             text=True, timeout=200)
        assert out.returncode == 0 and "stopped mission" in out.stdout, out.stderr
        assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "SIGTERM" in load_report(run_dir)["stop_reason"]
    assert not (run_dir / "launcher.json").exists()
    assert not listed()
    again = subprocess.run([sys.executable, "-m", "app.cli", "stop", str(run_dir)], capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and "no mission is running" in again.stderr


def test_sigterm_to_collect_writes_its_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`bjot collect` follows roles it did not start: SIGTERM stops it as Ctrl-C does, report and all."""
    from common.ports import free_port

    monkeypatch.setenv("BJOT_RUNTIME_DIR", str(tmp_path / "runtime"))
    for _ in range(5):  # a free port can be taken before the router binds it: then another one
        port = free_port()
        router = subprocess.Popen([sys.executable, "-m", "app.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        poll(lambda r=router, p=port: r.poll() is not None or _accepts(p), 60, "the router listening or gone")
        if router.poll() is None:
            break
    run_dir = tmp_path / "collected"
    log = open(tmp_path / "collect.log", "wb")  # noqa: SIM115 - closed with the process
    collect = subprocess.Popen([sys.executable, "-m", "app.cli", "collect", "--robots", "2", "--aps", "1",
                                "--victims", "4", "--map-size", "16", "--mission", "sigcollect", "--no-live",
                                "--no-view", "--connect", f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir)],
                               stdout=log, stderr=subprocess.STDOUT)
    try:
        poll(lambda: (run_dir / "launcher.json").exists(), 120, "the collector running (its launcher.json)")
        assert json.loads((run_dir / "launcher.json").read_text())["command"] == "collect"
        collect.send_signal(signal.SIGTERM)
        assert collect.wait(timeout=120) == 128 + signal.SIGTERM, (tmp_path / "collect.log").read_text()[-2000:]
    finally:
        for p in (collect, router):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert load_report(run_dir)["stop_reason"] == "interrupted (SIGTERM)"
    assert not (run_dir / "launcher.json").exists()
