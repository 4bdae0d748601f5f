"""The move rule: no corner cutting by default, the paper's rule behind `corner_cutting=True`, one rule everywhere."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import MissionConfig, RobotConfig
from common.errors import ConfigError
from common.pathfinding import astar
from common.world import (
    MOVES,
    SQRT2,
    World,
    allowed_actions,
    build_world,
    distance_field,
    distance_fields,
    generate_map,
    largest_free_component,
    move_allowed,
    place_pois,
    sense,
)
from policy.pathfinding import AStarReplanPathfinder
from robot.body import RobotBody
from robot.executor import TaskExecutor
from robot.process import make_robot_pathfinder

NE, SE = 1, 3


def squeeze() -> np.ndarray:
    """(1, 1) -> (2, 0) passes between two obstacles, (1, 0) and (2, 1)."""
    grid = np.zeros((4, 4), dtype=np.uint8)
    grid[0, 1] = grid[1, 2] = 1
    return grid


def test_a_diagonal_between_two_obstacles_is_refused_by_default() -> None:
    grid = squeeze()
    assert not move_allowed(grid, 1, 1, NE)
    assert move_allowed(grid, 1, 1, NE, corner_cutting=True)
    bits = sense(grid, (1, 1))
    assert not allowed_actions(bits)[NE]
    assert allowed_actions(bits, corner_cutting=True)[NE]


def test_one_blocked_side_is_enough_to_refuse_a_diagonal() -> None:
    grid = np.zeros((4, 4), dtype=np.uint8)
    grid[1, 2] = 1  # east of (1, 1): SE and NE both pass it
    assert not move_allowed(grid, 1, 1, NE) and not move_allowed(grid, 1, 1, SE)
    assert move_allowed(grid, 1, 1, 5) and move_allowed(grid, 1, 1, 7)  # SW, NW are clear
    assert move_allowed(grid, 1, 1, NE, True) and move_allowed(grid, 1, 1, SE, True)
    # Straight moves need only their destination, under both rules.
    assert not move_allowed(grid, 1, 1, 2) and move_allowed(grid, 1, 1, 0)


def test_the_map_edge_is_an_obstacle_for_the_rule() -> None:
    grid = np.zeros((4, 4), dtype=np.uint8)
    for k in range(8):
        dx, dy = MOVES[k]
        inside = 0 <= dx < 4 and 0 <= dy < 4
        assert move_allowed(grid, 0, 0, k) == inside
    with pytest.raises(ValueError, match="0..7"):
        move_allowed(grid, 0, 0, 8)


def test_allowed_actions_equals_move_allowed_on_every_neighbourhood() -> None:
    """All 256 sensor readings: the mask from the bits is the predicate on the map they came from."""
    for code in range(256):
        bits = np.array([(code >> k) & 1 for k in range(8)], dtype=np.uint8)
        grid = np.zeros((3, 3), dtype=np.uint8)
        for k, (dx, dy) in enumerate(MOVES):
            grid[1 + dy, 1 + dx] = bits[k]
        assert np.array_equal(sense(grid, (1, 1)), bits)
        for cc in (False, True):
            mask = allowed_actions(bits, cc)
            assert mask.dtype == bool and mask.shape == (8,)
            assert mask.tolist() == [move_allowed(grid, 1, 1, k, cc) for k in range(8)]
    batch = np.stack([sense(squeeze(), (1, 1)), np.zeros(8, dtype=np.uint8)])
    assert allowed_actions(batch).shape == (2, 8)
    assert not allowed_actions(batch)[0, NE] and allowed_actions(batch)[1].all()
    with pytest.raises(ValueError, match="8 entries"):
        allowed_actions(np.zeros(7))


def test_the_squeeze_costs_a_detour_by_default() -> None:
    grid = squeeze()
    assert astar(grid, (1, 1), (2, 0), corner_cutting=True).length == pytest.approx(SQRT2)
    res = astar(grid, (1, 1), (2, 0))
    # Around the obstacle at (2, 1): no path of three moves avoids both corners.
    assert res.found and res.length == pytest.approx(distance_field(grid, [(1, 1)])[0, 2])
    assert res.length > SQRT2 + 1.0
    for a, b in zip(res.path, res.path[1:], strict=False):
        k = MOVES.index((b[0] - a[0], b[1] - a[1]))
        assert move_allowed(grid, a[0], a[1], k)


def test_a_diagonal_wall_splits_the_map_only_without_corner_cutting() -> None:
    """A staircase of obstacles is a wall for a robot with a body, a sieve for the paper's rule."""
    grid = np.zeros((6, 6), dtype=np.uint8)
    for i in range(6):
        grid[i, 5 - i] = 1  # the anti-diagonal
    comp = largest_free_component(grid)
    comp_cc = largest_free_component(grid, corner_cutting=True)
    assert comp_cc.sum() == 30 and comp.sum() == 15
    assert math.isinf(astar(grid, (0, 0), (5, 5)).length)
    assert math.isinf(distance_field(grid, [(0, 0)])[5, 5])
    assert astar(grid, (0, 0), (5, 5), corner_cutting=True).found
    assert np.isfinite(distance_fields(grid, [(0, 0)], corner_cutting=True)[0, 5, 5])


