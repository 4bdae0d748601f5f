"""The in-process joint training loop (experiments.joint_sim) on a tiny world with an untrained CCQ net."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.chunks import RECOVERY_METHODS, ModelRecoveryError, weight_rmse
from common.config import LossConfig
from common.world import generate_map, place_pois
from experiments.joint_sim import close_loop, pretrain_and_walk, simulate_joint, upload_models
from policy.ccq import CCQNet, ccq_state_dict_numpy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def weights() -> dict[str, np.ndarray]:
    # The shipped 3 x 256 shape (the online learner builds that), untrained: the loop's plumbing, not its quality.
    torch.manual_seed(0)
    return ccq_state_dict_numpy(CCQNet(13))


@pytest.fixture(scope="module")
def world():  # noqa: ANN201
    return place_pois(generate_map("rubble", 16, 3, 0.15), 4, 2, 2, 3)


def _adds_up(report: dict) -> None:
    for m in report["recovery"]["models"]:
        assert sum(m["filled"].values()) == m["lost"], m
        assert m["exact"] == (m["lost"] == 0 or m["filled"]["peer_mean"] + m["filled"]["fallback"] == 0), m
        assert math.isfinite(m["weight_rmse"])
    rec = report["recovery"]
    assert rec["lost"] == sum(m["lost"] for m in rec["models"])
    assert sum(rec["filled"].values()) == rec["lost"]


@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_simulate_joint_runs_and_adds_up(world, weights, loss: float) -> None:  # noqa: ANN001
    out = simulate_joint(world, "greedy", "ccq", loss, ("peer_mean", "fallback"), seed=1, weights=weights,
                         n_groups=1)
    assert math.isfinite(out["total_travel"]) and out["total_travel"] > 0
    assert out["total_travel"] == out["further_trained"]["walked"]["travel"]
    walked = out["further_trained"]["walked"]
    assert walked["legs"] == sum(len(s) for s in out["further_trained"]["sequences"])
    assert 0.0 <= walked["success_rate"] <= 1.0
    assert walked["travel"] >= walked["astar_travel"] - 1e-6  # nothing walks shorter than the optimum
    _adds_up(out)
    rec = out["recovery"]
    if loss == 0.0:
        assert rec["lost"] == 0 and all(m["exact"] for m in rec["models"])
        assert rec["fleet_rmse_vs_lossless"] == 0.0
    else:
        assert 0.15 < rec["loss_rate"] < 0.45  # 30 % Bernoulli over ~270 chunks
        assert rec["filled"]["peer_mean"] > 0  # one group of two robots: each is the other's peer
        assert out["walk"]["known_obstacles"] <= out["walk"]["true_obstacles"]


def test_shared_fieldwork_same_drops_and_chain_recovers_exactly(world, weights) -> None:  # noqa: ANN001
    field = pretrain_and_walk(world, "greedy", "ccq", seed=2, weights=weights, n_groups=1)
    # Retransmission with enough attempts fills everything at 30 %: the model arrives exactly.
    chain = close_loop(field, 0.3, RECOVERY_METHODS, attempts=8, fec=(4, 6), evaluate_pretrained=False)
    _adds_up(chain)
    assert chain["recovery"]["filled"]["retransmit"] > 0
    assert all(m["exact"] for m in chain["recovery"]["models"])
    assert chain["recovery"]["fleet_rmse_vs_lossless"] == 0.0
    # The same seed draws the same drops, whatever the order; GE bursts via a LossConfig work as well.
    a = close_loop(field, 0.3, ("fallback",), evaluate_pretrained=False)
    b = close_loop(field, 0.3, ("peer_mean", "fallback"), evaluate_pretrained=False)
    assert [m["lost"] for m in a["recovery"]["models"]] == [m["lost"] for m in b["recovery"]["models"]]
    ge = LossConfig(model="gilbert_elliott", p_good_to_bad=0.1, p_bad_to_good=0.3)
    _adds_up(close_loop(field, ge, ("peer_mean", "fallback"), evaluate_pretrained=False))


def test_peer_mean_uses_received_ranges_and_never_guesses(weights) -> None:  # noqa: ANN001
    rng = np.random.default_rng(0)
    models = [{k: (v + rng.normal(0, 0.01, v.shape)).astype(np.float32) for k, v in weights.items()}
              for _ in range(3)]
    groups = [0, 0, 1]
    rebuilt, reports = upload_models(models, groups, 0.3, ("peer_mean", "fallback"), seed=5, base=weights)
    # Robot 2 is alone in its group: every lost range is the AP's copy, counted as such.
    assert reports[2]["filled"]["peer_mean"] == 0 and reports[2]["peer_gaps"] == reports[2]["lost"] > 0
    # Robots 0 and 1 fill from each other, except ranges both lost.
    for r in (0, 1):
        assert reports[r]["filled"]["peer_mean"] + reports[r]["filled"]["fallback"] == reports[r]["lost"]
        assert reports[r]["filled"]["fallback"] == reports[r]["peer_gaps"]
        assert reports[r]["filled"]["peer_mean"] > 0
        assert weight_rmse(rebuilt[r], models[r]) < 0.01
    with pytest.raises(ModelRecoveryError):
        upload_models(models, groups, 0.3, ("peer_mean",), seed=5, base=weights)  # robot 2 has no peer
    with pytest.raises(ValueError):
        upload_models(models, groups, 0.3, ("peer_mean", "retransmit"), seed=5, base=weights)


def test_run_fig4c_writes_csv_json_png_and_resumes(tmp_path, weights) -> None:  # noqa: ANN001
    import csv
    import json

    from experiments.models import FIG4C_CONDITIONS, Fig4cBudget, run_fig4c

    budget = Fig4cBudget(pretrain_seconds=10.0, further_steps=500, further_seconds=10.0, k_nearest=3,
                         pretrain_steps=1500)
    path = run_fig4c(tmp_path, quick=True, seeds=[1], victim_counts=(6,), weights=weights, budget=budget,
                     map_size=20)
    rows = list(csv.DictReader(open(path)))
    assert [r["condition"] for r in rows] == [c[0] for c in FIG4C_CONDITIONS]
    assert all(math.isfinite(float(r["total_travel"])) for r in rows)
    lossless = rows[0]
    assert int(lossless["lost"]) == 0 and float(lossless["fleet_rmse_vs_lossless"]) == 0.0
    for r in rows[1:]:
        filled = sum(int(r[f"filled_{m}"]) for m in RECOVERY_METHODS)
        assert int(r["lost"]) > 0 and filled == int(r["lost"])
    summary = json.loads((tmp_path / "fig4c.json").read_text())
    assert set(summary["gap_to_lossless"]) == {"loss20_peer_mean", "loss20_chain"}
    assert (tmp_path / "fig4c.png").stat().st_size > 0
    # resume: (6, 1) is done already, so only seed 2 runs and both are in the CSV
    run_fig4c(tmp_path, quick=True, seeds=[1, 2], victim_counts=(6,), weights=weights, budget=budget, map_size=20,
              resume=True)
    rows = list(csv.DictReader(open(path)))
    assert sorted({r["seed"] for r in rows}) == ["1", "2"] and len(rows) == 2 * len(FIG4C_CONDITIONS)


def test_execute_evaluation_walks_the_plan_with_fresh_robots(world, weights) -> None:  # noqa: ANN001
    field = pretrain_and_walk(world, "greedy", "ccq", seed=3, weights=weights, n_groups=1, max_moves=200)
    assert field.walk["moves"] <= 2 * 200  # two robots, each capped at 200 moves
    out = close_loop(field, 0.0, ("fallback",), evaluate="execute", evaluate_pretrained=False)
    walked = out["further_trained"]["walked"]
    assert math.isfinite(walked["travel"]) and walked["victims_assigned"] >= walked["victims_rescued"]
    with pytest.raises(ValueError):
        close_loop(field, 0.0, ("fallback",), evaluate="teleport")
