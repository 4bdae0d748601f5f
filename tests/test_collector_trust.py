"""Issue 24, the launcher and collector trust nothing: forged metrics, statuses and events, written by an encoder
built from docs/wire.md alone (plain msgpack, not common/wire.py), fed to a real Launcher's inbox through a fake
bus. A message whose ids do not match its key or the mission, a final report with missing fields or absurd
values, or another process's report, is refused and counted; none stops report.json from being written; a flood
of new robot ids leaves the launcher's counts and mission.mcap intact."""

from __future__ import annotations

import json
import queue
from pathlib import Path
from typing import Any

import msgpack
import pytest

from app.collector_checks import check_inbound, check_metrics
from app.launcher import Launcher
from app.roles import mission_roles
from common import wire
from common.config import load_config
from common.keys import Keys
from common.meter import ByteMeter
from common.transport import Inbound

ROOT = "bjot/c1"


def cfg_small():  # noqa: ANN201
    return load_config(overrides=["robots=3", "aps=1", "victims=4", "world.size=16", "seed=2", "mission=\"c1\"",
                                  'allocation.algorithm="greedy"'])


# ---- the attacker's encoders, from docs/wire.md §1-2 (positional msgpack arrays, format version 1)

def metrics_bytes(role: str, role_id: int, pid: int, counters: dict[str, Any]) -> bytes:
    return msgpack.packb([1, 10, role, role_id, pid, "h", counters], use_bin_type=True)


def status_bytes(rid: int, seq: int, x: int, y: int, steps: int, rescued: list[int]) -> bytes:
    packed = b"".join(v.to_bytes(2, "little") for v in rescued)
    return msgpack.packb([1, 3, rid, seq, x, y, 100.0, 1, 0, 1, steps, 0.0, packed], use_bin_type=True)


def robot_report(rid: int, rescued: list[int], **counters: Any) -> dict[str, Any]:
    """What a robot's final report looks like (common/role.py `finish`), its counters trimmed to what the report
    reads."""
    return {"role": "robot", "id": rid, "pid": 4242, "host": "h", "cpu_s": 1.0, "max_rss_mb": 90.0,
            "bytes": ByteMeter(f"robot-{rid}").snapshot(), "refused": {},
            "counters": {"rescued": rescued, "steps": 10, "distance": 10.0, "energy_used": 10.0, "battery": 90.0,
                         "charges": 0, "legs": [], **counters}}


class FakeBus:
    def __init__(self, cfg) -> None:  # noqa: ANN001
        self.inbox: queue.Queue = queue.Queue()
        self.keys = Keys(cfg.mission)

    def hear(self, key: str, data: bytes) -> None:
        self.inbox.put(Inbound(key, wire.decode(data)))


@pytest.fixture
def launcher(tmp_path: Path) -> Launcher:
    cfg = cfg_small().model_copy(update={"output_dir": str(tmp_path)})
    return Launcher(cfg, tmp_path, port=1, live=False)


def drain(launcher: Launcher, bus: FakeBus) -> None:
    while not bus.inbox.empty():
        launcher._drain(bus, 0.01)  # noqa: SLF001 - the launcher's own loop step, on a fake bus


def test_metrics_must_match_their_key_and_the_mission() -> None:
    cfg = cfg_small()
    roles = set(mission_roles(cfg))
    ok = wire.decode(metrics_bytes("robot", 2, 1, robot_report(2, [1])))
    assert check_inbound(cfg, f"{ROOT}/metrics/robot/2", ok, roles) is None
    assert check_inbound(cfg, f"{ROOT}/metrics/robot/1", ok, roles) == "role or id differs from its key"
    assert check_inbound(cfg, f"{ROOT}/metrics/ap/2", ok, roles) == "role or id differs from its key"
    far = wire.decode(metrics_bytes("robot", 7, 1, robot_report(7, [])))
    assert check_inbound(cfg, f"{ROOT}/metrics/robot/7", far, roles) == "no such process in the mission"
    inside = wire.decode(metrics_bytes("robot", 2, 1, robot_report(1, [])))  # the report names robot 1
    assert check_inbound(cfg, f"{ROOT}/metrics/robot/2", inside, roles) == "role or id differs from its message"


