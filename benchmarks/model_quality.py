"""Path quality of CCQ models after the wire: int8 against fp32, and peer-mean recovery at 20 % chunk loss.

    python benchmarks/model_quality.py [--tasks 300] [--loss 0.2] [--draws 10] [--variants ccq ccq-memory]
                                       [--group 3] [--seed 1] [--out FILE.json]

A. int8 vs fp32 (issue 5: "path quality within 1 % of fp32"): each robot's model as it is sent (the shipped
   checkpoint fine-tuned online by one robot, `experiments.models.fine_tuned_copies`, fp32) and the same
   model int8-encoded in 1 KiB chunks and decoded as the AP does. Both are rolled out greedily
   (`policy.ccq_pathfinder.rollout_path`) on the same held-out start/goal pairs (generated maps no training or
   fine-tuning used; 24 x 24 with goals <= 24 away and 48 x 48 with goals <= 40 away): success rate, mean
   CCQ/A* path ratio over reached tasks, the same ratio over the tasks both reached (paired), and the share of
   tasks whose walked path is identical. fp16 (about 100 x closer to fp32 than int8) is measured the same way:
   how far its paths move shows how sensitive the greedy policy is to any change of its weights.
B. 20 % Bernoulli chunk loss (issue 5: "peer-mean-recovered success within 2 points of the lossless one"): a
   group of `--group` fine-tuned copies, robot 0's copy sent, its lost chunks filled with the mean of the same
   range over the others (`common.chunks.recover` order ["peer_mean"]); `--draws` independent loss draws.
   For context the same draws with the AP's copy (fallback) and with zeros.

Prints one JSON object (and writes it to --out). Single-threaded: the machine may be shared.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common.chunks import decode_blob, encode_model, flatten_tensors, unflatten, weight_rmse  # noqa: E402
from common.netem import BernoulliLoss  # noqa: E402
from experiments.models import Task, fine_tuned_copies, make_tasks, simulate_transfer  # noqa: E402
from policy.ccq import load_checkpoint  # noqa: E402
from policy.ccq_pathfinder import DEFAULT_CHECKPOINTS, rollout_path  # noqa: E402


def roundtrip(weights: Mapping[str, np.ndarray], codec: str = "int8") -> dict[str, np.ndarray]:
    """What the AP decodes from a lossless upload in 1 KiB chunks."""
    manifest, chunks = encode_model(weights, codec, 1024, 0, 1, source_time=0.0)
    return unflatten(manifest, decode_blob(manifest, b"".join(c.payload for c in chunks if not c.is_parity)))


def rollouts(weights: Mapping[str, np.ndarray], tasks: Sequence[Task]) -> list[tuple[list[tuple[int, int]], float,
                                                                                     bool]]:
    out = []
    for t in tasks:
        h, w = t.grid.shape
        out.append(rollout_path(weights, t.grid, t.start, t.goal, 100.0, 4 * (w + h)))
    return out


def quality(runs: Sequence[tuple[list[tuple[int, int]], float, bool]], tasks: Sequence[Task]) -> dict[str, float]:
    ratios = [length / t.optimal for (_, length, ok), t in zip(runs, tasks, strict=True) if ok]
    return {"success_rate": round(sum(ok for _, _, ok in runs) / len(tasks), 4),
            "path_ratio": round(float(np.mean(ratios)), 4) if ratios else float("nan")}


def compare(a: Sequence[tuple[list[tuple[int, int]], float, bool]], b: Sequence[tuple[list[tuple[int, int]], float,
                                                                                     bool]],
            tasks: Sequence[Task]) -> dict[str, float]:
    """b against a on the same tasks: paired ratio over tasks both reached, identical paths."""
    both = [(la / t.optimal, lb / t.optimal) for (_, la, oa), (_, lb, ob), t in zip(a, b, tasks, strict=True)
            if oa and ob]
    same = sum(pa == pb for (pa, _, _), (pb, _, _) in zip(a, b, strict=True))
    ra = float(np.mean([x for x, _ in both])) if both else float("nan")
    rb = float(np.mean([y for _, y in both])) if both else float("nan")
    return {"both_reached": len(both), "paired_ratio_a": round(ra, 4), "paired_ratio_b": round(rb, 4),
            "paired_ratio_rel_diff": round(rb / ra - 1.0, 5) if both else float("nan"),
            "identical_paths": round(same / len(tasks), 4)}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=300, help="held-out tasks per map size")
    ap.add_argument("--loss", type=float, default=0.2)
    ap.add_argument("--draws", type=int, default=10, help="independent loss draws in part B")
    ap.add_argument("--group", type=int, default=3, help="robots in the group (sender + peers)")
    ap.add_argument("--variants", nargs="+", default=["ccq", "ccq-memory"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    task_sets = {"24x24": make_tasks(args.tasks, 900 + args.seed, 24, 24.0),
                 "48x48": make_tasks(args.tasks, 950 + args.seed, 48, 40.0)}
    result: dict[str, Any] = {"tasks_per_size": args.tasks, "loss": args.loss, "draws": args.draws,
                              "group": args.group, "seed": args.seed, "variants": {}}
    for variant in args.variants:
        path = DEFAULT_CHECKPOINTS[variant]
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]  # checkpoints get retrained: say which one
        base, _ = load_checkpoint(path)
        group = fine_tuned_copies(base, args.group, args.seed)
        sent = group[0]
        lossless = roundtrip(sent)
        half = roundtrip(sent, "fp16")
        names = list(sent)
        peers = [flatten_tensors({n: g[n] for n in names}) for g in group[1:]]
        flat_base = flatten_tensors({n: base[n] for n in names})
        v: dict[str, Any] = {"checkpoint_sha256_16": digest, "int8_rmse_vs_fp32": weight_rmse(lossless, sent),
                             "fp16_rmse_vs_fp32": weight_rmse(half, sent),
                             "peer_rmse_vs_sent": float(np.mean([weight_rmse(g, sent) for g in group[1:]]))}
        for size, tasks in task_sets.items():
            fp32 = rollouts(sent, tasks)
            int8 = rollouts(lossless, tasks)
            fp16 = rollouts(half, tasks)
            # fp16 is 100x closer to fp32 than int8: how far its paths move is the policy's own sensitivity.
            row: dict[str, Any] = {"fp32": quality(fp32, tasks), "int8": quality(int8, tasks),
                                   "fp16": quality(fp16, tasks), "int8_vs_fp32": compare(fp32, int8, tasks),
                                   "fp16_vs_fp32": compare(fp32, fp16, tasks)}
            draws: dict[str, list[dict[str, float]]] = {"peer_mean": [], "fallback": [], "zero": []}
            for d in range(args.draws):
                for method, fallback in (("peer_mean", None), ("fallback", flat_base),
                                         ("zero", np.zeros_like(flat_base))):
                    loss = BernoulliLoss(args.loss, random.Random(f"model-quality/{args.seed}/{d}"))
                    res = simulate_transfer(sent, loss, [method if method == "peer_mean" else "fallback"],
                                            peers=peers, fallback=fallback)
                    q = quality(rollouts(res.tensors, tasks), tasks)
                    q["lost"] = res.lost
                    q["rmse_vs_lossless"] = weight_rmse(res.tensors, lossless)
                    draws[method].append(q)
            if not args.draws:
                v[size] = row
                continue
            row["loss_draws"] = {
                m: {"success_rate_mean": round(float(np.mean([q["success_rate"] for q in qs])), 4),
                    "success_rate_min": round(float(np.min([q["success_rate"] for q in qs])), 4),
                    "path_ratio_mean": round(float(np.nanmean([q["path_ratio"] for q in qs])), 4),
                    "lost_chunks_mean": round(float(np.mean([q["lost"] for q in qs])), 1),
                    "rmse_vs_lossless_mean": float(np.mean([q["rmse_vs_lossless"] for q in qs]))}
                for m, qs in draws.items()}
            row["peer_mean_success_gap_points"] = round(
                100 * (row["loss_draws"]["peer_mean"]["success_rate_mean"] - row["int8"]["success_rate"]), 2)
            v[size] = row
        result["variants"][variant] = v
    result["seconds"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
