"""CCQ pathfinders: the Pathfinder contract, no hang on unreachable targets, the loop fix, fine-tuning, rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from common.pathfinding import astar
from common.world import MOVES, MOVES_ARRAY, generate_map, largest_free_component
from policy.ccq import PAPER_DIM, RELATIVE_DIM, CCQNet, LearnerConfig, ccq_state_dict_numpy, save_checkpoint
from policy.ccq_pathfinder import (
    CCQMemoryPathfinder,
    CCQPathfinder,
    make_pathfinder,
    rollout_path,
    simulate,
)
from policy.pathfinding import AStarReplanPathfinder

torch.set_num_threads(1)


def random_weights(dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    torch.manual_seed(seed)
    return ccq_state_dict_numpy(CCQNet(dim))


def greedy_q(self: CCQPathfinder, obs: np.ndarray) -> np.ndarray:
    """Q of the 1-step optimum (closest neighbour to the target), read off the relative features."""
    rel = obs[0, 2:4] * (obs[0, 4] * 64)
    return -0.05 * np.linalg.norm(rel[None, :] - MOVES_ARRAY, axis=1)


class GreedyCCQ(CCQPathfinder):
    q_values = greedy_q


class GreedyMemory(CCQMemoryPathfinder):
    q_values = greedy_q


def u_trap() -> np.ndarray:
    """A U open towards the robot (west), the target behind its closed east side: greedy descent loops."""
    grid = np.zeros((15, 15), dtype=np.uint8)
    grid[3, 4:10] = 1
    grid[11, 4:10] = 1
    grid[3:12, 9] = 1
    return grid


def enclosed_goal() -> np.ndarray:
    grid = np.zeros((12, 12), dtype=np.uint8)
    grid[6:11, 6] = 1
    grid[6:11, 10] = 1
    grid[6, 6:11] = 1
    grid[10, 6:11] = 1
    return grid


def check_walk(grid: np.ndarray, path: list[tuple[int, int]]) -> None:
    for a, b in zip(path, path[1:], strict=False):
        assert (b[0] - a[0], b[1] - a[1]) in MOVES and grid[b[1], b[0]] == 0


def test_make_pathfinder_names(tmp_path) -> None:
    assert isinstance(make_pathfinder("astar-replan", 10, 10, seed=0), AStarReplanPathfinder)
    ckpt = save_checkpoint(random_weights(PAPER_DIM), tmp_path / "p.safetensors")
    pf = make_pathfinder("ccq", 10, 10, seed=0, checkpoint=ckpt)
    assert isinstance(pf, CCQPathfinder) and pf.name == "ccq" and pf.features == "paper"
    mem = make_pathfinder("ccq-memory", 10, 10, seed=0, checkpoint=save_checkpoint(random_weights(RELATIVE_DIM),
                                                                                 tmp_path / "r.safetensors"))
    assert isinstance(mem, CCQMemoryPathfinder) and mem.name == "ccq-memory" and mem.features == "relative"
    with pytest.raises(ConfigError, match="unknown pathfinder"):
        make_pathfinder("dijkstra", 10, 10, seed=0)
    with pytest.raises(ConfigError, match="does not exist"):
        make_pathfinder("ccq", 10, 10, seed=0, checkpoint=tmp_path / "none.safetensors")


@pytest.mark.parametrize("name", ["ccq", "ccq-memory"])
def test_shipped_checkpoints_load(name: str) -> None:
    pf = make_pathfinder(name, 48, 48, seed=0)
    ep = simulate(pf, np.zeros((48, 48), dtype=np.uint8), (2, 2), (20, 9), 100.0)
    assert ep.reached


def test_unreachable_target_is_a_failure_within_the_budget() -> None:
    grid = enclosed_goal()
    ccq = CCQPathfinder(12, 12, random_weights(PAPER_DIM), fine_tune=False, max_steps=80)
    ep = simulate(ccq, grid, (1, 1), (8, 8), battery=1e6, max_steps=10_000)
    assert not ep.reached and ep.reason == "step_budget" and ep.steps == 80
    mem = CCQMemoryPathfinder(12, 12, random_weights(RELATIVE_DIM), fine_tune=False, max_steps=500)
    ep = simulate(mem, grid, (1, 1), (8, 8), battery=1e6, max_steps=10_000)
    assert not ep.reached and ep.reason == "unreachable" and ep.steps < 500
    # A target on an obstacle is unreachable too.
    mem = CCQMemoryPathfinder(12, 12, random_weights(RELATIVE_DIM), fine_tune=False)
    assert simulate(mem, grid, (1, 1), (6, 8), battery=1e6).reason == "unreachable"


def test_greedy_policy_loops_in_a_u_and_the_memory_variant_escapes() -> None:
    grid = u_trap()
    w = random_weights(RELATIVE_DIM)
    plain = simulate(GreedyCCQ(15, 15, w, fine_tune=False), grid, (1, 7), (13, 7), battery=100.0)
    assert not plain.reached  # it walks into the U and oscillates until the energy is gone
    assert len(set(plain.path)) < 12 and plain.reason in ("out_of_energy", "step_budget")
    # Any map-free method walks into the U before it can see its closed end: compare with A* replanning.
    replan = simulate(AStarReplanPathfinder(15, 15), grid, (1, 7), (13, 7), battery=100.0)
    assert replan.reached and replan.length > 1.5 * astar(grid, (1, 7), (13, 7)).length
    # Default: the fallback takes over as soon as the robot backs away from its best distance.
    mem = GreedyMemory(15, 15, w, fine_tune=False)
    ep = simulate(mem, grid, (1, 7), (13, 7), battery=100.0)
    assert ep.reached and mem.loops >= 1 and ep.length < 1.15 * replan.length
    check_walk(grid, ep.path)
    # The visit penalty alone (no fallback) also walks it out, on a longer path.
    mem = GreedyMemory(15, 15, w, fine_tune=False, visit_penalty=1.0, loop_visits=10**6, escape_slack=None)
    ep = simulate(mem, grid, (1, 7), (13, 7), battery=100.0)
    assert ep.reached and mem.loops == 0 and ep.length < 1.3 * replan.length
    check_walk(grid, ep.path)


def test_memory_variant_is_complete_even_with_an_untrained_net() -> None:
    # Whatever the network says, loop detection + A* on the sensed cells reaches every reachable target.
    rng = np.random.default_rng(0)
    for seed, kind in enumerate(("rubble", "city", "random")):
        grid = generate_map(kind, 16, seed=seed, density=0.25)
        cells = np.argwhere(largest_free_component(grid))[:, ::-1]
        for _ in range(4):
            s, t = cells[rng.integers(len(cells), size=2)]
            if tuple(s) == tuple(t):
                continue
            pf = CCQMemoryPathfinder(16, 16, random_weights(RELATIVE_DIM, seed), fine_tune=False, max_steps=3000)
            ep = simulate(pf, grid, tuple(s), tuple(t), battery=1e6, max_steps=3000)
            assert ep.reached, (kind, s, t, ep.reason)
            check_walk(grid, ep.path)


def test_rollout_path_for_the_ap() -> None:
    known = u_trap()
    path, length, reached = rollout_path(random_weights(RELATIVE_DIM), known, (1, 7), (13, 7), 1e6, 2000)
    assert reached and path[0] == (1, 7) and path[-1] == (13, 7)
    check_walk(known, path)
    steps = zip(path, path[1:], strict=False)
    assert length == pytest.approx(sum(np.hypot(b[0] - a[0], b[1] - a[1]) for a, b in steps))
    path, length, reached = rollout_path(random_weights(PAPER_DIM), enclosed_goal(), (1, 1), (8, 8), 100.0, 50)
    assert not reached and len(path) <= 51


def test_online_fine_tuning_changes_the_weights() -> None:
    w = random_weights(RELATIVE_DIM)
    pf = CCQMemoryPathfinder(16, 16, w, fine_tune=True, update_every=1,
                             learner=LearnerConfig(batch_size=8, learning_starts=16, buffer_size=256))
    grid = np.zeros((16, 16), dtype=np.uint8)
    for goal in ((15, 15), (0, 15)):
        simulate(pf, grid, (0, 0), goal, battery=1e6, max_steps=40)
    assert pf.updates > 0 and pf.recorded > 16
    assert not np.allclose(pf.model_weights()["out.bias"], w["out.bias"])


def test_step_budget_bounds_decisions() -> None:
    pf = CCQPathfinder(30, 30, random_weights(PAPER_DIM), fine_tune=False, max_steps=7)
    ep = simulate(pf, np.zeros((30, 30), dtype=np.uint8), (0, 0), (29, 29), battery=1e6, max_steps=100)
    assert ep.steps <= 7 and (ep.reached or ep.reason == "step_budget")
