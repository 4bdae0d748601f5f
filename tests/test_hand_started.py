"""Roles started by hand, as on separate hosts: `bjot router`, `bjot scanner`, `bjot ap`, `bjot robot`
with --connect, then `bjot collect` follows the mission, stops it and writes the run folder; plain, and
secured (TLS + usrpwd + ACL, every process its own user, the collector as the launcher user)."""

import json
import shutil
import subprocess
import sys

import pytest

from app.launcher import wait_for_port
from app.zenoh_security import prepare_secure_run
from common.ports import free_port

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # whole missions

MISSION = ["--robots", "2", "--aps", "1", "--victims", "6", "--map-size", "24", "--seed", "4", "--mission", "byhand",
           "--allocator", "greedy", "--pathfinder", "astar-replan"]


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_roles_started_by_hand_complete_a_mission(tmp_path, secure):
    if secure and shutil.which("openssl") is None:
        pytest.skip("openssl makes the CA")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = []
    sec = prepare_secure_run(tmp_path / "secrets", "byhand", 2, 1, port) if secure else None

    def creds(role: str, pid: int | None = None) -> list[str]:
        return ["--zenoh-config", str(sec.user_config(role, pid))] if sec else []

    if sec:
        endpoint = sec.endpoint

    def start(*args: str) -> subprocess.Popen:
        log = open(tmp_path / f"{args[0]}-{len(procs)}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "app.cli", *args], stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        router = start("router", "--listen", endpoint, *(["--config", str(sec.router_config)] if sec else []))
        wait_for_port(port, 60, router)
        start("scanner", *MISSION, "--connect", endpoint, *creds("scanner"))
        start("ap", "--id", "0", *MISSION, "--connect", endpoint, *creds("ap", 0))
        for rid in (0, 1):
            start("robot", "--id", str(rid), *MISSION, "--connect", endpoint, *creds("robot", rid))
        out = subprocess.run([sys.executable, "-m", "app.cli", "collect", *MISSION, "--connect", endpoint,
                              *creds("launcher"), "--run-dir", str(tmp_path / "run"), "--no-live", "--view-port", "0"],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
        for p in procs[1:]:
            assert p.wait(timeout=40) == 0, "a role did not stop cleanly after the collector's stop"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["mission"]["completed"] and report["mission"]["victims_rescued"] == 6
    assert all(p["reported"] for p in report["processes"]) and len(report["processes"]) == 4
    assert report["router"] == endpoint and report["refused"]["total"] == 0
    # the collector served the live view and recorded the timeline and mission.mcap (docs/view.md)
    assert "live view: http://127.0.0.1:" in out.stdout
    final = json.loads((tmp_path / "run" / "timeline.jsonl").read_text().splitlines()[-1])
    assert final["k"] == "final" and final["rescued"] == 6 and final["collector_offered_bytes"] == 0
    assert (tmp_path / "run" / "mission.mcap").stat().st_size > 0
