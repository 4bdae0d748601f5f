"""Load: 32 robots and 4 APs in one `bjot up` on this machine, within a bounded time."""

import pytest

from app.launcher import run_mission
from common.config import load_config

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_32_robots_4_aps_complete_in_bounded_time(tmp_path):
    cfg = load_config(overrides=["robots=32", "aps=4", "victims=128", "world.size=64", "seed=2",
                                 "allocation.algorithm=greedy", "robot.pathfinder=astar-replan", "timeout_s=240"])
    report = run_mission(cfg, run_dir=tmp_path / "run", live=False, quiet=True)
    ms = report["mission"]
    assert ms["completed"] and ms["victims_rescued"] == 128, ms["victims_missed"]
    assert ms["robots_out_of_energy"] == 0
    assert ms["wall_s"] < 180, f"32 robots took {ms['wall_s']} s"
    assert all(p["reported"] for p in report["processes"]) and len(report["processes"]) == 37
