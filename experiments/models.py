"""Model-transfer experiments: `bjot experiment recovery` and `bjot experiment bytes` (CSV + PNG each).

recovery: a robot's CCQ model crosses a lossy link (Bernoulli 0..50 % and Gilbert-Elliott bursts) as
chunks; each recovery method rebuilds it on its own (retransmit, fec and the configured chain fill what
they cannot with the fallback, and say how much), and the result is compared with what the robot sent:
weight RMSE, and the rebuilt policy's success rate and path length ratio to A* on held-out tasks.
The chunk logic is the real one (common.chunks: encode, assemble, recover); the link is the emulator's
loss model (common.netem) drawn per chunk, retransmitted replies included, so no Zenoh is needed.

The model group: a base model (the shipped CCQ checkpoint, or any weights given) is fine-tuned into
one copy per robot of a group, as robots do online; robot 0's copy is the one sent, the others are
its peers (peer_mean), and the base is the copy the AP holds (fallback).

bytes: what a model costs on the wire per codec and chunk size (chunk headers, manifest, Zenoh's
framing), what FEC parity adds, and, given a run's report.json, the bytes per link and message type.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import math
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import wire
from common.chunks import (
    RECOVERY_METHODS,
    ModelRecoveryError,
    decode_blob,
    encode_model,
    flatten_tensors,
    recover,
    unflatten,
    weight_rmse,
)
from common.errors import ConfigError
from common.netem import BernoulliLoss, GilbertElliottLoss, LossModel
from common.pathfinding import astar
from common.world import generate_map, largest_free_component, octile
from experiments.alloc import confidence_interval, make_world
from experiments.joint_sim import close_loop, load_base_weights, pretrain_and_walk
from experiments.output import plt, save_figure, write_csv, write_json
from experiments.upload import LossyUpload
from policy.ccq import HIDDEN, CCQNet, ccq_state_dict_numpy, check_weights, load_checkpoint
from policy.ccq_pathfinder import DEFAULT_CHECKPOINTS, CCQPathfinder, rollout_path, simulate

log = logging.getLogger("bjot.model_experiments")

Weights = dict[str, np.ndarray]
#: rollout(weights, grid, start, goal, battery, max_steps) -> (walked cells, length, reached)
Rollout = Callable[[Mapping[str, np.ndarray], np.ndarray, tuple[int, int], tuple[int, int], float, int],
                   tuple[list[tuple[int, int]], float, bool]]

#: Zenoh's framing per put on loopback TCP (docs/contract.md §11): not in the application's byte count.
ZENOH_FRAMING_BYTES = 17
METHODS = ("zero", "retransmit", "fec", "peer_mean", "fallback", "chain")
BERNOULLI = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
#: (p_good_to_bad, p_bad_to_good), loss 0 in good and 1 in bad: mean loss 17 % / 33 %, mean burst 4 / 5 chunks.
GILBERT_ELLIOTT = ((0.05, 0.25), (0.1, 0.2))


# --------------------------------------------------------------------------- one transfer, simulated


@dataclass
class TransferResult:
    tensors: Weights
    lost: int
    filled: dict[str, int]
    exact: bool


def simulate_transfer(tensors: Mapping[str, np.ndarray], loss: LossModel, order: Sequence[str], *,
                      codec: str = "int8", chunk_bytes: int = 1024, fec: tuple[int, int] = (0, 0),
                      peers: Sequence[np.ndarray] | None = None, fallback: np.ndarray | None = None,
                      attempts: int = 3) -> TransferResult:
    """Send a model's chunks over `loss` (data, then parity) and rebuild it with `recover` in `order`.

    Retransmission asks up to `attempts` times for what is still missing; each reply is drawn from the
    same loss process. The manifest is taken as received (a lost one is fetched by query)."""
    upload = LossyUpload.send(*encode_model(tensors, codec, chunk_bytes, 0, 1, *fec, source_time=0.0), loss)
    rebuilt, report = recover(upload.assembler, order, peers=peers, fallback=fallback,
                              repair=upload.repairer(attempts))
    return TransferResult(rebuilt, report.lost, dict(report.filled), report.hash_verified)


def _loss_model(kind: str, param: tuple[float, ...], seed: int, stream: str) -> LossModel:
    rng = random.Random(f"bjot-recovery/{seed}/{kind}/{param}/{stream}")
    if kind == "bernoulli":
        return BernoulliLoss(param[0], rng)
    return GilbertElliottLoss(param[0], param[1], 0.0, 1.0, rng)


# --------------------------------------------------------------------------- the model group


def perturbed_copies(weights: Mapping[str, np.ndarray], n: int, seed: int, rel: float = 0.05) -> list[Weights]:
    """n copies of `weights`, each weight moved by N(0, rel * the tensor's std): for models without a learner."""
    rng = np.random.default_rng([seed, 0x9EE2])
    out = []
    for _ in range(n):
        copy = {}
        for name, value in weights.items():
            arr = np.asarray(value, dtype=np.float32)
            copy[name] = (arr + rng.normal(0.0, rel * float(arr.std() or 1.0), arr.shape)).astype(np.float32)
        out.append(copy)
    return out


def fine_tuned_copies(weights: Mapping[str, np.ndarray], n: int, seed: int, moves: int = 1000,
                      map_size: int = 24, *, corner_cutting: bool = False) -> list[Weights]:
    """n copies of a CCQ model, each fine-tuned online (policy.ccq_pathfinder) on its own random maps, under the
    move rule `corner_cutting`."""
    out = []
    for r in range(n):
        rng = np.random.default_rng([seed, r, 0xF17E])
        pf = CCQPathfinder(map_size, map_size, weights, fine_tune=True, seed=seed * 131 + r,
                           corner_cutting=corner_cutting)
        walked = 0
        while walked < moves:
            grid = generate_map(("rubble", "city", "random")[walked % 3], map_size, int(rng.integers(1 << 30)), 0.2)
            start, goal = _sample_pair(grid, rng, 24.0, corner_cutting=corner_cutting)
            walked += max(1, simulate(pf, grid, start, goal).steps)
        out.append(pf.model_weights())
    return out


# --------------------------------------------------------------------------- path quality


@dataclass
class Task:
    grid: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    optimal: float


def _sample_pair(grid: np.ndarray, rng: np.random.Generator, max_dist: float, *, corner_cutting: bool = False
                 ) -> tuple[tuple[int, int], tuple[int, int]]:
    ys, xs = np.nonzero(largest_free_component(grid, corner_cutting=corner_cutting))
    cells = np.stack([xs, ys], axis=1)
    for _ in range(64):
        a, b = cells[rng.integers(len(cells))], cells[rng.integers(len(cells))]
        if 3.0 <= octile(a, b) <= max_dist:
            break
    return (int(a[0]), int(a[1])), (int(b[0]), int(b[1]))


def make_tasks(n: int, seed: int, map_size: int = 24, max_dist: float = 24.0, *, corner_cutting: bool = False
               ) -> list[Task]:
    """Held-out start/goal pairs on generated maps (seeds no fine-tuning uses), with their A* lengths (under the
    move rule `corner_cutting`)."""
    rng = np.random.default_rng([seed, 0x7A5C])
    tasks = []
    for i in range(n):
        grid = generate_map(("rubble", "city", "random")[i % 3], map_size, 7_000_000 + seed * 1000 + i // 3, 0.2)
        start, goal = _sample_pair(grid, rng, max_dist, corner_cutting=corner_cutting)
        tasks.append(Task(grid, start, goal, astar(grid, start, goal, corner_cutting=corner_cutting).length))
    return tasks


def path_quality(weights: Mapping[str, np.ndarray], tasks: Sequence[Task], rollout: Rollout) -> tuple[float, float]:
    """(success rate, mean path length / A* length over the tasks reached) of a greedy rollout."""
    reached, ratios = 0, []
    for t in tasks:
        h, w = t.grid.shape
        _, length, ok = rollout(weights, t.grid, t.start, t.goal, 100.0, 4 * (w + h))
        if ok:
            reached += 1
            ratios.append(length / max(t.optimal, 1e-9))
    return reached / len(tasks), (float(np.mean(ratios)) if ratios else math.nan)


def _default_rollout(corner_cutting: bool = False) -> Rollout:
    return partial(rollout_path, corner_cutting=corner_cutting)  # type: ignore[return-value]


def _default_weights(seed: int) -> tuple[Weights, bool]:
    """The shipped CCQ checkpoint (trained: True), else a seeded untrained CCQ net (path metrics skipped)."""
    path = DEFAULT_CHECKPOINTS["ccq"]
    if path.exists():
        return load_checkpoint(path)[0], True
    log.warning("no CCQ checkpoint at %s: weight errors only, on an untrained net (no path metrics)", path)
    torch.manual_seed(seed)
    return ccq_state_dict_numpy(CCQNet(13)), False


# --------------------------------------------------------------------------- recovery experiment


@dataclass
class RecoveryRow:
    loss_model: str
    loss_param: str
    loss_rate: float
    method: str
    seed: int
    chunks: int
    lost: int
    filled_by_method: int
    filled_by_fallback: int
    exact: bool
    weight_rmse: float
    rmse_vs_lossless: float  # the recovery's own error: the int8 rounding every upload has is left out
    success_rate: float
    path_ratio: float
    lossless_success_rate: float
    lossless_path_ratio: float


def _order(method: str) -> list[str]:
    if method == "chain":
        return list(RECOVERY_METHODS)
    if method in ("retransmit", "fec"):
        return [method, "fallback"]  # what the method alone cannot fill is reported, then filled by fallback
    return ["fallback"] if method == "zero" else [method]


def run_recovery(out_dir: str | Path, quick: bool = False, seeds: int | Sequence[int] | None = None, *,
                 weights: Mapping[str, np.ndarray] | None = None, rollout: Rollout | None = None,
                 make_peers: Callable[[Mapping[str, np.ndarray], int, int], list[Weights]] | None = None,
                 group_size: int = 3, codec: str = "int8", chunk_bytes: int = 1024, fec: tuple[int, int] = (8, 10),
                 attempts: int = 3, n_tasks: int | None = None, maps: Sequence[str] | None = None,
                 corner_cutting: bool = False) -> Path:
    """Weight RMSE, success rate and path ratio of a model rebuilt by each method, per loss setting.

    `weights` (default: the shipped CCQ checkpoint) with `rollout` (default policy.ccq_pathfinder.rollout_path)
    and `make_peers(weights, n, seed)` (default: fine-tuned copies for CCQ weights) make it work for any
    model. `corner_cutting` is the move rule of the tasks, the default rollout and the fine-tuning (a given
    `rollout` must obey it). Writes DIR/recovery.csv and DIR/recovery.png; returns the CSV path."""
    del maps  # the CLI may pass --map; tasks use generated held-out maps
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seed_list = _seed_list(seeds, 1 if quick else 3)
    trained = True
    if weights is None:
        weights, trained = _default_weights(seed_list[0])
    if rollout is None and trained and _is_ccq(weights):
        rollout = _default_rollout(corner_cutting)
    base = {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}
    if make_peers is None:
        make_peers = partial(_ccq_or_perturbed, corner_cutting=corner_cutting)
    bernoulli = (0.0, 0.2, 0.5) if quick else BERNOULLI
    ge = GILBERT_ELLIOTT[:1] if quick else GILBERT_ELLIOTT
    settings = [("bernoulli", (p,)) for p in bernoulli] + [("gilbert_elliott", g) for g in ge]
    tasks = make_tasks(n_tasks or (20 if quick else 100), seed_list[0], corner_cutting=corner_cutting) \
        if rollout is not None else []
    cache: dict[bytes, tuple[float, float]] = {}

    def quality(w: Mapping[str, np.ndarray]) -> tuple[float, float]:
        if rollout is None:
            return math.nan, math.nan
        key = hashlib.blake2b(flatten_tensors(w).astype(np.float32).tobytes(), digest_size=16).digest()
        if key not in cache:
            cache[key] = path_quality(w, tasks, rollout)
        return cache[key]

    rows: list[RecoveryRow] = []
    for seed in seed_list:
        group = make_peers(base, group_size, seed)
        sent = group[0]
        names = list(sent)
        peers = [flatten_tensors({n: g[n] for n in names}) for g in group[1:]]
        flat_base = flatten_tensors({n: base[n] for n in names})
        manifest, chunks = encode_model(sent, codec, chunk_bytes, 0, 1, source_time=0.0)
        lossless = unflatten(manifest, decode_blob(manifest, b"".join(c.payload for c in chunks)))
        ref_success, ref_ratio = quality(lossless)
        for kind, param in settings:
            for method in METHODS:
                loss = _loss_model(kind, param, seed, "link")  # same draws for every method of a setting
                with_fec = fec if method in ("fec", "chain") else (0, 0)
                fallback = np.zeros_like(flat_base) if method == "zero" else flat_base
                try:
                    res = simulate_transfer(sent, loss, _order(method), codec=codec, chunk_bytes=chunk_bytes,
                                            fec=with_fec, peers=peers, fallback=fallback, attempts=attempts)
                except ModelRecoveryError as e:  # cannot happen with a fallback; say so if it does
                    raise RuntimeError(f"recovery {method} at {kind} {param} failed: {e}") from e
                success, ratio = quality(res.tensors)
                own = "fallback" if method == "zero" else method
                by_method = sum(res.filled.values()) - res.filled["fallback"] if method == "chain" \
                    else res.filled.get(own, 0)
                rows.append(RecoveryRow(
                    loss_model=kind, loss_param="/".join(f"{v:g}" for v in param),
                    loss_rate=round(res.lost / manifest.chunk_count, 4), method=method, seed=seed,
                    chunks=manifest.chunk_count, lost=res.lost, filled_by_method=by_method,
                    filled_by_fallback=res.filled["fallback"] if method not in ("zero", "fallback") else 0,
                    exact=res.exact, weight_rmse=weight_rmse(res.tensors, sent),
                    rmse_vs_lossless=weight_rmse(res.tensors, lossless), success_rate=success,
                    path_ratio=ratio, lossless_success_rate=ref_success, lossless_path_ratio=ref_ratio))
        log.info("recovery: seed %d done (%d rows)", seed, len(rows))
    path = out / "recovery.csv"
    write_csv(path, [asdict(r) for r in rows])
    _plot_recovery(rows, out / "recovery.png", trained and rollout is not None)
    return path


def _is_ccq(weights: Mapping[str, np.ndarray], shipped_shape: bool = False) -> bool:
    """Whether `weights` are a CCQ net (of the shipped 3 x 256 shape, which the learner builds)."""
    try:
        check_weights(weights)
    except ConfigError:
        return False
    return not shipped_shape or np.asarray(weights["fc1.weight"]).shape[0] == HIDDEN


def _ccq_or_perturbed(weights: Mapping[str, np.ndarray], n: int, seed: int, *, corner_cutting: bool = False
                      ) -> list[Weights]:
    # Without a learner for this net (not a CCQ net of the shipped shape), copies are perturbed instead.
    if _is_ccq(weights, shipped_shape=True):
        return fine_tuned_copies(weights, n, seed, corner_cutting=corner_cutting)
    return perturbed_copies(weights, n, seed)


def _seed_list(seeds: int | Sequence[int] | None, default: int) -> list[int]:
    if seeds is None:
        return list(range(1, default + 1))
    if isinstance(seeds, int):
        return list(range(1, seeds + 1))
    return [int(s) for s in seeds]


def summarise_recovery(rows: Sequence[RecoveryRow] | Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean over seeds per (loss setting, method): the table the closing notes quote."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        d = asdict(r) if isinstance(r, RecoveryRow) else dict(r)
        groups.setdefault((d["loss_model"], d["loss_param"], d["method"]), []).append(d)
    out = []
    for (kind, param, method), rs in groups.items():
        def mean(k: str, rs: list[dict[str, Any]] = rs) -> float:
            vals = [float(x[k]) for x in rs if x[k] not in ("", None) and not math.isnan(float(x[k]))]
            return round(float(np.mean(vals)), 5) if vals else math.nan
        out.append({"loss_model": kind, "loss_param": param, "method": method, "loss_rate": mean("loss_rate"),
                    "weight_rmse": mean("weight_rmse"), "success_rate": mean("success_rate"),
                    "path_ratio": mean("path_ratio"), "lossless_success_rate": mean("lossless_success_rate"),
                    "exact": all(str(x["exact"]) in ("True", "1") for x in rs)})
    return out


def _plot_recovery(rows: list[RecoveryRow], path: Path, with_paths: bool) -> None:
    table = summarise_recovery(rows)
    panels = [("weight_rmse", "weight RMSE vs the sent model")]
    if with_paths:
        panels += [("success_rate", "success rate"), ("path_ratio", "path length / A*")]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.0), squeeze=False)
    colors = dict(zip(METHODS, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False))
    for ax, (key, title) in zip(axes[0], panels, strict=True):
        for method in METHODS:
            b = sorted((r["loss_rate"], r[key]) for r in table if r["method"] == method
                       and r["loss_model"] == "bernoulli")
            g = [(r["loss_rate"], r[key]) for r in table if r["method"] == method
                 and r["loss_model"] == "gilbert_elliott"]
            if b:
                ax.plot(*zip(*b, strict=True), marker="o", color=colors[method], label=method)
            if g:
                ax.scatter(*zip(*g, strict=True), marker="s", facecolors="none", edgecolors=colors[method])
        if key == "success_rate":
            ref = [r["lossless_success_rate"] for r in table]
            if ref:
                ax.axhline(float(np.nanmean(ref)), color="grey", ls="--", lw=1, label="lossless")
        if key == "weight_rmse":
            ax.set_yscale("symlog", linthresh=1e-4)
        ax.set_xlabel("chunks lost (fraction; ○ Bernoulli, □ Gilbert-Elliott)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    save_figure(fig, path, dpi=120, tight=True)


# --------------------------------------------------------------------------- bytes experiment

CHUNK_SIZES = (256, 512, 1024, 2048, 4096, 16384, 60000)
FEC_SETTINGS = ((8, 10), (4, 6), (4, 5), (16, 20))


def model_wire_bytes(tensors: Mapping[str, np.ndarray], codec: str, chunk_bytes: int,
                     fec: tuple[int, int] = (0, 0)) -> dict[str, Any]:
    """Bytes of one model upload: blob, manifest, chunk messages (data, parity), Zenoh framing estimate."""
    manifest, chunks = encode_model(tensors, codec, chunk_bytes, 0, 1, *fec, source_time=0.0)
    data = [len(wire.encode(c)) for c in chunks if not c.is_parity]
    parity = [len(wire.encode(c)) for c in chunks if c.is_parity]
    manifest_bytes = len(wire.encode(manifest))
    messages = 1 + len(chunks)
    total = manifest_bytes + sum(data) + sum(parity)
    return {
        "codec": codec, "chunk_bytes": chunk_bytes, "fec_k": fec[0], "fec_m": fec[1],
        "blob_bytes": manifest.total_bytes, "manifest_bytes": manifest_bytes, "data_chunks": len(data),
        "parity_chunks": len(parity), "chunk_message_bytes": sum(data), "parity_message_bytes": sum(parity),
        "messages": messages, "app_bytes": total, "zenoh_framing_bytes": messages * ZENOH_FRAMING_BYTES,
        "wire_bytes": total + messages * ZENOH_FRAMING_BYTES,
        "overhead_pct": round(100.0 * (total + messages * ZENOH_FRAMING_BYTES - manifest.total_bytes)
                              / manifest.total_bytes, 3),
    }


def report_bytes_rows(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Rows per link and per message type from a run's report.json `bytes` section."""
    rows = []
    b = report.get("bytes", {})
    for link, c in sorted(b.get("by_link", {}).items()):
        rows.append({"section": "run_link", "link": link, **{k: v for k, v in c.items()
                                                               if isinstance(v, int | float)}})
    for msg_type, c in sorted(b.get("by_type", {}).items()):
        rows.append({"section": "run_type", "msg_type": msg_type, **{k: v for k, v in c.items()
                                                                       if isinstance(v, int | float)}})
    return rows


def run_bytes(out_dir: str | Path, quick: bool = False, seeds: int | Sequence[int] | None = None, *,
              weights: Mapping[str, np.ndarray] | None = None, report: str | Path | None = None,
              maps: Sequence[str] | None = None) -> Path:
    """Model bytes on the wire per codec and chunk size, manifest and FEC overhead, and (given `report`, a
    run folder or its report.json) bytes per link and message type. Writes DIR/bytes.csv and DIR/bytes.png."""
    del maps, seeds  # byte counts do not depend on the seed: sizes are fixed by the layout
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tensors = dict(weights) if weights is not None else _default_weights(1)[0]
    sizes = (256, 1024, 4096, 60000) if quick else CHUNK_SIZES
    rows: list[dict[str, Any]] = []
    for codec in ("fp32", "fp16", "int8"):
        for size in sizes:
            rows.append({"section": "codec_chunk", **model_wire_bytes(tensors, codec, size)})
    for k, m in FEC_SETTINGS[:2] if quick else FEC_SETTINGS:
        rows.append({"section": "fec", **model_wire_bytes(tensors, "int8", 1024, (k, m))})
    run_rows: list[dict[str, Any]] = []
    if report is not None:
        p = Path(report)
        p = p / "report.json" if p.is_dir() else p
        run_rows = report_bytes_rows(json.loads(p.read_text()))
        rows += run_rows
    path = out / "bytes.csv"
    write_csv(path, rows)
    _plot_bytes(rows, run_rows, out / "bytes.png")
    return path


def _plot_bytes(rows: list[dict[str, Any]], run_rows: list[dict[str, Any]], path: Path) -> None:
    n = 3 if run_rows else 2
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.0))
    ax = axes[0]
    for codec in ("fp32", "fp16", "int8"):
        pts = [(r["chunk_bytes"], r["wire_bytes"] / 1000) for r in rows
               if r["section"] == "codec_chunk" and r["codec"] == codec]
        ax.plot(*zip(*pts, strict=True), marker="o", label=codec)
        ax2 = axes[1]
        pts2 = [(r["chunk_bytes"], r["overhead_pct"]) for r in rows
                if r["section"] == "codec_chunk" and r["codec"] == codec]
        ax2.plot(*zip(*pts2, strict=True), marker="o", label=codec)
    ax.axhline(150, color="grey", ls="--", lw=1, label="150 KB target")
    ax.set_xscale("log")
    ax.set_xlabel("chunk payload (bytes)")
    ax.set_ylabel("one model on the wire (kB)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax2 = axes[1]
    fec = [r for r in rows if r["section"] == "fec"]
    for r in fec:
        ax2.axhline(r["overhead_pct"], ls=":", lw=1, color="black")
        ax2.annotate(f"int8 + FEC {r['fec_k']}/{r['fec_m']}", (_smallest_chunk(rows), r["overhead_pct"]), fontsize=7)
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("chunk payload (bytes)")
    ax2.set_ylabel("overhead over the blob (%)")
    ax2.grid(alpha=0.3)
    if run_rows:
        ax3 = axes[2]
        types = [r for r in run_rows if r["section"] == "run_type"]
        ax3.barh([r["msg_type"] for r in types], [r.get("bytes", 0) / 1000 for r in types])
        ax3.set_xlabel("kB in the run")
        ax3.set_title("bytes per message type")
    save_figure(fig, path, dpi=120, tight=True)


def _smallest_chunk(rows: list[dict[str, Any]]) -> int:
    return min(r["chunk_bytes"] for r in rows if r["section"] == "codec_chunk")


# --------------------------------------------------------------------------- fig4c: travel with and without chunk loss

FIG4C_VICTIMS = (24, 48, 72, 96, 120)
FIG4C_ROBOTS = 6
FIG4C_STATIONS = 6
#: (name, chunk loss, recovery order, FEC k/m): the paper's "without dropout", peer-mean recovery alone (what a
#: range no peer received still takes from the AP's copy is counted), and bjot's full chain with FEC 8/10.
FIG4C_CONDITIONS: tuple[tuple[str, float, tuple[str, ...], tuple[int, int]], ...] = (
    ("lossless", 0.0, RECOVERY_METHODS, (0, 0)),
    ("loss20_peer_mean", 0.2, ("peer_mean", "fallback"), (0, 0)),
    ("loss20_chain", 0.2, RECOVERY_METHODS, (8, 10)),
)


@dataclass
class Fig4cBudget:
    """Training budgets per world (MHDQN) in robot decisions, so a seed gives the same rows on any machine;
    `pretrain_seconds` / `further_seconds` are wall-clock caps on them only."""

    pretrain_seconds: float
    further_steps: int
    further_seconds: float
    k_nearest: int = 10
    #: Field work per robot (moves): a plain CCQ policy that loops on an unseen map spends the whole step budget
    #: on a leg, and online fine-tuning costs a TD update every 4 moves; the cap bounds a world's time.
    field_moves: int | None = None
    pretrain_steps: int | None = None  # None: the allocator's default (120k decisions)

    @classmethod
    def for_run(cls, quick: bool) -> Fig4cBudget:
        # Sized so that the full run of one victim count stays within minutes on a shared 2-core machine: about
        # 12 s (3 s quick) of pre-training at the idle ~4,000 decisions/s; the caps leave 4-5x headroom.
        if quick:
            return cls(pretrain_seconds=15.0, further_steps=4000, further_seconds=15.0, k_nearest=6,
                       field_moves=1500, pretrain_steps=12_000)
        return cls(pretrain_seconds=60.0, further_steps=16_000, further_seconds=40.0, k_nearest=10,
                   field_moves=6000, pretrain_steps=48_000)


def fig4c_rows(quick: bool, seeds: Sequence[int], victim_counts: Sequence[int], *, pathfinder: str = "ccq",
               weights: Mapping[str, np.ndarray] | None = None, evaluate: str = "rollout",
               budget: Fig4cBudget | None = None, conditions: Sequence[tuple[str, float, Sequence[str],
                                                                          tuple[int, int]]] = FIG4C_CONDITIONS,
               done: set[tuple[int, int]] | None = None, maps: Sequence[str] | None = None,
               map_size: int | None = None, corner_cutting: bool = False) -> list[dict[str, Any]]:
    """One row per (victims, seed, condition): the further-trained plan's travel walked on the true map.

    Every condition of a (victims, seed) shares the pre-training and the robots' walk (same fine-tuned
    models, same knowledge map); only the upload differs, then further training starts from a copy of
    the same pre-trained allocator (experiments.joint_sim.close_loop)."""

    torch.set_num_threads(1)  # the machine is shared; MHDQN is faster on one thread here anyway
    b = budget or Fig4cBudget.for_run(quick)
    rows = []
    for v in victim_counts:
        for seed in seeds:
            if done and (v, seed) in done:
                continue
            world = make_world(seed, v, FIG4C_ROBOTS, FIG4C_STATIONS, maps=maps, corner_cutting=corner_cutting,
                               **({"size": map_size} if map_size else {}))
            field = pretrain_and_walk(world, "mhdqn", pathfinder, seed, weights=weights, b_re=0.2,
                                      pretrain_seconds=b.pretrain_seconds, max_moves=b.field_moves,
                                      pretrain_steps=b.pretrain_steps)
            for name, loss, order, fec in conditions:
                out = close_loop(field, loss, order, seed, fec=fec, further_seconds=b.further_seconds,
                                 further_steps=b.further_steps, evaluate=evaluate, k_nearest=b.k_nearest)
                walked, rec = out["further_trained"]["walked"], out["recovery"]
                pre = out["pretrained"]["walked"] or {}
                rows.append({
                    "victims": v, "seed": seed, "condition": name, "loss_p": loss, "recovery": "+".join(order),
                    "fec": f"{fec[0]}/{fec[1]}", "evaluate": evaluate,
                    "total_travel": walked["travel"], "success_rate": round(walked["success_rate"], 4),
                    "legs": walked["legs"], "legs_reached": walked["legs_reached"],
                    "ratio_to_astar": walked.get("ratio_to_astar", math.nan),
                    "ap_estimated_travel": out["further_trained"]["plan"]["total_travel"],
                    "pretrained_travel": pre.get("travel", math.nan),
                    "pretrained_success_rate": round(pre.get("success_rate", math.nan), 4),
                    "fieldwork_travel": field.walk["travel"], "fieldwork_rescued": field.walk["victims_rescued"],
                    "fieldwork_td_updates": field.walk["td_updates"],
                    "base_model_pretrained_travel": field.walk["base_model_on_pretrained_plan"]["travel"],
                    "base_model_pretrained_success_rate": round(
                        field.walk["base_model_on_pretrained_plan"]["success_rate"], 4),
                    "known_obstacles": field.walk["known_obstacles"], "chunks": rec["chunks"], "lost": rec["lost"],
                    **{f"filled_{m}": rec["filled"][m] for m in RECOVERY_METHODS},
                    "peer_gaps": rec["peer_gaps"], "fleet_rmse_vs_lossless": rec["fleet_rmse_vs_lossless"],
                    "rollouts_reached": round(out["costs"]["rollouts_reached"] / max(1, out["costs"]["rollouts"]), 4),
                    "seconds": round(sum(out["seconds"].values()) + out["costs"]["seconds"], 2),
                    "fieldwork_seconds": round(sum(field.seconds.values()), 2),
                })
                log.info("fig4c: %d victims seed %d %s: travel %.1f success %.3f (lost %d of %d)", v, seed, name,
                         walked["travel"], walked["success_rate"], rec["lost"], rec["chunks"])
    return rows


def run_fig4c(out_dir: str | Path, quick: bool = False, seeds: int | Sequence[int] | None = None, *,
              victim_counts: Sequence[int] | None = None, pathfinder: str = "ccq",
              weights: Mapping[str, np.ndarray] | None = None, evaluate: str = "rollout",
              budget: Fig4cBudget | None = None, resume: bool = False, maps: Sequence[str] | None = None,
              map_size: int | None = None, corner_cutting: bool = False) -> Path:
    """Fig. 4(c): total travel of the further-trained plan with and without 20 % chunk loss, victims 24…120,
    6 robots, 6 stations, b_re 20 %; mean and 95 % CI over seeds. Writes DIR/fig4c.csv, .json and .png.

    `resume`: keep the (victims, seed) already in DIR/fig4c.csv and run only the others, so a full run can
    be done in pieces (one `victim_counts` at a time). `evaluate`: see experiments.joint_sim ("rollout" or "execute").
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seed_list = _seed_list(seeds, 2 if quick else 3)
    counts = tuple(victim_counts) if victim_counts else ((24, 48) if quick else FIG4C_VICTIMS)
    path = out / "fig4c.csv"
    old: list[dict[str, Any]] = []
    if resume and path.exists():
        with open(path, newline="") as f:
            old = [_typed(r) for r in csv.DictReader(f)]
    done = {(int(r["victims"]), int(r["seed"])) for r in old}
    if weights is None:  # once, so a checkpoint rewritten during the run cannot mix two models
        weights = load_base_weights(pathfinder)
    digest = hashlib.blake2b(flatten_tensors(weights).astype(np.float32).tobytes(), digest_size=8).hexdigest()
    rows = old + fig4c_rows(quick, seed_list, counts, pathfinder=pathfinder, weights=weights, evaluate=evaluate,
                            budget=budget, done=done, maps=maps, map_size=map_size, corner_cutting=corner_cutting)
    write_csv(path, rows)
    summary = summarise_fig4c(rows)
    summary["model"] = {"pathfinder": pathfinder, "weights_blake2b_8": digest, "evaluate": evaluate}
    write_json(out / "fig4c.json", summary)
    _plot_fig4c(summary, out / "fig4c.png")
    return path


def _typed(row: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in row.items():
        try:
            out[k] = int(v)
        except ValueError:
            try:
                out[k] = float(v)
            except ValueError:
                out[k] = v
    return out


def summarise_fig4c(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per condition and victim count: mean and 95 % CI of travel and success, and the paired travel gap to
    lossless over the same seeds (the question fig4c asks)."""
    def ci(vals: Sequence[float]) -> dict[str, float]:
        m, hw = confidence_interval([float(x) for x in vals])
        return {"mean": round(m, 4), "ci95": round(hw, 4), "n": len(vals)}

    conditions = list(dict.fromkeys(str(r["condition"]) for r in rows))
    counts = sorted({int(r["victims"]) for r in rows})
    key = {(str(r["condition"]), int(r["victims"]), int(r["seed"])): r for r in rows}
    out: dict[str, Any] = {"travel": {}, "success_rate": {}, "gap_to_lossless": {}}
    for c in conditions:
        for metric in ("travel", "success_rate"):
            col = "total_travel" if metric == "travel" else "success_rate"
            out[metric][c] = {str(v): ci([r[col] for r in rows if r["condition"] == c and int(r["victims"]) == v])
                              for v in counts if any(r["condition"] == c and int(r["victims"]) == v for r in rows)}
        if c == "lossless":
            continue
        gaps = {}
        for v in counts:
            pairs = [(key[(c, v, s)], key[("lossless", v, s)]) for (cc, vv, s) in key
                     if cc == c and vv == v and ("lossless", v, s) in key]
            if pairs:
                gaps[str(v)] = ci([a["total_travel"] / b["total_travel"] - 1.0 for a, b in pairs])
        out["gap_to_lossless"][c] = gaps
    return out


def _plot_fig4c(summary: Mapping[str, Any], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.2))
    for ax, metric, label in ((axes[0], "travel", "total travel distance (walked on the true map)"),
                              (axes[1], "success_rate", "legs reached by the CCQ fleet model")):
        for cond, series in summary[metric].items():
            xs = [float(k) for k in series]
            ms = np.array([series[k]["mean"] for k in series])
            hw = np.array([series[k]["ci95"] for k in series])
            ax.plot(xs, ms, marker="o", label=cond, ls="-" if cond == "lossless" else "--")
            ax.fill_between(xs, ms - hw, ms + hw, alpha=0.15)
        ax.set_xlabel("victims")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_ylim(0.0, 1.05)  # a 2-seed t interval can pass 1; a rate cannot
    axes[0].set_ylim(bottom=0.0)
    axes[0].set_title("Fig. 4(c): after further training, N_r = 6, b_re = 20 %")
    axes[1].set_title("path success of the rebuilt fleet model")
    axes[0].legend(fontsize=8)
    save_figure(fig, path, dpi=120, tight=True)