@pytest.mark.parametrize(("change", "reason"), [
    (lambda r: r.pop("bytes"), "missing fields"),
    (lambda r: r.pop("counters"), "missing fields"),
    (lambda r: r.pop("pid"), "missing fields"),
    (lambda r: r.update(host=3), "missing fields"),
    (lambda r: r.update(bytes={"format": "x"}), "bytes malformed"),
    (lambda r: r["counters"].update(rescued=[0, 0]), "rescued list does not fit the mission"),
    (lambda r: r["counters"].update(rescued=[65535]), "rescued list does not fit the mission"),
    (lambda r: r["counters"].update(steps=2**63), "steps out of range"),
    (lambda r: r["counters"].update(steps=-1), "steps out of range"),
    (lambda r: r["counters"].update(distance="far"), "distance out of range"),
    (lambda r: r["counters"].update(energy_used=1e300), "energy_used out of range"),
    (lambda r: r["counters"].update(legs=[{"start": [0]}]), "legs malformed"),
    (lambda r: r.update(refused={"status": {"x": "many"}}), "refused malformed"),
    (lambda r: r.update(cpu_s=True), "cpu_s out of range"),
])
def test_absurd_or_missing_fields_are_refused(change: Any, reason: str) -> None:
    cfg = cfg_small()
    report = robot_report(0, [1])
    change(report)
    msg = wire.decode(metrics_bytes("robot", 0, 1, report))
    assert check_metrics(cfg, "robot", 0, msg.counters) == reason


def test_ap_counters_are_checked() -> None:
    cfg = cfg_small()
    base = {"role": "ap", "id": 0, "pid": 7, "host": "h", "bytes": ByteMeter("ap-0").snapshot(),
            "counters": {"rescued_by": {"0": 1}}}
    assert check_metrics(cfg, "ap", 0, base) is None
    assert check_metrics(cfg, "ap", 0, {**base, "counters": {"rescued_by": {"0": 9}}}) == \
        "rescued_by does not fit the mission"
    assert check_metrics(cfg, "ap", 0, {**base, "counters": {"rescued_by": {"x": 1}}}) == "rescued_by malformed"
    assert check_metrics(cfg, "ap", 0, {**base, "counters": {"models": "many"}}) == "models malformed"


def test_forged_metrics_never_rewrite_another_robot_nor_stop_the_report(launcher: Launcher, tmp_path: Path) -> None:
    bus = FakeBus(launcher.cfg)
    real = robot_report(2, [1, 3])
    bus.hear(f"{ROOT}/metrics/robot/2", metrics_bytes("robot", 2, 4242, real))
    bus.hear(f"{ROOT}/metrics/robot/2", metrics_bytes("robot", 0, 1, robot_report(0, [0, 1, 2, 3])))  # wrong key
    bus.hear(f"{ROOT}/metrics/robot/2", metrics_bytes("robot", 2, 4242, robot_report(2, [0, 1, 2, 3])))  # rewrite
    no_bytes = robot_report(1, [0])
    no_bytes.pop("bytes")
    bus.hear(f"{ROOT}/metrics/robot/1", metrics_bytes("robot", 1, 1, no_bytes))
    drain(launcher, bus)
    assert launcher.metrics[("robot", 2)]["counters"]["rescued"] == [1, 3]
    assert ("robot", 1) not in launcher.metrics
    refused = launcher.refusals.snapshot()["metrics"]
    assert refused == {"role or id differs from its key": 1, "differs from the report already held": 1,
                       "missing fields": 1}
    report = launcher.finish()
    on_disk = json.loads((tmp_path / "report.json").read_text())
    assert on_disk["mission"]["victims_rescued"] == report["mission"]["victims_rescued"] == 2
    assert on_disk["refused"]["by_process"]["launcher/0"]["metrics"]["missing fields"] == 1
    assert on_disk["mission"]["completed"] is False


