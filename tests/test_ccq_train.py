"""CCQ pre-training (tiny configs), greedy evaluation, the checkpoint entry point and the A*-walk baseline."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common.pathfinding import astar
from common.world import MOVES_ARRAY, generate_map
from experiments.ccq import astar_walk, held_out_maps, make_tasks
from policy.ccq import LearnerConfig, load_checkpoint
from policy.envs import MapBank
from policy.train_ccq import CCQTrainConfig, evaluate_greedy, linear_schedule, main, make_eval_tasks, train

torch.set_num_threads(1)


def tiny(**kw: object) -> CCQTrainConfig:
    base: dict[str, object] = dict(
        n_maps=4, map_sizes=(8, 10), n_envs=4, total_steps=600, batch_size=32, eval_every_steps=300, eval_tasks=8,
        eval_maps=2, eval_map_sizes=(8,), eps_decay_steps=300, threads=1,
        learner=LearnerConfig(learning_starts=64, buffer_size=2000),
    )
    base.update(kw)
    return CCQTrainConfig.model_validate(base)


def test_tiny_training_run_produces_weights_evals_and_episodes() -> None:
    result = train(tiny(), np.random.default_rng(0))
    assert result.env_steps == 600 and result.updates > 0 and len(result.evals) == 2
    assert result.weights["fc1.weight"].shape == (256, 13) and result.parameters == 137_224
    assert len(result.episode_reward_per_step) > 0 and np.all(result.episode_reward_per_step <= 100.0)
    assert 0.0 <= result.evals[-1]["success"] <= 1.0


def test_training_is_deterministic_for_a_seed() -> None:
    a = train(tiny(features="relative", total_steps=200, eval_every_steps=200), np.random.default_rng(3))
    b = train(tiny(features="relative", total_steps=200, eval_every_steps=200), np.random.default_rng(3))
    np.testing.assert_array_equal(a.weights["out.weight"], b.weights["out.weight"])


def test_stop_at_success_reports_the_time() -> None:
    result = train(tiny(stop_at_success=0.0001, total_steps=10_000), np.random.default_rng(0))
    assert result.env_steps < 10_000 or result.time_to_success_s is None
    if result.evals[-1]["success"] > 0:
        assert result.time_to_success_s is not None


def test_greedy_evaluation_of_the_one_step_optimum_on_open_maps() -> None:
    bank = MapBank.from_grids([np.zeros((12, 12), dtype=np.uint8)])
    tasks = make_eval_tasks(20, 0, bank=bank)

    def q_fn(obs: np.ndarray) -> np.ndarray:
        rel = obs[:, 2:4] * (obs[:, 4:5] * 64)
        return -np.linalg.norm(rel[:, None, :] - MOVES_ARRAY[None], axis=2)

    res = evaluate_greedy(q_fn, tasks, "relative")
    assert res.success == 1.0 and res.ratio_median == pytest.approx(1.0) and res.ratio_p90 == pytest.approx(1.0)


def test_linear_schedule() -> None:
    assert linear_schedule(0.9, 0.01, 100, 0) == 0.9
    assert linear_schedule(0.9, 0.01, 100, 50) == pytest.approx(0.455)
    assert linear_schedule(0.9, 0.01, 100, 500) == 0.01


def test_entry_point_writes_a_small_safetensors_checkpoint(tmp_path, capsys) -> None:
    out = tmp_path / "c.safetensors"
    sets = ["n_maps=3", "map_sizes=[8]", "n_envs=4", "batch_size=16", "eval_tasks=4", "eval_maps=1",
            "eval_map_sizes=[8]", "threads=1", 'learner={"learning_starts": 32, "buffer_size": 500}']
    argv = ["--features", "relative", "--out", str(out), "--steps", "200"]
    for item in sets:
        argv += ["--set", item]
    assert main(argv) == 0
    weights, meta = load_checkpoint(out)
    assert meta["features"] == "relative" and weights["fc1.weight"].shape == (256, 15)
    assert out.stat().st_size < 300_000
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["env_steps"] == 200 and summary["config"]["features"] == "relative"


def test_astar_walk_on_an_open_map_walks_the_optimal_path() -> None:
    grid = np.zeros((10, 10), dtype=np.uint8)
    walk = astar_walk(grid, (0, 0), (7, 3))
    assert walk.optimal_length == pytest.approx(astar(grid, (0, 0), (7, 3)).length)
    assert walk.walked_steps >= 7 and walk.expanded >= 8


def test_astar_walk_backtracks_through_the_search_tree() -> None:
    grid = generate_map("rubble", 24, seed=5, density=0.25)
    names, grids = ["m"], [grid]
    tasks = make_tasks(names, grids, 5, seed=0)
    for s, t, opt in zip(tasks.starts, tasks.goals, tasks.optimal, strict=True):
        walk = astar_walk(grid, tuple(s), tuple(t))
        assert walk.optimal_length == pytest.approx(opt)
        # Visiting every expanded cell costs at least the optimal path and one move per expansion.
        assert walk.walked_length >= opt - 1e-9 and walk.walked_steps >= walk.expanded - 1


def test_astar_walk_unreachable() -> None:
    grid = np.zeros((6, 6), dtype=np.uint8)
    grid[:, 3] = 1
    assert astar_walk(grid, (0, 0), (5, 5)).optimal_length == float("inf")


def test_held_out_maps_cover_kinds_and_sizes(tmp_path) -> None:
    names, grids = held_out_maps(quick=True, seed=0)
    assert {n[:4] for n in names} == {"rubb", "city", "rand"} and {g.shape[0] for g in grids} == {24, 48}
    np.save(tmp_path / "u.npy", np.zeros((9, 11), dtype=np.uint8))
    names, grids = held_out_maps(quick=True, seed=0, maps=[tmp_path / "u.npy"])
    assert names == ["u.npy"] and grids[0].shape == (9, 11)