def test_the_world_carries_the_rule_from_the_config() -> None:
    cfg = MissionConfig.model_validate({"robots": 2, "victims": 4, "seed": 3})
    assert cfg.world.corner_cutting is False and build_world(cfg).corner_cutting is False
    cc = cfg.model_copy(update={"world": cfg.world.model_copy(update={"corner_cutting": True})})
    assert build_world(cc).corner_cutting is True


# --------------------------------------------------------------------------- all the searches agree


@st.composite
def grids(draw: st.DrawFn) -> tuple[np.ndarray, list[tuple[int, int]]]:
    h = draw(st.integers(4, 14))
    w = draw(st.integers(4, 14))
    density = draw(st.sampled_from([0.0, 0.15, 0.3, 0.45]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    grid = (rng.random((h, w)) < density).astype(np.uint8)
    points = [(int(rng.integers(w)), int(rng.integers(h))) for _ in range(draw(st.integers(1, 4)))]
    return grid, points


@settings(max_examples=60, deadline=None)
@given(grids(), st.booleans())
def test_astar_and_all_distance_fields_agree(case: tuple[np.ndarray, list[tuple[int, int]]], cc: bool) -> None:
    grid, points = case
    fields = distance_fields(grid, points, corner_cutting=cc)
    h, w = grid.shape
    rng = np.random.default_rng(len(points))
    goals = [(int(rng.integers(w)), int(rng.integers(h))) for _ in range(4)]
    for p, f in zip(points, fields, strict=True):
        ref = distance_field(grid, [p], corner_cutting=cc)
        assert np.array_equal(np.isfinite(ref), np.isfinite(f))
        np.testing.assert_allclose(f[np.isfinite(f)], ref[np.isfinite(ref)], rtol=0, atol=1e-9)
        for g in goals:
            res = astar(grid, p, g, corner_cutting=cc)
            if math.isfinite(ref[g[1], g[0]]):
                assert res.length == pytest.approx(ref[g[1], g[0]], abs=1e-9)
                assert res.path[0] == p and res.path[-1] == g
                for a, b in zip(res.path, res.path[1:], strict=False):
                    assert move_allowed(grid, a[0], a[1], MOVES.index((b[0] - a[0], b[1] - a[1])), cc)
            else:
                assert not res.found and math.isinf(res.length)
    # The rule is symmetric: the field from p is the field to p.
    p, q = points[0], points[-1]
    there, back = fields[0][q[1], q[0]], fields[-1][p[1], p[0]]
    assert there == pytest.approx(back, abs=1e-9) if math.isfinite(there) else math.isinf(back)
    # The largest component is one connected class of the field: reachable from one of its cells, nothing more.
    comp = largest_free_component(grid, corner_cutting=cc)
    if comp.any():
        y, x = np.argwhere(comp)[0]
        reach = np.isfinite(distance_field(grid, [(int(x), int(y))], corner_cutting=cc))
        assert np.array_equal(reach, comp)
    # No corner cutting only removes moves: every distance is at least the paper's.
    if not cc:
        paper = distance_fields(grid, points, corner_cutting=True)
        assert np.all(fields >= paper - 1e-9)


def test_the_largest_component_is_the_largest_class() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        grid = (rng.random((12, 12)) < 0.4).astype(np.uint8)
        for cc in (False, True):
            comp = largest_free_component(grid, corner_cutting=cc)
            seen = np.zeros_like(comp)
            sizes = []
            for y, x in np.argwhere(grid == 0):
                if not seen[y, x]:
                    reach = np.isfinite(distance_field(grid, [(int(x), int(y))], corner_cutting=cc))
                    seen |= reach
                    sizes.append(int(reach.sum()))
            assert comp.sum() == max(sizes)


# --------------------------------------------------------------------------- the users of the rule


def squeeze_world(corner_cutting: bool = False, seed: int = 4) -> World:
    """A dense random map: many free cells meet only at a corner between two obstacles."""
    grid = generate_map("random", 24, seed, density=0.35)
    return place_pois(grid, 6, 3, 2, seed, corner_cutting=corner_cutting)


def squeezes(grid: np.ndarray) -> int:
    """Diagonal moves onto free cells that the default rule refuses and the paper's allows."""
    h, w = grid.shape
    return sum(move_allowed(grid, x, y, k, True) and not move_allowed(grid, x, y, k)
               for y in range(h) for x in range(w) if not grid[y, x] for k in (1, 3, 5, 7))


def test_the_body_refuses_a_squeeze_unless_the_world_cuts_corners() -> None:
    grid = squeeze()
    for cc in (False, True):
        world = World(grid=grid, victims=np.zeros((0, 2), np.int64), stations=np.array([[3, 3]]),
                      robot_starts=np.array([[1, 1]]), seed=0, corner_cutting=cc)
        body = RobotBody(world, 0)
        if cc:
            assert body.move(NE) == pytest.approx(SQRT2) and body.position == (2, 0)
        else:
            with pytest.raises(ValueError, match="blocked"):
                body.move(NE)
            assert body.position == (1, 1) and body.battery == 100.0


@pytest.mark.parametrize("pathfinder", ["astar-replan", "ccq", "ccq-memory"])
def test_robots_never_make_a_move_the_rule_forbids(pathfinder: str) -> None:
    """Whole tours by the executor with each pathfinder (the CCQ checkpoints were trained cutting corners) on a
    map full of squeezes: every move the body makes is one the default rule allows, and the tour completes."""
    world = squeeze_world()
    assert squeezes(world.grid) > 50
    v = len(world.victims)
    for r in range(len(world.robot_starts)):
        body = RobotBody(world, r)
        pf = make_robot_pathfinder(pathfinder, world.width, world.height, r)
        ex = TaskExecutor(body, pf, world.targets(), v, RobotConfig(), corner_cutting=False)
        ex.assign(list(range(v)), 1)
        trail = [body.position]
        for _ in range(50_000):
            if not ex.busy:
                break
            ex.step()
            if body.position != trail[-1]:
                trail.append(body.position)
        assert not ex.busy and not ex.out_of_energy
        for a, b in zip(trail, trail[1:], strict=False):
            assert move_allowed(world.grid, a[0], a[1], MOVES.index((b[0] - a[0], b[1] - a[1])))


def test_a_ccq_mask_refuses_the_squeeze_its_checkpoint_would_take() -> None:
    """The mask from the sensor bits, as the CCQ pathfinder applies it, under each rule."""
    from policy.ccq_pathfinder import make_pathfinder

    grid = squeeze()
    bits = sense(grid, (1, 1))
    for cc in (False, True):
        pf = make_pathfinder("ccq", 4, 4, 0, fine_tune=False, corner_cutting=cc)
        pf.set_goal((1, 1), (2, 0), 100.0)
        action = pf.next_action((1, 1), bits, 100.0)
        assert action is not None and move_allowed(grid, 1, 1, action, cc)
        _, mask = pf._observe((1, 1), bits, 100.0)
        assert mask[NE] == cc


def test_one_rule_per_robot() -> None:
    world = squeeze_world()
    with pytest.raises(ConfigError, match="corner_cutting"):
        TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(24, 24), world.targets(), 6, RobotConfig(),
                     corner_cutting=True)
    with pytest.raises(ConfigError, match="pathfinder"):
        TaskExecutor(RobotBody(world, 0), AStarReplanPathfinder(24, 24, corner_cutting=True), world.targets(), 6,
                     RobotConfig())


def test_the_report_measures_paths_under_the_worlds_rule() -> None:
    from app.report import path_quality

    grid = squeeze()
    leg = {"start": [1, 1], "goal": [2, 0], "reached": True, "length": 5.0}
    metrics = [{"counters": {"legs": [leg], "pathfinder": "astar-replan"}}]
    for cc in (False, True):
        world = World(grid=grid, victims=np.zeros((0, 2), np.int64), stations=np.array([[3, 3]]),
                      robot_starts=np.array([[1, 1]]), seed=0, corner_cutting=cc)
        ratio = path_quality(world, metrics)["ratio_to_astar"]
        assert ratio == pytest.approx(5.0 / astar(grid, (1, 1), (2, 0), corner_cutting=cc).length)
    assert astar(grid, (1, 1), (2, 0)).length > astar(grid, (1, 1), (2, 0), corner_cutting=True).length


def test_the_ap_distances_follow_the_rule() -> None:
    from edge.planning import RobotPlanState, knowledge_distances

    world = squeeze_world()
    states = [RobotPlanState(0, tuple(map(int, world.robot_starts[0])), 100.0)]
    targets = world.targets()
    for cc in (False, True):
        dist = knowledge_distances(world.grid, targets, states, corner_cutting=cc)
        for i, (x, y) in enumerate(targets):
            field = distance_field(world.grid, [(int(x), int(y))], corner_cutting=cc)
            assert dist[i] == pytest.approx([field[ty, tx] for tx, ty in targets])


def test_the_cli_says_which_experiments_take_the_rule() -> None:
    out = subprocess.run([sys.executable, "-m", "app.cli", "experiment", "bytes", "--corner-cutting", "--out",
                          "/nonexistent-dir-is-not-needed"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--corner-cutting does not apply" in out.stderr
