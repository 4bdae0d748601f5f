"""Roles started by hand, as on separate hosts: `bjot router`, `bjot scanner`, `bjot ap`, `bjot robot`
with --connect, then `bjot collect` follows the mission, stops it and writes the run folder."""

import json
import subprocess
import sys

import pytest

from app.launcher import free_port, wait_for_port

pytestmark = pytest.mark.integration

MISSION = ["--robots", "2", "--aps", "1", "--victims", "6", "--map-size", "24", "--seed", "4", "--mission", "byhand",
           "--allocator", "greedy", "--pathfinder", "astar-replan"]


def test_roles_started_by_hand_complete_a_mission(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = []

    def start(*args: str) -> subprocess.Popen:
        log = open(tmp_path / f"{args[0]}-{len(procs)}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "app.cli", *args], stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        router = start("router", "--listen", endpoint)
        wait_for_port(port, 60, router)
        start("scanner", *MISSION, "--connect", endpoint)
        start("ap", "--id", "0", *MISSION, "--connect", endpoint)
        for rid in (0, 1):
            start("robot", "--id", str(rid), *MISSION, "--connect", endpoint)
        out = subprocess.run([sys.executable, "-m", "app.cli", "collect", *MISSION, "--connect", endpoint,
                              "--run-dir", str(tmp_path / "run"), "--no-live", "--view-port", "0"],
                             capture_output=True, text=True,
                             timeout=120)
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
    # the collector served the live view and recorded the timeline and mission.mcap (docs/view.md)
    assert "live view: http://127.0.0.1:" in out.stdout
    final = json.loads((tmp_path / "run" / "timeline.jsonl").read_text().splitlines()[-1])
    assert final["k"] == "final" and final["rescued"] == 6 and final["collector_offered_bytes"] == 0
    assert (tmp_path / "run" / "mission.mcap").stat().st_size > 0
