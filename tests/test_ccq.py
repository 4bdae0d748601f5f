"""CCQ core: features, reward, masked selection, the masked TD target, numpy weights and checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.errors import ConfigError
from policy.ccq import (
    PAPER_DIM,
    RELATIVE_DIM,
    TENSOR_NAMES,
    CCQLearner,
    CCQNet,
    LearnerConfig,
    ccq_reward,
    ccq_state_dict_numpy,
    epsilon_greedy,
    features_for_dim,
    load_checkpoint,
    load_numpy_weights,
    masked_argmax,
    masked_max_torch,
    model_from_weights,
    numpy_forward,
    paper_features,
    parameter_count,
    relative_features,
    save_checkpoint,
    td_target,
)

# One thread: on a shared 2-core machine OpenMP threads waiting on each other cost more than they give.
torch.set_num_threads(1)


def test_network_is_the_papers_3x256_to_8() -> None:
    net = CCQNet(PAPER_DIM)
    assert parameter_count(net) == 13 * 256 + 256 + 2 * (256 * 256 + 256) + 256 * 8 + 8 == 137_224
    assert net(torch.zeros(5, PAPER_DIM)).shape == (5, 8)


def test_paper_features_are_normalised_and_ordered() -> None:
    obs = paper_features(np.array([[0, 47]]), np.array([[47, 0]]), np.array([50.0]),
                         np.array([[1, 0, 0, 0, 0, 0, 0, 1]]), np.array([[48, 48]]))
    assert obs.shape == (1, PAPER_DIM) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[0, :5], [0, 1, 0.5, 1, 0])
    np.testing.assert_array_equal(obs[0, 5:], [1, 0, 0, 0, 0, 0, 0, 1])


def test_relative_features_do_not_depend_on_absolute_position() -> None:
    bits = np.zeros((2, 8))
    a = relative_features(np.array([[3, 4], [30, 40]]), np.array([[8, 4], [35, 40]]), np.array([80.0, 80.0]), bits,
                          np.array([5.0, 5.0]))
    assert a.shape == (2, RELATIVE_DIM)
    np.testing.assert_allclose(a[0], a[1])
    np.testing.assert_allclose(a[0, 2:4], [1.0, 0.0])  # unit direction east


def test_feature_set_from_input_width() -> None:
    assert features_for_dim(PAPER_DIM) == "paper" and features_for_dim(RELATIVE_DIM) == "relative"
    with pytest.raises(ConfigError):
        features_for_dim(7)


def test_reward_is_eq6() -> None:
    r = ccq_reward(np.array([10.0, 0.0, 20.0]), np.array([10.0, 10.0, 20.0]), np.array([False, True, False]))
    np.testing.assert_allclose(r, [100 * np.exp(-1), 100, 100 * np.exp(-1)])


def test_masked_argmax_never_picks_a_masked_action() -> None:
    q = np.array([[9.0, 1.0, 5.0, 0, 0, 0, 0, 0], [1, 2, 3, 4, 5, 6, 7, 8.0], [1.0] * 8])
    mask = np.array([[0, 1, 1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0, 0], [0] * 8], dtype=bool)
    np.testing.assert_array_equal(masked_argmax(q, mask), [2, 0, -1])


def test_epsilon_greedy_explores_only_inside_the_mask() -> None:
    rng = np.random.default_rng(0)
    mask = np.zeros((2000, 8), dtype=bool)
    mask[:, [1, 4]] = True
    a = epsilon_greedy(rng.normal(size=(2000, 8)), mask, eps=1.0, rng=rng)
    assert set(np.unique(a).tolist()) == {1, 4}


def test_td_target_max_never_takes_a_masked_action() -> None:
    # The masked actions carry by far the largest target-network values: an unmasked max would use them.
    next_q = torch.tensor([[1000.0, 1.0, 2.0, -5, -5, -5, -5, 999.0], [7.0, 500.0, 3.0, 0, 0, 0, 0, 0]])
    next_mask = torch.tensor([[0, 1, 1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0, 0]], dtype=torch.bool)
    reward = torch.tensor([0.5, 0.25])
    done = torch.tensor([False, False])
    y = td_target(next_q, next_mask, reward, done, torch.zeros(2), gamma=0.9)
    torch.testing.assert_close(y, torch.tensor([0.5 + 0.9 * 2.0, 0.25 + 0.9 * 7.0]))


def test_td_target_property_random_masks() -> None:
    g = torch.Generator().manual_seed(1)
    for _ in range(50):
        q = torch.randn(64, 8, generator=g) * 10
        mask = torch.rand(64, 8, generator=g) < 0.5
        mask[:, 3] |= ~mask.any(dim=1)
        y = td_target(q, mask, torch.zeros(64), torch.zeros(64, dtype=torch.bool), torch.zeros(64), gamma=1.0 - 1e-6)
        expected = torch.tensor([q[i][mask[i]].max().item() for i in range(64)])
        torch.testing.assert_close(y, expected * (1.0 - 1e-6))
        assert torch.all(masked_max_torch(q, mask) <= torch.where(mask, q, torch.full_like(q, -1e9)).max(1).values)


def test_terminal_transitions_use_the_done_value() -> None:
    y = td_target(torch.full((2, 8), 50.0), torch.ones(2, 8, dtype=torch.bool), torch.tensor([1.0, 1.0]),
                  torch.tensor([True, True]), torch.tensor([10.0, 0.0]), gamma=0.5)
    torch.testing.assert_close(y, torch.tensor([6.0, 1.0]))


def test_learner_td_targets_ignore_masked_actions_of_its_target_net() -> None:
    learner = CCQLearner(PAPER_DIM, LearnerConfig(gamma=0.9), seed=0)
    with torch.no_grad():
        for p in learner.target.parameters():
            p.zero_()
        learner.target.out.bias[:] = torch.tensor([1e6, 0, 0, 0, 0, 0, 0, 3.0])  # action 0 masked below
    mask = torch.zeros(4, 8, dtype=torch.bool)
    mask[:, 1:] = True
    y = learner.td_targets(torch.zeros(4, PAPER_DIM), mask, torch.zeros(4), torch.zeros(4, dtype=torch.bool),
                           torch.zeros(4))
    torch.testing.assert_close(y, torch.full((4,), 0.9 * 3.0))


def test_learner_updates_and_syncs_target_every_100() -> None:
    rng = np.random.default_rng(0)
    learner = CCQLearner(PAPER_DIM, LearnerConfig(batch_size=8, learning_starts=16, buffer_size=64), seed=0)
    n = 40
    mask = rng.random((n, 8)) < 0.7
    mask[:, 0] = True
    learner.add(rng.random((n, PAPER_DIM), dtype=np.float32), rng.integers(0, 8, n), rng.random(n) * 100,
                rng.random((n, PAPER_DIM), dtype=np.float32), mask, np.zeros(n, bool), np.zeros(n, bool))
    assert learner.ready() and learner.buffer.size == 40
    before = learner.weights()["out.bias"].copy()
    learner.update(99)
    assert not np.allclose(before, learner.weights()["out.bias"])
    assert not torch.equal(learner.q.out.bias, learner.target.out.bias)
    learner.update(1)
    assert learner.updates == 100 and torch.equal(learner.q.out.bias, learner.target.out.bias)


def test_numpy_forward_matches_torch_and_weights_round_trip() -> None:
    torch.manual_seed(0)
    net = CCQNet(RELATIVE_DIM)
    w = ccq_state_dict_numpy(net)
    assert list(w) == list(TENSOR_NAMES) and all(v.dtype == np.float32 for v in w.values())
    x = np.random.default_rng(0).random((6, RELATIVE_DIM), dtype=np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(numpy_forward(w, x), ref, rtol=1e-5, atol=1e-5)
    other = load_numpy_weights(CCQNet(RELATIVE_DIM), w)
    np.testing.assert_array_equal(ccq_state_dict_numpy(other)["fc2.weight"], w["fc2.weight"])
    np.testing.assert_allclose(numpy_forward(ccq_state_dict_numpy(model_from_weights(w)), x), ref, atol=1e-5)


def test_bad_weights_are_rejected() -> None:
    w = ccq_state_dict_numpy(CCQNet(PAPER_DIM))
    with pytest.raises(ConfigError, match="lack"):
        load_numpy_weights(CCQNet(PAPER_DIM), {k: v for k, v in w.items() if k != "out.bias"})
    w["fc2.bias"] = np.zeros(3, dtype=np.float32)
    with pytest.raises(ConfigError, match="fc2.bias"):
        load_numpy_weights(CCQNet(PAPER_DIM), w)


def test_checkpoint_round_trip_is_safetensors_fp16(tmp_path) -> None:
    w = ccq_state_dict_numpy(CCQNet(PAPER_DIM))
    p = save_checkpoint(w, tmp_path / "m.safetensors", metadata={"seed": "3"})
    assert p.read_bytes()[8:9] == b"{"  # safetensors: u64 header length, then a JSON header; no pickle
    loaded, meta = load_checkpoint(p)
    assert meta["features"] == "paper" and meta["seed"] == "3"
    assert p.stat().st_size < 300_000
    for k in TENSOR_NAMES:
        np.testing.assert_allclose(loaded[k], w[k], atol=1e-3)
    with pytest.raises(ConfigError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"garbage")
    with pytest.raises(ConfigError, match="unreadable"):
        load_checkpoint(tmp_path / "bad.safetensors")
