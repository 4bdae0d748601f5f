"""Whole missions: a real Zenoh router and every role as a separate OS process on 127.0.0.1."""

import json
from pathlib import Path

import pytest

from app.launcher import run_mission
from app.report_contract import check_run_dir
from common.config import load_config

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # whole missions


def small_mission(tmp_path: Path, *extra: str):
    # timeout_s is only a deadline (a mission ends when it completes): generous, so that a loaded machine
    # (CI) slows a mission down without failing it (the joint mission takes ~25 s idle, > 120 s at load 20).
    cfg = load_config(overrides=["robots=3", "aps=2", "victims=10", "world.size=24", "seed=3",
                                 "timeout_s=600", "join_timeout_s=20", "allocation.algorithm=greedy",
                                 "robot.pathfinder=astar-replan", *extra])
    return run_mission(cfg, run_dir=tmp_path / "run", live=False, quiet=True)


def assert_bytes_balance(report):
    assert report["bytes"]["by_link"], "no link carried any bytes"
    for link, c in report["bytes"]["by_link"].items():
        assert c["offered"] == c["delivered"] + c["dropped"], f"link {link} does not add up: {c}"


def test_small_mission_completes(tmp_path):
    report = small_mission(tmp_path)
    ms = report["mission"]
    assert ms["completed"] and ms["victims_rescued"] == 10, ms
    assert ms["robots_out_of_energy"] == 0
    assert_bytes_balance(report)
    roles = sorted((p["role"], p["id"]) for p in report["processes"])
    assert roles == [("ap", 0), ("ap", 1), ("robot", 0), ("robot", 1), ("robot", 2), ("scanner", 0)]
    assert all(p["reported"] for p in report["processes"])
    assert len({p["pid"] for p in report["processes"]}) == 6, "each role must be its own OS process"
    for t in ("poi", "tasks", "status", "event"):
        assert report["bytes"]["by_type"][t]["messages"] > 0, t
    run = tmp_path / "run"
    for name in ("report.json", "config.json", "bytes.csv", "mission.png", "bytes.png"):
        assert (run / name).exists(), name
    assert check_run_dir(run, expect_complete=True) == []  # the report.json contract, docs/contract.md §10
    assert json.loads((run / "config.json").read_text())["seed"] == 3


def test_mission_on_degraded_wireless_completes(tmp_path):
    report = small_mission(tmp_path, "links.wireless.loss.p=0.2", "links.wireless.bandwidth_kbps=100",
                           "links.wireless.latency_ms=200")
    ms = report["mission"]
    assert ms["completed"] and ms["robots_out_of_energy"] == 0, ms
    assert_bytes_balance(report)
    wireless = report["bytes"]["by_link"]["wireless"]
    assert wireless["dropped"] > 0, "20 % loss should have dropped something"


def test_joint_training_mission_with_ccq_and_mhdqn(tmp_path):
    """The paper's loop across processes: MHDQN pre-training, CCQ robots, models uploaded over a lossy
    radio, recovered, rolled out on the knowledge map, and the allocator trained further."""
    report = small_mission(tmp_path, "allocation.algorithm=mhdqn", "allocation.pretrain_steps=16000",
                           "robot.pathfinder=ccq-memory", "links.wireless.loss.p=0.1", "model_wait_s=120",
                           "model.recovery=['peer_mean', 'fallback']")
    ms = report["mission"]
    assert ms["completed"] and ms["robots_out_of_energy"] == 0, ms["victims_missed"]
    assert_bytes_balance(report)
    models = report["models"]
    assert len(models) == 3, models
    for m in models:
        assert m["codec"] == "int8" and m["bytes"] <= 150_000
        assert sum(m["filled"].values()) >= m["lost"]
        assert m["weight_rmse"] is not None and m["weight_rmse"] < 0.05
    assert report["bytes"]["by_type"]["model_chunk"]["messages"] >= 3 * 135
    joint = report["joint"]
    assert joint["models_used"] == [0, 1, 2] and joint["rollouts"] > 0
    assert joint["pretrained"]["victims_assigned"] == 10 and "further_trained" in joint
    # Anytime (the default): nn2opt's plan first, MHDQN pre-trained in the background and weighed against the
    # plan in force (taken only if better there); every victim rescued exactly once either way.
    plans = report["allocation"]["plans"]
    assert plans[0]["algorithm"] == "nn2opt" and ms["duplicate_rescues"] == 0
    (cand,) = report["allocation"]["learned_candidates"]
    assert cand["algorithm"] == "mhdqn" and cand["why"] and cand["training"]["record"]["steps_done"] >= 16000
    assert any(p["algorithm"] == "mhdqn" for p in plans) == cand["taken"]
    # Every role was forked from the warm fork server: a CCQ robot shares torch's pages instead of holding
    # ~230 MB of its own (a fresh interpreter's), which is what lets 128 of them fit on one host.
    assert report["spawner"] == "fork"
    robots = [p for p in report["processes"] if p["role"] == "robot"]
    assert all(p["private_mb"] is not None and p["private_mb"] < 120 for p in robots), robots


def test_pretrain_first_mission_dispatches_the_papers_mhdqn_plan(tmp_path):
    report = small_mission(tmp_path, "allocation.algorithm=mhdqn", "allocation.pretrain_steps=4000",
                           "allocation.mode=pretrain-first", "allocation.further_training=false")
    assert report["mission"]["completed"]
    assert report["allocation"]["plans"][0]["algorithm"] == "mhdqn"
    assert report["allocation"]["learned_candidates"] == []
