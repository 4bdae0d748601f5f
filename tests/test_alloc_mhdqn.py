"""MHDQN and the single-head DQN: network shapes, Algorithm 2's updates, schedule, rollout → feasible plans."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.world import generate_map, place_pois
from edge.allocation import AllocationProblem, check_feasible, make_allocator, problem_from_world
from edge.allocation.env import AllocationEnv, EnvConfig
from edge.allocation.mhdqn import DQNAllocator, MHDQNTrainConfig, QNet, Trainer, plateau, rollout


def small_env(n_envs: int = 8, seed: int = 0, **cfg) -> AllocationEnv:
    world = place_pois(generate_map("rubble", 24, seed=seed), 8, 2, 2, seed=seed)
    return AllocationEnv(world.victims, world.stations, 2, n_envs=n_envs, extent=(24, 24), seed=seed,
                         config=EnvConfig(**cfg))


def test_qnet_shapes() -> None:
    mh = QNet(20, 7, 3, multi_head=True)
    assert mh(torch.zeros(5, 3, 20)).shape == (5, 3, 7)
    assert mh.head(torch.zeros(5, 20), 1).shape == (5, 7)
    # a batched and a single matmul may round differently (CPU kernels differ by machine)
    assert torch.allclose(mh(torch.ones(1, 3, 20))[0, 2], mh.head(torch.ones(1, 20), 2)[0], atol=1e-6)
    single = QNet(20, 7, 3, multi_head=False)
    assert single(torch.zeros(5, 20)).shape == (5, 3, 7)
    assert single.out.out_features == 21  # one m × N_r output layer
    assert [m.out_features for m in mh.trunk if isinstance(m, torch.nn.Linear)] == [256, 256, 256]


def test_schedule_and_replay_start() -> None:
    cfg = MHDQNTrainConfig(total_steps=200, eps_decay_steps=1000)
    t = Trainer(small_env(), config=cfg)
    assert t.epsilon() == pytest.approx(0.9)
    t.train(total_steps=200)
    assert t.updates == 0  # replay below 10 × 32 transitions per robot
    t.env_steps = 10_000
    assert t.epsilon() == pytest.approx(0.01)
    defaults = MHDQNTrainConfig()
    assert (defaults.lr, defaults.batch_size, defaults.eps_start, defaults.eps_end, defaults.eps_decay_steps,
            defaults.learning_starts_factor, defaults.target_sync) == (1e-4, 32, 0.9, 0.01, 100_000, 10, 100)


@pytest.mark.parametrize("mode", ["fused", "sequential"])
def test_each_head_learns_only_from_its_robot(mode: str) -> None:
    t = Trainer(small_env(), config=MHDQNTrainConfig(head_update=mode, total_steps=800))
    t.train(total_steps=800)
    assert t.replay.size >= 320
    t.opt.step = lambda *a, **k: None  # keep the weights; look at the gradients
    t.replay.rewards[:, 0] = 1000.0  # robot 0's rewards change …
    t.rng = np.random.default_rng(5)
    t.update()
    g1 = t.q.heads[1].weight.grad.clone()
    t.replay.rewards[:, 0] = -1000.0
    t.rng = np.random.default_rng(5)
    t.update()
    assert torch.allclose(t.q.heads[1].weight.grad, g1)  # … head 1's gradient does not


def test_training_beats_random_on_a_small_problem() -> None:
    env = small_env()
    before = Trainer(env, config=MHDQNTrainConfig(total_steps=1)).greedy_reward(16)
    t = Trainer(small_env(), config=MHDQNTrainConfig(total_steps=8_000, eps_decay_steps=5_000, train_ratio=0.5))
    res = t.train()
    assert len(res.history) > 50
    after = t.greedy_reward(16)
    assert after > before and after > 15.0


def test_dqn_trains_and_rolls_out() -> None:
    t = Trainer(small_env(), multi_head=False, config=MHDQNTrainConfig(total_steps=3000, eps_decay_steps=2000))
    t.train()
    world = place_pois(generate_map("rubble", 24, seed=0), 8, 2, 2, seed=0)
    p = problem_from_world(world)
    a = rollout(t, p)
    assert a.algorithm == "dqn" and check_feasible(p, a) == []


def test_allocator_gives_a_feasible_complete_plan() -> None:
    world = place_pois(generate_map("rubble", 32, seed=4), 16, 3, 3, seed=4)
    p = problem_from_world(world)
    al = make_allocator("mhdqn", config={"total_steps": 6000, "eps_decay_steps": 4000})
    a = al.allocate(p, seed=1)
    assert check_feasible(p, a) == []
    assert a.unassigned == [] and sorted(a.assigned_victims(16)) == list(range(16))
    assert a.info["policy_picks"] > 0 and a.info["raw_cost"] >= a.total_cost - 1e-9
    # Further training on another cost continues from the same weights.
    before = al.trainer
    al.fine_tune_steps = 1000
    al.allocate(p, seed=1)
    assert al.trainer is before


def test_allocator_reports_unreachable_victims() -> None:
    p = AllocationProblem(np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([100.0, 100.0]),
                          np.array([[5.0, 0.0], [6.0, 1.0], [300.0, 0.0]]), np.array([[0.0, 0.0]]), np.zeros(3, bool))
    a = DQNAllocator(config=MHDQNTrainConfig(total_steps=2000, eps_decay_steps=1000)).allocate(p)
    assert a.unassigned == [2] and "too far" in a.reasons[2]
    assert check_feasible(p, a) == []


def test_train_seconds_is_only_a_cap_and_is_reported() -> None:
    world = place_pois(generate_map("rubble", 32, seed=4), 16, 3, 3, seed=4)
    p = problem_from_world(world)
    a = make_allocator("mhdqn", pretrain_steps=10**7, train_seconds=1.0, seed=2).allocate(p)
    tr = a.info["training"]
    assert a.info["train_s"] < 4.0 and tr["cap_hit"] and "cap of 1 s" in tr["cap_reason"]
    assert tr["steps_budget"] == 10**7 and 0 < tr["steps_done"] < 10**7
    assert check_feasible(p, a) == []
    # A budget the cap does not reach: done in full, no cap reported.
    b = make_allocator("mhdqn", pretrain_steps=1200, train_seconds=60.0, seed=2).allocate(p)
    tb = b.info["training"]
    assert (tb["phase"], tb["cap_hit"], tb["cap_reason"], tb["cap_s"]) == ("pretrain", False, "", 60.0)
    assert 1200 <= tb["steps_done"] < 1200 + 8 * 3 * 2  # at most one vector step (n_envs × robots) over


def test_pretrain_steps_set_the_schedule_in_steps() -> None:
    al = DQNAllocator(pretrain_steps=12_000)
    cfg = al.pretrain_config()
    assert (cfg.total_steps, cfg.eps_decay_steps) == (12_000, 10_000)  # the paper's 100k of 120k, scaled
    assert DQNAllocator().pretrain_config() == MHDQNTrainConfig()


def _plan_and_weights(p: AllocationProblem, seed: int) -> tuple[list[list[int]], list[list[int]], list[np.ndarray]]:
    al = make_allocator("mhdqn", pretrain_steps=3000, fine_tune_steps=600, seed=seed,
                        config={"n_envs": 8, "eps_decay_steps": 2000, "total_steps": 3000})
    first = al.allocate(p)
    further = al.allocate(p)  # warm start: further training, also counted in steps
    assert further.info["training"]["phase"] == "further"
    weights = [v.numpy().copy() for v in al.trainer.q.state_dict().values()]
    return first.info["raw_sequences"], further.info["raw_sequences"], weights


def test_same_seed_gives_the_same_plan_whatever_the_torch_threads() -> None:
    world = place_pois(generate_map("rubble", 24, seed=6), 10, 2, 3, seed=6)
    p = problem_from_world(world)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a = _plan_and_weights(p, seed=3)
        torch.set_num_threads(2)  # the caller's thread setting must not change the plan
        b = _plan_and_weights(p, seed=3)
        assert torch.get_num_threads() == 2  # the allocator restored it
    finally:
        torch.set_num_threads(before)
    assert a[0] == b[0] and a[1] == b[1]
    assert all(np.array_equal(x, y) for x, y in zip(a[2], b[2], strict=True))
    c = _plan_and_weights(p, seed=4)
    assert not all(np.array_equal(x, y) for x, y in zip(a[2], c[2], strict=True))  # the seed does matter


def test_plateau() -> None:
    hist = [{"episode": i, "wall_s": i / 10, "env_steps": i, "reward": min(30.0, i / 10)} for i in range(1, 1001)]
    pl = plateau(hist, window=20)
    assert pl["final"] == pytest.approx(30.0, abs=0.5)
    assert 280 <= pl["episode"] <= 320
