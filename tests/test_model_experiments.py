"""The model-transfer experiments on small models: CSV + PNG written, numbers consistent."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from experiments.models import model_wire_bytes, run_bytes, run_recovery, summarise_recovery


def _small_ccq_mlp(hidden: int = 32) -> dict[str, np.ndarray]:
    """A small torch MLP with the CCQ layer names (13 paper features -> 8 actions)."""
    torch.manual_seed(0)
    net = nn.ModuleDict({"fc1": nn.Linear(13, hidden), "fc2": nn.Linear(hidden, hidden),
                         "fc3": nn.Linear(hidden, hidden), "out": nn.Linear(hidden, 8)})
    return {k: v.detach().numpy().astype(np.float32) for k, v in net.state_dict().items()}


def _read(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_recovery_experiment_on_a_small_mlp(tmp_path: Path) -> None:
    path = run_recovery(tmp_path, quick=True, seeds=[1], weights=_small_ccq_mlp(), n_tasks=3)
    assert path == tmp_path / "recovery.csv" and (tmp_path / "recovery.png").stat().st_size > 0
    rows = _read(path)
    assert len(rows) == 4 * 6  # 3 Bernoulli rates + 1 Gilbert-Elliott setting, 6 methods
    for r in rows:
        lost, by_method, by_fallback = int(r["lost"]), int(r["filled_by_method"]), int(r["filled_by_fallback"])
        assert by_method + by_fallback == lost or r["method"] == "chain", r
        if lost == 0:
            assert r["exact"] == "True" and float(r["rmse_vs_lossless"]) == 0.0
        assert 0.0 <= float(r["success_rate"]) <= 1.0
    table = {(t["loss_param"], t["method"]): t for t in summarise_recovery(rows)}
    # zeroing lost weights is the worst; retransmission at 20 % with 3 attempts nearly always gets them all
    assert table[("0.2", "zero")]["weight_rmse"] > table[("0.2", "peer_mean")]["weight_rmse"]
    assert table[("0.2", "retransmit")]["weight_rmse"] <= table[("0.2", "fallback")]["weight_rmse"]


def test_bytes_experiment(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    ccq = {"fc1.weight": rng.normal(size=(256, 13)), "fc1.bias": rng.normal(size=256),
           "fc2.weight": rng.normal(size=(256, 256)), "fc2.bias": rng.normal(size=256),
           "fc3.weight": rng.normal(size=(256, 256)), "fc3.bias": rng.normal(size=256),
           "out.weight": rng.normal(size=(8, 256)), "out.bias": rng.normal(size=8)}
    ccq = {k: v.astype(np.float32) for k, v in ccq.items()}
    run = tmp_path / "run"
    run.mkdir()
    (run / "report.json").write_text(json.dumps({"bytes": {
        "by_link": {"wireless": {"messages": 10, "offered": 100, "dropped": 5, "delivered": 95, "retransmitted": 2}},
        "by_type": {"model_chunk": {"messages": 9, "bytes": 9000}, "status": {"messages": 1, "bytes": 40}}}}))
    path = run_bytes(tmp_path, quick=True, weights=ccq, report=run)
    assert (tmp_path / "bytes.png").stat().st_size > 0
    rows = _read(path)
    int8 = next(r for r in rows
                if r["section"] == "codec_chunk" and r["codec"] == "int8" and r["chunk_bytes"] == "1024")
    assert int(int8["wire_bytes"]) <= 150_000 and int(int8["blob_bytes"]) == 137_224
    fp32 = model_wire_bytes(ccq, "fp32", 1024)
    assert 3.9 < fp32["wire_bytes"] / int(int8["wire_bytes"]) < 4.1
    fec = next(r for r in rows if r["section"] == "fec" and r["fec_k"] == "8")
    assert int(fec["parity_chunks"]) == 2 * -(-int(fec["data_chunks"]) // 8)
    assert {r["section"] for r in rows} >= {"codec_chunk", "fec", "run_link", "run_type"}
