"""A thin slice of benchmarks/mission_matrix.py: a few short whole missions through the script's own functions.

Small size on a 32x32 map, greedy allocation, A*-replan robots, seeds 1 and 2, no fault and robot 0 killed as
soon as it first reports (timed by a condition on the launcher's view, not a sleep). Every mission must complete
with every victim rescued exactly once and no stall.
"""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "mission_matrix.py"
_spec = importlib.util.spec_from_file_location("mission_matrix", _PATH)
mm = importlib.util.module_from_spec(_spec)
sys.modules["mission_matrix"] = mm  # dataclasses look their module up by name
_spec.loader.exec_module(mm)

FAST = ["allocation.algorithm=greedy", "robot.pathfinder=astar-replan", "world.size=32", "robot_lost_s=6"]


def test_seed_and_name_parsing():
    assert mm.parse_seeds("3") == [1, 2, 3]
    assert mm.parse_seeds("1,5") == [1, 5]
    # canonical order: default runs first so outage10 can calibrate on it
    assert mm.parse_names("outage10,default", mm.CONDITIONS, "conditions") == ["default", "outage10"]
    with pytest.raises(SystemExit):
        mm.parse_names("nope", mm.CONDITIONS, "conditions")


@pytest.mark.integration
@pytest.mark.slow
def test_small_missions_default_and_early_robot_kill(tmp_path):
    rows = mm.run_matrix(["small"], [1, 2], ["default", "kill_robot_early"], tmp_path, FAST, timeout_s=150.0,
                         progress=lambda r: print(mm.progress_line(r)))
    mm.write_outputs(tmp_path, rows, {"test": True})
    print("\n" + mm.markdown(rows))
    assert len(rows) == 4
    for r in rows:
        what = (r["size"], r["condition"], r["seed"])
        assert "error" not in r, (what, r.get("error"))
        assert r["completed"], (what, r["given_up_reasons"], r["victims_lost"], r["stop_reason"])
        assert r["rescued_exactly_once"] and r["duplicates_in_robot_lists"] == 0, what
        assert not r["stalled"] and not r["timed_out"], (what, r["stop_reason"])
        assert r["victims_rescued"] == r["victims_total"] == 16, what
        assert r["first_move_s"] is not None and r["walked_over_planned"] is not None, what
        assert r["ok"], what
    for r in rows:
        if r["condition"] == "kill_robot_early":
            assert [f["fault"] for f in r["faults"]] == ["kill robot 0"], r["faults"]
            assert r["robots_unreported"] == [0], r["robots_unreported"]
    saved = json.loads((tmp_path / "matrix.json").read_text())
    assert saved["aggregate"]["missions"] == 4 and saved["aggregate"]["completed_fraction"] == 1.0
    assert mm.failures(rows) == []
    assert (tmp_path / "matrix.csv").read_text().count("\n") == 5


def test_map_axis_parsing():
    maps = mm.parse_maps("generated,public:maze")
    assert maps[0] == mm.GENERATED and {m.kind for m in maps[1:]} == {"maze"} and len(maps) >= 3
    assert all(o.startswith("world.map=") for m in maps[1:] for o in m.overrides)
    assert mm.parse_maps(None) == [mm.GENERATED]
    crop = mm.parse_maps("den520d@40:40:96:96")
    assert [m.name for m in crop] == ["den520d@40:40:96:96"] and "world.crop=[40,40,96,96]" in crop[0].overrides
    with pytest.raises(SystemExit):
        mm.parse_maps("den520d@40:40")
    with pytest.raises(SystemExit):
        mm.parse_maps("no-such-map")


def test_a_map_file_named_like_a_benchmark_map_keeps_its_kind(tmp_path):
    text = "type octile\nheight 2\nwidth 3\nmap\n...\n.@.\n"
    for name in ("ht_mansion_n.map", "maze-128-128-1.map", "my_site.map"):
        (tmp_path / name).write_text(text)
    maps = mm.parse_maps(",".join(str(tmp_path / n) for n in ("ht_mansion_n.map", "maze-128-128-1.map", "my_site.map"))
                         + f",{tmp_path / 'maze-128-128-1.map'}@0:0:2:2")
    assert [(m.name, m.kind) for m in maps] == [("ht_mansion_n", "game"), ("maze-128-128-1", "maze"),
                                                ("my_site", "file"), ("maze-128-128-1@0:0:2:2", "maze")]


