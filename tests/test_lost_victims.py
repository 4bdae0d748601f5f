"""benchmarks/lost_victims.py's classification of a lost victim on hand-made worlds: blind-reachable (some robot
alone and blind, with its own rules, rescues it: a fleet loss) or blind-unreachable (the true map has a first walk
within the battery, but no robot knowing only what it senses makes it)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

from common.energy import RESERVE
from common.world import FULL_ENERGY, World, distance_fields

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "lost_victims.py"
_spec = importlib.util.spec_from_file_location("lost_victims", _PATH)
lv = importlib.util.module_from_spec(_spec)
sys.modules["lost_victims"] = lv
_spec.loader.exec_module(lv)


def corridor(pocket: bool) -> World:
    """A 95x21 hall: the robot starts next to station 0, the one victim fits only from station 1, 89 cells east. With
    `pocket`, a dead-end bay (open towards the robot) lies on the straight line: the true way round it is 94.8 cells,
    within one battery, but a blind robot walks into the bay first."""
    g = np.zeros((21, 95), dtype=np.uint8)
    if pocket:
        g[4, 12:41] = 1
        g[16, 12:41] = 1
        g[4:17, 40] = 1
    return World(g, np.array([[92, 10]]), np.array([[1, 9], [90, 10]]), np.array([[1, 10]]), seed=0)


def classify_world(world: World) -> tuple[dict, float]:
    st = [tuple(map(int, s)) for s in world.stations]
    fields = distance_fields(world.grid, st, corner_cutting=world.corner_cutting)
    start_dist = fields[:, [10], [1]].T
    station_dist = fields[:, world.stations[:, 1], world.stations[:, 0]].T
    robots = {0: {"from_state_file": False, "start": [1, 10], "charged_at": [0]}}
    tries = lv.blind_tries(world, robots, [1], start_dist, station_dist, 0)
    assert tries, "a robot whose battery covers station 1 is tried"
    assert "dry" not in tries.values()
    return lv.classify(set(), [0], {0: tries}), float(start_dist[0, 1])


def test_an_open_hall_is_a_fleet_loss():
    cls, true = classify_world(corridor(pocket=False))
    assert true + RESERVE <= FULL_ENERGY
    assert cls == {"lost": [0], "blind_reachable": [0], "blind_unreachable": []}


def test_a_dead_end_bay_makes_it_blind_unreachable():
    cls, true = classify_world(corridor(pocket=True))
    assert true + RESERVE <= FULL_ENERGY  # reachable at the start on the true map ...
    assert cls == {"lost": [0], "blind_reachable": [], "blind_unreachable": [0]}  # ... but by no blind robot


def test_a_rescued_victim_is_not_lost():
    assert lv.classify({0}, [0], {}) == {"lost": [], "blind_reachable": [], "blind_unreachable": []}


def _run_folder(tmp_path: Path, map_path: str) -> Path:
    from common.config import MissionConfig

    run = tmp_path / "run"
    run.mkdir()
    cfg = MissionConfig.model_validate({"seed": 1, "robots": 4, "aps": 2, "victims": 16, "world": {"map": map_path}})
    (run / "config.json").write_text(cfg.model_dump_json())
    (run / "report.json").write_text("{}")
    return run


def test_a_run_whose_worktree_is_gone_reads_the_public_map_of_the_same_name(tmp_path: Path, capsys) -> None:
    """A matrix run from a worktree since removed names a map path that no longer exists: the analysis reads the
    public map of that name from this checkout instead, and says so."""
    from common.config import MissionConfig
    from common.maps import BENCHMARK_DIR

    run = _run_folder(tmp_path, "/gone/worktree/benchmarks/maps/movingai/maze-32-32-4.map")
    cfg = MissionConfig.model_validate_json((run / "config.json").read_text())
    found = lv._map_found(cfg, run)
    assert found.world.map == str(BENCHMARK_DIR / "maze-32-32-4.map") and found.seed == cfg.seed
    assert "is gone; reading" in capsys.readouterr().err
    assert lv._map_found(found, run) is found, "a map that exists is read as it is"


def test_a_run_whose_map_is_nowhere_is_skipped_with_one_line(tmp_path: Path, capsys) -> None:
    """A map neither where the run names it nor among the public maps: one line naming the run, exit 1, no
    traceback."""
    run = _run_folder(tmp_path, "/gone/worktree/no-such-map.map")
    assert lv.main([str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "skipped" in err[0] and "no-such-map.map" in err[0]
