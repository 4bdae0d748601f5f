"""CCQ environments: the numpy core follows common.world's rules; Gymnasium and PettingZoo conformance."""

from __future__ import annotations

import numpy as np
import pytest

from common.world import MOVE_COSTS, MOVES, generate_map, move_allowed, sense
from policy.ccq import ARRIVAL_REWARD, PAPER_DIM, RELATIVE_DIM
from policy.envs import CCQGymEnv, CCQParallelEnv, MapBank, VecGridCore


@pytest.fixture(scope="module")
def bank() -> MapBank:
    grids = [generate_map("rubble", 12, seed=1), generate_map("city", 16, seed=2), generate_map("random", (10, 7), 3)]
    return MapBank.from_grids(grids)


def test_bank_pads_with_obstacles_and_keeps_sizes(bank: MapBank) -> None:
    assert bank.grids.shape == (3, 18, 18)
    np.testing.assert_array_equal(bank.sizes[2], [10, 7])
    np.testing.assert_array_equal(bank.grid(2), generate_map("random", (10, 7), 3))
    assert bank.grids[2, 8:, :].all() and bank.grids[2, :, 11:].all()


@pytest.mark.parametrize("corner_cutting", [False, True])
def test_core_sensing_and_moves_follow_world_rules(bank: MapBank, corner_cutting: bool) -> None:
    if corner_cutting:
        bank = MapBank.from_grids([bank.grid(m) for m in range(len(bank))], corner_cutting=True)
    core = VecGridCore(bank, 12, "paper", seed=4, auto_reset=False, max_steps=10_000, battery_min=100)
    core.reset()
    refused_squeezes = 0
    core.battery[:] = 1e9  # walk long enough to see many cells
    rng = np.random.default_rng(0)
    for _ in range(200):
        bits = core.sense()
        for i in range(core.n):
            grid = bank.grid(int(core.map_idx[i]))
            np.testing.assert_array_equal(bits[i], sense(grid, tuple(core.pos[i])))
        actions = rng.integers(0, 8, core.n)
        before, bat = core.pos.copy(), core.battery.copy()
        _, mask = core.observe()
        r = core.step(actions)
        for i in range(core.n):
            dx, dy = MOVES[actions[i]]
            grid = bank.grid(int(core.map_idx[i]))
            allowed = move_allowed(grid, int(before[i][0]), int(before[i][1]), int(actions[i]), corner_cutting)
            assert mask[i][actions[i]] == allowed  # the mask is the world's move rule
            refused_squeezes += int(not allowed and not bits[i][actions[i]])
            if not allowed:  # ineligible: stays, pays nothing
                assert r.invalid[i] and tuple(core.pos[i]) == tuple(before[i]) and core.battery[i] == bat[i]
            elif not (r.arrived[i] or r.truncated[i]):
                assert tuple(core.pos[i]) == (before[i][0] + dx, before[i][1] + dy)
                assert core.battery[i] == pytest.approx(bat[i] - MOVE_COSTS[actions[i]])
        done = r.arrived | r.dead | r.truncated
        if done.any():
            core.reset_envs(np.flatnonzero(done))
            core.battery[done] = 1e9
    # Without corner cutting some diagonals onto free cells were refused (a side blocked); with it, none.
    assert (refused_squeezes > 0) != corner_cutting


def test_arrival_pays_100_and_ends(bank: MapBank) -> None:
    core = VecGridCore(bank, 1, "relative", auto_reset=False)
    grid = np.zeros((6, 6), dtype=np.uint8)
    core = VecGridCore(MapBank.from_grids([grid]), 1, "relative", auto_reset=False)
    core.reset_envs(np.array([0]), starts=np.array([[1, 1]]), goals=np.array([[3, 1]]), batteries=np.array([50.0]))
    r1 = core.step(np.array([2]))  # E
    assert not r1.arrived[0] and r1.reward[0] == pytest.approx(100 * np.exp(-1 / 2))
    r2 = core.step(np.array([2]))
    assert r2.arrived[0] and r2.reward[0] == ARRIVAL_REWARD and r2.finished.tolist() == [0]
    assert r2.episode_length[0] == pytest.approx(2.0) and r2.episode_success[0]


def test_out_of_energy_is_terminal() -> None:
    core = VecGridCore(MapBank.from_grids([np.zeros((8, 8), dtype=np.uint8)]), 1, "paper", auto_reset=False)
    core.reset_envs(np.array([0]), starts=np.array([[0, 0]]), goals=np.array([[7, 0]]), batteries=np.array([1.5]))
    r = core.step(np.array([2]))
    assert r.dead[0] and not r.arrived[0]


def test_auto_reset_returns_terminal_observation(bank: MapBank) -> None:
    grid = np.zeros((5, 5), dtype=np.uint8)
    core = VecGridCore(MapBank.from_grids([grid]), 1, "paper", auto_reset=True)
    core.reset_envs(np.array([0]), starts=np.array([[0, 0]]), goals=np.array([[1, 0]]), batteries=np.array([50.0]))
    r = core.step(np.array([2]))
    assert r.arrived[0]
    np.testing.assert_allclose(r.next_obs[0, :2], [0.25, 0.0])  # at the target: the transition's s'
    assert r.obs.shape == (1, PAPER_DIM)


def test_gymnasium_env_passes_the_env_checker(bank: MapBank) -> None:
    from gymnasium.utils.env_checker import check_env

    env = CCQGymEnv(bank, features="relative")
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs["observation"].shape == (RELATIVE_DIM,) and obs["action_mask"].dtype == np.int8
    np.testing.assert_array_equal(obs["action_mask"], info["action_mask"])


def test_gymnasium_reset_options_take_a_user_grid() -> None:
    grid = np.zeros((5, 5), dtype=np.uint8)
    grid[1, 1] = 1
    env = CCQGymEnv(features="paper")
    obs, info = env.reset(seed=0, options={"grid": grid, "start": (0, 0), "goal": (4, 4), "battery": 30.0})
    np.testing.assert_array_equal(obs["action_mask"], 1 - sense(grid, (0, 0)))
    obs, reward, term, trunc, info = env.step(3)  # SE onto the obstacle: stays in place
    assert info["invalid_action"] and info["position"] == (0, 0) and not term


def test_pettingzoo_parallel_api(bank: MapBank) -> None:
    from pettingzoo.test import parallel_api_test

    parallel_api_test(CCQParallelEnv(n_robots=3, bank=bank, max_steps=60), num_cycles=200)


def test_pettingzoo_same_seed_same_episode(bank: MapBank) -> None:
    from pettingzoo.test.seed_test import parallel_seed_test

    parallel_seed_test(lambda: CCQParallelEnv(n_robots=2, bank=bank, max_steps=40), num_cycles=100)


def test_pettingzoo_robots_share_one_map(bank: MapBank) -> None:
    env = CCQParallelEnv(n_robots=4, bank=bank)
    obs, infos = env.reset(seed=5)
    assert len(set(env.core.map_idx.tolist())) == 1 and set(obs) == set(env.possible_agents)