def test_a_mission_fails_below_the_joint_optimum_not_below_the_per_victim_count():
    """warehouse-10-20-10-2-1 seed 1: 13 rescued, 3 given up that some robot alone could reach, 13 the most the
    fleet could rescue together: the promise kept. One fewer rescued: broken. Older rows without the joint
    optimum fall back on the per-victim count."""
    row = {"victims_lost": [], "given_up_reachable_at_start": [2, 3, 15], "robots_out_of_energy": 0,
           "stalled": False, "victims_lost_by_fleet": 0}
    assert mm.row_ok(row)
    assert not mm.row_ok({**row, "victims_lost_by_fleet": 1})
    assert not mm.row_ok({**row, "robots_out_of_energy": 1})
    assert not mm.row_ok({**row, "victims_lost_by_fleet": None})
    assert mm.row_ok({**row, "victims_lost_by_fleet": None, "given_up_reachable_at_start": []})


@pytest.mark.integration
@pytest.mark.slow
def test_two_public_maps_keep_the_promise(tmp_path):
    """Two public benchmark maps nobody here drew (a maze and a rooms map): every victim reachable at the start is
    rescued or, if not, the report says why; no robot runs dry."""
    maps = mm.parse_maps("maze-32-32-4,room-32-32-4")
    rows = mm.run_matrix(["small"], [1], ["default"], tmp_path, FAST[:2] + ["robot_lost_s=6"], timeout_s=200.0,
                         progress=lambda r: print(mm.progress_line(r)), maps=maps)
    print("\n" + mm.markdown(rows))
    assert [r["map"] for r in rows] == ["maze-32-32-4", "room-32-32-4"]
    for r in rows:
        assert "error" not in r, (r["map"], r.get("error"))
        assert r["victims_lost_by_fleet"] == 0, (r["map"], r["victims_achievable_at_start"], r["given_up_reasons"])
        assert r["robots_out_of_energy"] == 0 and r["victims_lost"] == [] and not r["stalled"], r["map"]
        assert r["rescued_exactly_once"] and r["ok"], r["map"]
        assert r["victims_rescued"] + r["given_up"] == r["victims_total"]


def test_a_row_counts_exhausted_give_ups_and_judges_them_by_the_joint_optimum():
    """A report with one victim given up as `exhausted` (report.py: no reach claim, not refuted, not lost): the row
    lists it in `given_up_exhausted` (the table's `exhausted` column, the csv, the aggregate), and the promise is the
    joint optimum's: kept at the optimum, broken one below it."""
    proof = {"kind": "exhausted", "reach_claim": False}
    mission = {"victims_total": 3, "victims_rescued": 2, "completed": False, "robots_out_of_energy": 0, "wall_s": 9.0,
               "given_up": {"2": {"reason": "exhausted: ...", "proof": proof, "refuted": False,
                                  "judged_by": "joint optimum"}},
               "victims_lost": [], "victims_given_up_reachable": [], "victims_given_up_exhausted": [2],
               "victims_achievable_at_start": 2, "victims_lost_by_fleet": 0}
    report = {"mission": mission, "allocation": {"plans": []}, "paths": {}, "bytes": {"by_link": {}},
              "robots": [{"rescued": [0]}, {"rescued": [1]}], "stop_reason": "mission complete: 1 victims given up"}
    row = {"map": "m", "size": "small", "condition": "default", "seed": 1, "first_move_s": None,
           **mm.summarise(report, None)}
    assert row["given_up_exhausted"] == [2] and row["given_up_refuted_by_map"] == [] and row["victims_lost"] == []
    assert mm.row_ok(row) and not mm.row_ok({**row, "victims_lost_by_fleet": 1})
    row["ok"] = True
    table = mm.markdown([row])
    head, _, line = table.splitlines()[:3]
    assert "exhausted" in head.split(" | ") and line.split(" | ")[head.split(" | ").index("exhausted")] == "1"
    assert mm.aggregate([row])["victims_given_up_exhausted"] == 1 and "given_up_exhausted" in mm.CSV_FIELDS
