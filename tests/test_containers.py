"""Containers for real (docs/deploy.md, "Containers for real"): every role in its own podman container from the
repository's compose files, a whole mission, its run folder in a mounted volume; secured with an outsider that
gets no session; a robot container killed mid-mission. The real tier needs root, podman, podman-compose and the
image (deploy/build_image.sh); without them it skips, saying which is missing. The script and converter checks
above it run everywhere."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
IMAGE = "localhost/bjot:latest"

# A small mission: the compose files' services are its superset (robots 0-2 of 0-5 start, both APs).
SMALL = """\
mission = "m1"
seed = {seed}
robots = 3
aps = 2
victims = 12
timeout_s = 300.0
join_timeout_s = 120.0

[world]
kind = "rubble"
size = 32

[allocation]
algorithm = "greedy"

[robot]
pathfinder = "astar-replan"
step_delay_s = {step_delay}
"""


def _load(name: str) -> Any:
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"bjot_deploy_{name}", DEPLOY / f"{name}.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------------------- everywhere (no podman needed)


def test_build_image_says_which_tool_is_missing(tmp_path: Path) -> None:
    """With none of podman, runc, debootstrap on PATH: one line per tool, how to install it, exit 2."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("dirname",):
        os.symlink(shutil.which(tool) or f"/usr/bin/{tool}", bin_dir / tool)
    out = subprocess.run([shutil.which("bash") or "/bin/bash", str(DEPLOY / "build_image.sh")],
                         env={"PATH": str(bin_dir)}, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines == [f"build_image.sh: {t} is not installed: apt-get install -y {t} (Debian/Ubuntu, as root)"
                     for t in ("podman", "runc", "debootstrap")]


def test_scripts_refuse_bad_arguments() -> None:
    for script, argv, says in (
        ("build_image.sh", ["--frobnicate"], "unknown argument '--frobnicate'"),
        ("container_mission.sh", ["--kill", "robot-1"], None),  # podman may be missing first: any clear line
        ("container_mission.sh", ["--bogus"], "unknown argument '--bogus'"),
    ):
        out = subprocess.run(["bash", str(DEPLOY / script), *argv], capture_output=True, text=True, timeout=30)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, (script, out.stderr)
        assert says is None or says in out.stderr, out.stderr
        assert "Traceback" not in out.stderr


def test_kube_play_converts_the_manifests_as_a_cluster_would_name_them() -> None:
    """Deployments and StatefulSets become Pods named as their Service (or the StatefulSet's pod) would resolve
    in a cluster, `$(POD_INDEX)` the ordinal, the mission a file mount, no restart of a finished role; Services
    and NetworkPolicies are reported as not played."""
    kp = _load("kube_play")
    k8s = DEPLOY / "k8s"
    docs = kp.load(sorted(p for p in k8s.glob("*.yaml") if p.name != "kustomization.yaml"))
    pods, skipped = kp.convert(docs, DEPLOY / "mission.toml")
    by_name = {p["metadata"]["name"]: p for p in pods}
    assert set(by_name) == {"bjot-router", "bjot-scanner", "bjot-ap-0", "bjot-ap-1",
                            *(f"bjot-robot-{i}" for i in range(6))}
    robot3 = by_name["bjot-robot-3"]["spec"]
    (c,) = robot3["containers"]
    assert c["args"][:3] == ["robot", "--id", "3"] and "tcp/bjot-router:7447" in c["args"]
    assert {"name": "POD_INDEX", "value": "3"} in c["env"]
    assert robot3["restartPolicy"] == "Never" and robot3["hostname"] == "bjot-robot-3"
    mission = next(v for v in robot3["volumes"] if v["name"] == "mission")
    assert mission == {"name": "mission", "hostPath": {"path": str(DEPLOY / "mission.toml"), "type": "File"}}
    assert all("subPath" not in m for m in c["volumeMounts"])
    assert {"Service bjot-router", "NetworkPolicy bjot-roles"} <= set(skipped)
    with pytest.raises(kp.KubePlayError, match="replicas 2"):
        kp.convert([{"kind": "Deployment", "metadata": {"name": "x"}, "spec": {"replicas": 2}}], DEPLOY)


def test_container_radio_tbf_matches_the_netns_launcher() -> None:
    """The tbf a robot container gets is the one app/netns.py puts on a radio veth (same bucket and queue)."""
    radio = _load("container_radio")
    argv = radio.tbf_argv("eth0", 250.0)
    assert argv[:8] == ["tc", "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate"]
    assert argv[8] == "250kbit"
    burst, limit = int(argv[10]), int(argv[12])
    assert burst == 2 * 1514 and limit == 31250 + burst  # 2 MTU frames; 1 s of 250 kbit/s + the bucket
    with pytest.raises(radio.RadioError, match="NODE=CONTAINER"):
        radio.parse_nodes(["robot-0"])


# --------------------------------------------------------------------------- the real thing


def _why_not() -> str | None:
    if shutil.which("podman") is None:
        return "podman is not installed (apt-get install -y podman runc debootstrap)"
    if os.geteuid() != 0:
        return "containers on a bridge network with tc need root"
    if shutil.which("podman-compose") is None:
        return "podman-compose is not installed (pip install podman-compose)"
    if subprocess.run(["podman", "image", "exists", IMAGE], capture_output=True, timeout=60).returncode != 0:
        return f"no image {IMAGE}: build it with deploy/build_image.sh"
    label = subprocess.run(["podman", "image", "inspect", "--format", '{{ index .Labels "bjot.source" }}', IMAGE],
                           capture_output=True, text=True, timeout=60).stdout.strip()
    if label != _load("source_hash").source_hash():
        return f"image {IMAGE} was built from other code (bjot.source {label or 'none'}): rebuild it with " \
               "deploy/build_image.sh"
    return None


WHY_NOT = _why_not()
real = pytest.mark.skipif(WHY_NOT is not None, reason=WHY_NOT or "")


def mission(tmp_path: Path, *argv: str, seed: int = 1, step_delay: float = 0.005,
            expect_rc: int = 0) -> tuple[dict[str, Any], Path]:
    toml = tmp_path / "mission.toml"
    toml.write_text(SMALL.format(seed=seed, step_delay=step_delay))
    runs = tmp_path / "run"
    out = subprocess.run(["bash", str(DEPLOY / "container_mission.sh"), "--mission", str(toml), "--runs", str(runs),
                          "--timeout", "400", *argv], capture_output=True, text=True, timeout=600)
    assert out.returncode == expect_rc, out.stdout[-2000:] + out.stderr[-3000:]
    assert f"run folder: {runs}" in out.stdout
    return json.loads((runs / "report.json").read_text()), runs


def assert_completed_in_containers(report: dict[str, Any], runs: Path, robots: int = 3) -> None:
    m = report["mission"]
    assert m["completed"] and m["victims_rescued"] == m["victims_total"] == 12, m
    procs = report["processes"]
    assert sorted((p["role"], p["id"]) for p in procs) == sorted(
        [("scanner", 0), ("ap", 0), ("ap", 1), *(("robot", i) for i in range(robots))])
    assert all(p["reported"] for p in procs)
    assert len({p["host"] for p in procs}) == len(procs), "each role must run in its own container (hostname)"
    for name in ("report.json", "bytes.csv", "mission.mcap", "config.json"):
        assert (runs / name).stat().st_size > 0, name
    for link, c in report["bytes"]["by_link"].items():
        assert c["offered"] == c["delivered"] + c["dropped"], (link, c)


@real
def test_star_compose_mission_in_containers(tmp_path: Path) -> None:
    """compose.yaml: router, scanner, 2 APs, 3 robots and the collector, each a container on a bridge network;
    every container exits 0 (the router on SIGTERM at the end)."""
    report, runs = mission(tmp_path)
    assert_completed_in_containers(report, runs)
    codes = json.loads((runs / "containers" / "timing.json").read_text())["containers"]
    assert set(codes) == {"router", "scanner", "ap-0", "ap-1", "robot-0", "robot-1", "robot-2", "collector"}
    assert all(c == {"exit_code": 0, "oom_killed": False} for c in codes.values()), codes


@real
def test_secured_edge_compose_mission_and_an_outsider_gets_no_session(tmp_path: Path) -> None:
    """compose.edge.yaml + compose.edge.secure.yaml: every site's router a container of its own on TLS + mTLS +
    ACL, every AP its client with its own AP certificate; an outsider
    container on the same network, with the CA certificate and no certificate of its own (or made-up
    credentials), gets no session; the control with a member's certificate and config gets one."""
    report, runs = mission(tmp_path, "--edge", "--secure", "--outsider", seed=2)
    assert_completed_in_containers(report, runs)
    assert report["router"] == "tls/router-0:7447, tls/router-1:7447" and report["refused"]["total"] == 0
    codes = json.loads((runs / "containers" / "timing.json").read_text())["containers"]
    assert {"router-0", "router-1", "ap-0", "ap-1"} <= set(codes), codes  # the site routers apart from the APs
    outsider = [json.loads(line) for line in (runs / "containers" / "outsider.jsonl").read_text().splitlines()]
    assert len(outsider) == 2 * 4 + 1 and outsider[-1] == {"summary": "ok", "attempts": 8, "sessions": []}
    member = [json.loads(line) for line in (runs / "containers" / "member.jsonl").read_text().splitlines()]
    assert member[-1]["summary"] == "ok" and len(member[-1]["sessions"]) == 2


@real
def test_a_killed_robot_container_does_not_stop_the_mission(tmp_path: Path) -> None:
    """`podman kill` (SIGKILL) of robot 1's container mid-mission: the others finish its victims."""
    report, runs = mission(tmp_path, "--kill", "robot-1@5", step_delay=0.06, seed=3)
    m = report["mission"]
    assert m["completed"] and m["victims_rescued"] == 12 and m["robots_unreported"] == [1], m
    codes = json.loads((runs / "containers" / "timing.json").read_text())["containers"]
    assert codes["robot-1"]["exit_code"] == 137 and codes["collector"]["exit_code"] == 0
