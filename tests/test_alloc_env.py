"""The allocation env: the paper's rewards exactly, b_re as a fraction, pluggable costs, PettingZoo masks."""

from __future__ import annotations

import numpy as np
import pytest

from edge.allocation import CallbackCost, MatrixCost
from edge.allocation.env import (
    REWARD_NEW_VICTIM,
    REWARD_STATION,
    REWARD_STAY,
    REWARD_VISITED,
    AllocationEnv,
    EnvConfig,
    make_parallel_env,
)


def line_env(b_re: float = 0.2, rescue: str = "budget", cost=None, **kw) -> AllocationEnv:
    # Victims at x = 10, 30, 70; one station at x = 0; one robot placed at x = 0.
    env = AllocationEnv(np.array([[10.0, 0], [30, 0], [70, 0]]), np.array([[0.0, 0]]), 1, n_envs=1,
                        config=EnvConfig(b_re=b_re, rescue=rescue, **kw), cost=cost, extent=(100, 10),
                        rescue_costs=np.array([20.0, 20.0, 20.0]))
    env.set_state(0, np.array([[0.0, 0.0]]), np.array([100.0]), np.zeros(3, bool))
    return env


def test_rewards_follow_the_paper() -> None:
    env = line_env()
    assert env.step_robot(0, np.array([0]))[0] == REWARD_NEW_VICTIM  # 100 - 10 - 20 = 70; 70 - 20 >= 10
    assert env.energy[0, 0] == pytest.approx(70.0)
    assert env.step_robot(0, np.array([0]))[0] == REWARD_VISITED  # visited: travel 0, no rescue
    # Victim at 70: b - c = 70 - 60 - 20 < b_re → stay.
    pos = env.pos[0, 0].copy()
    assert env.step_robot(0, np.array([2]))[0] == REWARD_STAY
    assert np.array_equal(env.pos[0, 0], pos) and env.energy[0, 0] == pytest.approx(70.0)
    assert env.step_robot(0, np.array([3]))[0] == REWARD_STATION  # station refills to full
    assert env.energy[0, 0] == pytest.approx(100.0)


def test_nearest_station_rule_gives_minus_100() -> None:
    # From x=0 with 100: victim at 30 → 100 - 30 - 20 = 50 ≥ 20 but 50 - 20 = 30 ≥ 30 → accepted;
    # with b_re = 0.25: 50 - 25 = 25 < 30 to the station → the second rule rejects it.
    assert line_env(0.2).step_robot(0, np.array([1]))[0] == REWARD_NEW_VICTIM
    assert line_env(0.25).step_robot(0, np.array([1]))[0] == REWARD_STAY


def test_masks_match_the_rules() -> None:
    env = line_env()
    m = env.action_masks()[0, 0]
    for a in range(env.n_actions):
        probe = line_env()
        r = probe.step_robot(0, np.array([a]))[0]
        assert (r != REWARD_STAY) == bool(m[a])


def test_b_re_must_be_a_fraction() -> None:
    with pytest.raises(ValueError):
        line_env(b_re=20.0)


def test_pluggable_costs() -> None:
    double = CallbackCost(lambda a, b: 2.0 * abs(float(a[0]) - float(b[0])))
    env = AllocationEnv(np.array([[10.0, 0]]), np.array([[0.0, 0]]), 1, cost=double,
                        start_pool=np.array([[0.0, 0.0]]), rescue_costs=np.array([20.0]),
                        config=EnvConfig(rescue="budget"))
    env.reset()
    env.step_robot(0, np.array([0]))
    assert env.energy[0, 0] == pytest.approx(100 - 20 - 20)
    pts = np.array([[0, 0], [10, 0]])
    mat = MatrixCost(pts, np.array([[0.0, 15.0], [15.0, 0.0]]))
    env2 = AllocationEnv(np.array([[10.0, 0]]), np.array([[0.0, 0]]), 1, cost=mat, rescue_costs=np.array([20.0]),
                         start_pool=np.array([[0.0, 0.0]]), config=EnvConfig(rescue="budget"))
    env2.reset()
    env2.step_robot(0, np.array([0]))
    assert env2.energy[0, 0] == pytest.approx(100 - 15 - 20)


def test_vectorised_episodes_end_and_report() -> None:
    rng = np.random.default_rng(0)
    env = AllocationEnv(rng.random((12, 2)) * 30, rng.random((3, 2)) * 30, 3, n_envs=8, extent=(30, 30), seed=1)
    assert env.obs().shape == (8, 3, env.obs_dim) and env.obs_dim == 3 + 6 + 6 + 12
    assert np.allclose(env.obs_robot(1), env.obs()[:, 1])
    seen = 0
    for _ in range(3 * env.max_steps):
        _, _, _, info = env.step(rng.integers(0, env.n_actions, size=(8, 3)))
        if "done_envs" in info:
            seen += len(info["done_envs"])
            assert np.all(info["episode_reward"] <= REWARD_NEW_VICTIM)
            env.reset(info["done_envs"])
    assert seen >= 8


def test_observe_travel_adds_features() -> None:
    env = line_env(observe_travel=True)
    assert env.obs_dim == 3 + 2 + 2 + 3 + 4
    assert np.allclose(env.obs()[0, 0, -4:], np.array([10, 30, 70, 0]) / 100.0)


def test_pettingzoo_parallel_env() -> None:
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    rng = np.random.default_rng(0)
    env = make_parallel_env(rng.random((8, 2)) * 20, rng.random((2, 2)) * 20, 2, extent=(20, 20))
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=3)
    o = obs["robot_0"]
    assert o["action_mask"].shape == (10,) and o["observation"].shape == (env.core.obs_dim,)
    while env.agents:
        # Robot 1 acts first in the core only after robot 0, so check robot 0: its mask is exact.
        m0 = obs["robot_0"]["action_mask"]
        acts = {a: int(np.flatnonzero(obs[a]["action_mask"])[0]) if obs[a]["action_mask"].any() else 0
                for a in env.agents}
        obs, rewards, term, trunc, _ = env.step(acts)
        if m0.any():
            assert rewards["robot_0"] != REWARD_STAY