def test_a_report_the_checks_let_through_but_the_builder_cannot_use_is_dropped(launcher: Launcher,
                                                                                tmp_path: Path) -> None:
    # a leg off the map passes the field checks (cells are uint16) but the path-quality A* cannot run on it
    report = robot_report(0, [0], legs=[{"target": 0, "start": [0, 0], "goal": [60000, 60000], "steps": 3,
                                          "length": 3.0, "reached": True, "detour": False}])
    launcher.metrics[("robot", 0)] = report
    launcher.metrics[("robot", 1)] = robot_report(1, [2])
    out = launcher.finish()
    assert ("robot", 0) not in launcher.metrics
    assert out["refused"]["by_process"]["launcher/0"]["metrics"]["unusable in the report"] == 1
    assert json.loads((tmp_path / "report.json").read_text())["mission"]["victims_rescued"] == 1


def test_a_flood_of_new_robot_ids_is_refused_and_the_mcap_is_written(launcher: Launcher, tmp_path: Path) -> None:
    launcher.timeline.start(launcher.started)
    bus = FakeBus(launcher.cfg)
    for rid in range(3, 3000):
        bus.hear(f"{ROOT}/robot/{rid}/status", status_bytes(rid, 1, 1, 1, 1, []))
    bus.hear(f"{ROOT}/robot/1/status", status_bytes(0, 1, 1, 1, 1, [0, 1, 2, 3]))  # robot 0 on robot 1's key
    x0, y0 = (int(v) for v in launcher.timeline.world.robot_starts[0])  # robot 0 where it starts: plausible
    bus.hear(f"{ROOT}/robot/0/status", status_bytes(0, 1, x0, y0, 1, []))
    drain(launcher, bus)
    assert set(launcher.status) == {0}
    assert launcher.rescued == set()
    refused = launcher.refusals.snapshot()["status"]
    assert refused == {"robot id outside the mission": 2997, "robot id differs from its key": 1}
    launcher.finish()
    assert (tmp_path / "mission.mcap").stat().st_size > 0
    assert (tmp_path / "report.json").exists()


def test_a_robot_report_claiming_more_than_its_state_file_is_an_anomaly(tmp_path: Path) -> None:
    from app.report import rescue_truth
    from common.run_folder import robot_state_path
    from common.state import RobotState

    cfg = cfg_small().model_copy(update={"output_dir": str(tmp_path)})
    RobotState(position=(1, 1), battery=90.0, steps=10, distance=10.0, energy_used=10.0, rescued=[],
               charges=0, legs=[]).save(robot_state_path(tmp_path, 0))
    # robot 0's credentials: a status that made the AP credit every victim, and a final report to match
    robots = [{"id": 0, "counters": {"rescued": [0, 1, 2, 3]}}]
    aps = [{"counters": {"rescued_by": {"0": 0, "1": 0, "2": 0, "3": 0}}}]
    truth, anomalies = rescue_truth(cfg, robots, aps)
    assert truth == []
    kinds = {a["kind"] for a in anomalies}
    assert kinds == {"robot_report_claims_rescues_its_state_file_lacks", "ap_credited_rescues_the_robot_did_not_make"}


def test_a_faked_complete_is_not_completed(launcher: Launcher, tmp_path: Path) -> None:
    launcher.metrics[("ap", 0)] = {"role": "ap", "id": 0, "pid": 7, "host": "h", "bytes": ByteMeter("ap-0").snapshot(),
                                   "counters": {"lead": True, "victims_rescued": 4,
                                                "rescued_by": {"0": 0, "1": 0, "2": 0, "3": 0}}}
    for rid in range(3):
        launcher.metrics[("robot", rid)] = robot_report(rid, [])
    launcher.stop_reason = "mission complete: all rescued"
    report = launcher.finish()
    assert report["mission"]["completed"] is False
    kinds = {a["kind"] for a in report["mission"]["anomalies"]}
    assert "mission_complete_declared_with_victims_missing" in kinds
    assert "ap_credited_rescues_the_robot_did_not_make" in kinds
    ledger = report["mission"]["rescues"]  # claimed, confirmed and refused, apart
    assert ledger["claimed"] == [0, 1, 2, 3] and ledger["confirmed"] == []
    assert ledger["claimed_not_confirmed"] == [0, 1, 2, 3]
