"""The paper's joint training loop (Algorithm 1) in one process, without Zenoh: fig4c's engine.

1. Pre-train the allocator on Euclidean costs with b_re (lines 1-7) and plan from the robots' starts.
2. Each robot walks its sequence on the true map with a CCQ pathfinder through `robot.executor.TaskExecutor`
   (energy rules, charging detours), fine-tuning its model online (lines 8-15). What it sensed (obstacle
   cells) goes into the AP's `KnowledgeMap` (unknown cells free).
3. Each robot's model crosses the link as chunks (`common.chunks`: int8, 1 KiB by default), each chunk
   dropped by the loss model (seeded, one stream per robot), and is rebuilt on the "AP" side in the given
   recovery order (line 16). Retransmissions are drawn from the same loss stream, as in
   `experiments.models.simulate_transfer`.
4. The fleet model (mean of the rebuilt models) is rolled out on the knowledge map for path costs
   (`edge.joint.ccq_cost_matrix`); the allocator is trained further on them with no b_re (lines 17-18)
   and plans again from the same starts.
5. Evaluation: the further-trained plan (and, for comparison, the pre-trained one) is walked on the TRUE
   map. `evaluate="rollout"` (default, cheap): each leg is a greedy rollout of the rebuilt fleet model from
   a full battery (as the AP's cost rollouts; charging is the plan's business); a leg that does not arrive
   within the step budget or the battery is a failure, and its travel is what was walked
   plus the A* length from where the rollout stopped (the robot finishes the leg by replanning).
   `evaluate="execute"`: fresh bodies and `TaskExecutor`s from the same starts walk the plan with the
   fleet model (no fine-tuning), energy rules and charging detours included.

peer_mean here is the paper's mechanism taken literally: a lost chunk of robot r is the mean of the same
weight range over the other robots of r's group (`edge.grouping.group_robots(starts, n_groups)`) whose
copy of that chunk arrived (after their own retransmission / FEC). The AP process instead averages the
group's models finished before r (`edge.model_receiver`), which leaves the first model of a group without
peers; the simulation waits for the whole group, which is what the paper describes *(choice)*. A range
that no peer received is filled by the next method, "fallback" (the AP's copy: the initial model every
robot started from); without "fallback" after "peer_mean" such a model fails to rebuild (never a guess).
"""

from __future__ import annotations

import copy
import logging
import math
import random
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from common.chunks import (
    RECOVERY_METHODS,
    ModelRecoveryError,
    RecoveryReport,
    chunk_byte_length,
    chunk_weight_range,
    decode_blob,
    encode_model,
    flatten_tensors,
    recover,
    unflatten,
    weight_rmse,
)
from common.config import LossConfig, RobotConfig
from common.netem import BernoulliLoss, LossModel, make_loss_model
from common.pathfinding import astar
from common.world import FULL_ENERGY, World
from edge.allocation import Allocation, AllocationProblem, Allocator, make_allocator, problem_from_world
from edge.grouping import group_robots
from edge.joint import CostMatrixResult, KnowledgeMap, ccq_cost_matrix, evaluate_allocation, fleet_model
from experiments.upload import LossyUpload
from policy.ccq import load_checkpoint
from policy.ccq_pathfinder import (
    DEFAULT_CHECKPOINTS,
    CCQMemoryPathfinder,
    CCQPathfinder,
    default_step_budget,
    rollout_path,
)
from robot.body import RobotBody
from robot.executor import TaskExecutor

log = logging.getLogger("bjot.joint_sim")

Weights = dict[str, np.ndarray]
CCQ_VARIANTS = {"ccq": CCQPathfinder, "ccq-memory": CCQMemoryPathfinder}
EVALUATIONS = ("rollout", "execute")
#: Each evaluation rollout starts with a full battery, as the AP's cost rollouts do (`ccq_cost_matrix`): the
#: battery is one of the paper's input features, so a made-up value would change the policy. A leg longer than
#: a full battery stops there and counts as a failure.
_ROLLOUT_BATTERY = FULL_ENERGY


# --------------------------------------------------------------------------- phase 1-2: plan and walk


@dataclass
class Fieldwork:
    """What Algorithm 1 lines 1-15 leave behind: the pre-trained plan, the robots' models and what they sensed."""

    world: World
    seed: int
    pathfinder: str
    allocator_name: str
    allocator: Allocator
    problem: AllocationProblem  # the pre-training problem (Euclidean costs, b_re)
    pretrained: Allocation
    base: Weights  # the model every robot started from (the AP's copy: fallback)
    models: list[Weights]  # each robot's fine-tuned model after its sequence: what it sends
    knowledge: KnowledgeMap
    groups: np.ndarray
    walk: dict[str, Any]  # how the pre-trained plan went on the map
    legs: list[tuple[tuple[int, int], tuple[int, int], float, bool]]  # (start, goal, length, reached)
    seconds: dict[str, float]


def load_base_weights(pathfinder: str, weights: Mapping[str, np.ndarray] | None = None) -> Weights:
    """`weights` as float32, else the pathfinder's shipped checkpoint."""
    if weights is not None:
        return {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}
    if pathfinder not in DEFAULT_CHECKPOINTS:
        raise ValueError(f"joint training needs a CCQ pathfinder ({', '.join(CCQ_VARIANTS)}), not {pathfinder!r}")
    return load_checkpoint(DEFAULT_CHECKPOINTS[pathfinder])[0]


def _pathfinder(name: str, world: World, weights: Mapping[str, np.ndarray], seed: int, fine_tune: bool
                ) -> CCQPathfinder:
    if name not in CCQ_VARIANTS:
        raise ValueError(f"joint training needs a CCQ pathfinder ({', '.join(CCQ_VARIANTS)}), not {name!r}")
    return CCQ_VARIANTS[name](world.width, world.height, weights, fine_tune=fine_tune, seed=seed,
                              corner_cutting=world.corner_cutting)


def _make_allocator(name: str, seed: int, pretrain_seconds: float | None, options: Mapping[str, Any] | None,
                    pretrain_steps: int | None = None) -> Allocator:
    opts = dict(options or {})
    if name.lower().replace("-", "").replace("_", "") in ("mhdqn", "dqn"):
        opts.setdefault("seed", seed)
        if pretrain_steps is not None:
            opts.setdefault("pretrain_steps", pretrain_steps)
        if pretrain_seconds is not None:  # a wall-clock cap only; the budget is `pretrain_steps`
            opts.setdefault("train_seconds", pretrain_seconds)
    return make_allocator(name, **opts)


def walk_sequences(world: World, pathfinder: str, weights: Mapping[str, np.ndarray], sequences: Sequence[Sequence[int]],
                   seed: int, fine_tune: bool, max_moves: int | None = None
                   ) -> tuple[list[TaskExecutor], dict[str, Any]]:
    """Each robot walks its sequence from its start with its own CCQ pathfinder (robots do not interact).

    `max_moves`: a robot stops after this many moves (its sequence unfinished): the field work's budget."""
    n_v = len(world.victims)
    budget = default_step_budget(world.width, world.height)
    # The executor gives a leg up after the same budget the pathfinder keeps, so a stuck policy costs bounded time.
    cfg = RobotConfig(pathfinder=pathfinder, step_delay_s=0.0, max_steps_per_target=budget, fine_tune=fine_tune)
    executors = []
    for r, seq in enumerate(sequences):
        body = RobotBody(world, r)
        pf = _pathfinder(pathfinder, world, weights, seed * 1000 + r, fine_tune)
        ex = TaskExecutor(body, pf, world.targets(), n_v, cfg, corner_cutting=world.corner_cutting)
        ex.assign(list(seq), 0)
        # Every action either moves or ends a task, and each task's moves are bounded: the action cap only
        # guards against an executor bug (a detour loop), it is never reached in a sane run.
        cap = (len(seq) + 1) * 4 * (budget + 4)
        actions = 0
        while ex.busy and actions < cap and (max_moves is None or body.steps < max_moves):
            ex.step()
            actions += 1
        executors.append(ex)
    assigned = {t for s in sequences for t in s if t < n_v}
    rescued = {v for ex in executors for v in ex.rescued}
    legs = [g for ex in executors for g in ex.legs]
    summary = {
        "travel": round(float(sum(ex.body.distance for ex in executors)), 3),
        "energy": round(float(sum(ex.body.energy_used for ex in executors)), 3),
        "victims_assigned": len(assigned),
        "victims_rescued": len(rescued & assigned),
        "success_rate": len(rescued & assigned) / max(1, len(assigned)),
        "legs": len(legs),
        "legs_reached": sum(g.reached for g in legs),
        "out_of_energy": sum(ex.out_of_energy for ex in executors),
        "moves": int(sum(ex.body.steps for ex in executors)),
        "td_updates": int(sum(getattr(ex.pathfinder, "updates", 0) for ex in executors)),
        "stopped_at_move_budget": sum(bool(ex.busy) and not ex.out_of_energy for ex in executors),
    }
    return executors, summary


def pretrain_and_walk(world: World, allocator_name: str = "mhdqn", pathfinder_name: str = "ccq", seed: int = 0, *,
                      weights: Mapping[str, np.ndarray] | None = None, b_re: float = 0.2,
                      pretrain_seconds: float | None = None, allocator_options: Mapping[str, Any] | None = None,
                      fine_tune: bool = True, n_groups: int = 2, max_moves: int | None = None,
                      pretrain_steps: int | None = None) -> Fieldwork:
    """Algorithm 1 lines 1-15: pre-train and plan (Euclidean, b_re), then the robots walk and fine-tune.

    MHDQN pre-trains for `pretrain_steps` robot decisions (None: the allocator's default); `pretrain_seconds`
    only caps its wall time (`pretrained.info["training"]["cap_hit"]` says whether it acted).

    `max_moves`: each robot's field work stops after this many moves (a fine-tuning budget; None: the whole
    sequence). The walk summary also gives the pre-trained plan rolled out with the untouched `base` model,
    so what online fine-tuning did to the policy shows next to the rebuilt fleet model's numbers."""
    t0 = time.perf_counter()
    base = load_base_weights(pathfinder_name, weights)
    problem = problem_from_world(world, b_re=b_re)
    allocator = _make_allocator(allocator_name, seed, pretrain_seconds, allocator_options, pretrain_steps)
    pretrained = allocator.allocate(problem, seed=seed)
    t1 = time.perf_counter()
    executors, walk = walk_sequences(world, pathfinder_name, base, pretrained.sequences, seed, fine_tune, max_moves)
    t2 = time.perf_counter()
    walk["base_model_on_pretrained_plan"] = rollout_plan(base, world.grid, world.robot_starts, world.targets(),
                                                         pretrained.sequences, len(world.victims),
                                                         corner_cutting=world.corner_cutting)
    knowledge = KnowledgeMap(world.width, world.height)
    for ex in executors:  # what each robot reports: the obstacle cells it sensed, nothing of the free space
        cells = ex.take_new_obstacles()
        knowledge.add(np.asarray(cells, dtype=np.int64).reshape(-1, 2))
    walk["known_obstacles"] = knowledge.known_obstacles
    walk["true_obstacles"] = int(np.asarray(world.grid).astype(bool).sum())
    legs = [(g.start, g.goal, g.length, g.reached) for ex in executors for g in ex.legs]
    return Fieldwork(world=world, seed=seed, pathfinder=pathfinder_name, allocator_name=allocator_name,
                     allocator=allocator, problem=problem, pretrained=pretrained, base=base,
                     models=[ex.pathfinder.model_weights() for ex in executors], knowledge=knowledge,  # type: ignore[attr-defined]
                     groups=group_robots(world.robot_starts, n_groups), walk=walk, legs=legs,
                     seconds={"pretrain": round(t1 - t0, 2), "walk": round(t2 - t1, 2)})


# --------------------------------------------------------------------------- phase 3: models over the link


def make_loss(loss: float | LossConfig | LossModel, seed: int, robot: int) -> LossModel:
    """A loss process per robot's upload, seeded by (seed, robot) so every recovery order sees the same drops."""
    rng = random.Random(f"bjot-joint/{seed}/{robot}")
    if isinstance(loss, LossConfig):
        return make_loss_model(loss, rng)
    if isinstance(loss, int | float):
        return BernoulliLoss(float(loss), rng)
    return loss


def _check_order(order: Sequence[str]) -> list[str]:
    order = list(order)
    unknown = [m for m in order if m not in RECOVERY_METHODS]
    if unknown:
        raise ValueError(f"unknown recovery methods {unknown}; choose from {RECOVERY_METHODS}")
    if "peer_mean" in order and any(m != "fallback" for m in order[order.index("peer_mean") + 1:]):
        # peer_mean fills every range some peer received; only the AP's copy can come after it.
        raise ValueError(f"only 'fallback' may follow 'peer_mean' in the recovery order, got {order}")
    return order


@dataclass
class _Upload(LossyUpload):
    """One robot's upload in the simulation, with what recovery made of it before peers were asked."""

    robot: int = 0
    first: RecoveryReport | None = None  # the pass before peer_mean


def _received_flat(up: _Upload) -> np.ndarray:
    """The weights of the chunks that arrived (int8 decoded with the sender's scales), NaN where lost."""
    m, asm = up.manifest, up.assembler
    blob = b"".join(asm.data.get(i, bytes(chunk_byte_length(m, i))) for i in range(m.chunk_count))
    flat = decode_blob(m, blob).astype(np.float64)
    for i in asm.missing():
        start, stop = chunk_weight_range(m, i)
        flat[start:stop] = np.nan
    return flat


def _merge(first: RecoveryReport | None, second: RecoveryReport) -> RecoveryReport:
    if first is None:
        return second
    second.lost = first.lost
    for k, v in first.filled.items():
        second.filled[k] = second.filled.get(k, 0) + v
    second.filled_by = {**first.filled_by, **second.filled_by}
    return second


def upload_models(models: Sequence[Mapping[str, np.ndarray]], groups: Sequence[int],
                  loss: float | LossConfig, order: Sequence[str], seed: int, *, base: Mapping[str, np.ndarray],
                  codec: str = "int8", chunk_bytes: int = 1024, fec: tuple[int, int] = (0, 0), attempts: int = 3
                  ) -> tuple[list[Weights], list[dict[str, Any]]]:
    """Send every robot's model through the lossy link and rebuild it on the AP; returns (models, reports).

    Each report: chunks, lost, filled per method (adds up to lost), peer_gaps (ranges no peer had, filled by
    fallback), exact (hash verified), weight_rmse vs the robot's fp32 model and vs its lossless int8 decode.
    """
    order = _check_order(order)
    pre = order[: order.index("peer_mean")] if "peer_mean" in order else order
    names = list(base)
    base_flat = flatten_tensors({n: base[n] for n in names})
    ups = []
    for r, model in enumerate(models):
        manifest, chunks = encode_model({n: model[n] for n in names}, codec, chunk_bytes, r, 1, *fec, source_time=0.0)
        sent = LossyUpload.send(manifest, chunks, make_loss(loss, seed, r))
        ups.append(_Upload(sent.manifest, sent.chunks, sent.loss, sent.assembler, robot=r))
    rebuilt: dict[int, Weights] = {}
    reports: dict[int, RecoveryReport] = {}
    peer_gaps = dict.fromkeys(range(len(ups)), 0)
    # Pass 1: what each model gets by itself (retransmission, FEC, ...) before peers are consulted.
    for up in ups:
        try:
            rebuilt[up.robot], reports[up.robot] = recover(up.assembler, pre, fallback=base_flat,
                                                           repair=up.repairer(attempts))
        except ModelRecoveryError as e:
            if "peer_mean" not in order:
                raise
            up.first = e.report
    # Pass 2: peer_mean over the group's received copies of each missing range, then the AP's copy.
    received = {up.robot: _received_flat(up) for up in ups if up.first is not None} | {
        up.robot: flatten_tensors({n: rebuilt[up.robot][n] for n in names}) for up in ups if up.first is None}
    for up in ups:
        if up.first is None:
            continue
        peers = [received[p.robot] for p in ups if p.robot != up.robot and groups[p.robot] == groups[up.robot]]
        estimate = np.full(up.manifest.n_elements, np.nan)
        gaps = []
        for i in up.assembler.missing():
            start, stop = chunk_weight_range(up.manifest, i)
            have = [v[start:stop] for v in peers if not np.isnan(v[start])]
            if have:
                estimate[start:stop] = np.mean(have, axis=0)
            else:
                gaps.append(i)
        if gaps and "fallback" not in order:
            up.first.unfilled = gaps
            raise ModelRecoveryError(f"robot {up.robot}: {len(gaps)} chunks that no peer received, and no fallback "
                                     f"in {order}", up.first)
        estimate = np.where(np.isnan(estimate), base_flat, estimate)
        tensors, second = recover(up.assembler, ["peer_mean"], peers=[estimate])
        second.peers_used = len(peers)
        for i in gaps:  # those ranges are the AP's copy, not a peer mean: say so
            second.filled["peer_mean"] -= 1
            second.filled["fallback"] += 1
            second.filled_by[i] = "fallback"
        peer_gaps[up.robot] = len(gaps)
        rebuilt[up.robot], reports[up.robot] = tensors, _merge(up.first, second)
    out_reports = []
    for up in ups:
        rep = reports[up.robot]
        lossless = unflatten(up.manifest, decode_blob(up.manifest, b"".join(
            c.payload for c in up.chunks if not c.is_parity)))
        sent = {n: models[up.robot][n] for n in names}
        out_reports.append({
            "robot": up.robot, "group": int(groups[up.robot]), "chunks": up.manifest.chunk_count,
            "parity_chunks": up.manifest.parity_count, "bytes": up.manifest.total_bytes, "lost": rep.lost,
            "filled": dict(rep.filled), "peer_gaps": peer_gaps[up.robot], "peers": rep.peers_used,
            "exact": rep.hash_verified, "weight_rmse": weight_rmse(rebuilt[up.robot], sent),
            "rmse_vs_lossless": weight_rmse(rebuilt[up.robot], lossless),
        })
    return [rebuilt[up.robot] for up in ups], out_reports


# --------------------------------------------------------------------------- phase 4-5: further training, evaluation


def rollout_plan(weights: Mapping[str, np.ndarray], grid: np.ndarray, starts: np.ndarray, targets: np.ndarray,
                 sequences: Sequence[Sequence[int]], n_victims: int, max_steps: int | None = None, *,
                 corner_cutting: bool = False) -> dict[str, Any]:
    """Walk each sequence on `grid` by greedy rollouts of `weights`; a leg that does not arrive is a failure
    and costs what was walked plus A* from where the rollout stopped (rollouts and A* under the move rule
    `corner_cutting`)."""
    h, w = grid.shape
    budget = max_steps or default_step_budget(w, h)
    legs = reached = 0
    travel = ccq_travel = astar_travel = 0.0
    cache: dict[tuple[tuple[int, int], tuple[int, int]], tuple[float, bool, float]] = {}
    for r, seq in enumerate(sequences):
        here = (int(starts[r][0]), int(starts[r][1]))
        for t in seq:
            goal = (int(targets[t][0]), int(targets[t][1]))
            if (here, goal) not in cache:
                path, length, ok = rollout_path(weights, grid, here, goal, _ROLLOUT_BATTERY, budget,
                                                corner_cutting=corner_cutting)
                optimal = astar(grid, here, goal, corner_cutting=corner_cutting).length
                if not ok:
                    length += astar(grid, path[-1], goal, corner_cutting=corner_cutting).length
                cache[(here, goal)] = (float(length), bool(ok), float(optimal))
            length, ok, optimal = cache[(here, goal)]
            legs += 1
            reached += ok
            travel += length
            ccq_travel += length if ok else 0.0
            astar_travel += optimal
            here = goal
    return {"travel": round(float(travel), 3), "legs": legs, "legs_reached": reached,
            "success_rate": reached / max(1, legs), "astar_travel": round(float(astar_travel), 3),
            "ccq_travel_reached": round(float(ccq_travel), 3),
            "ratio_to_astar": round(float(travel / astar_travel), 4) if astar_travel > 0 else math.nan,
            "victims_assigned": len({t for s in sequences for t in s if t < n_victims})}


def evaluate_plan(field: Fieldwork, weights: Mapping[str, np.ndarray], allocation: Allocation, evaluate: str
                  ) -> dict[str, Any]:
    """Travel and success of `allocation` walked on the true map with `weights` (see the module doc)."""
    world = field.world
    if evaluate == "rollout":
        return rollout_plan(weights, world.grid, world.robot_starts, world.targets(), allocation.sequences,
                            len(world.victims), corner_cutting=world.corner_cutting)
    if evaluate == "execute":
        return walk_sequences(world, field.pathfinder, weights, allocation.sequences, field.seed + 7919, False)[1]
    raise ValueError(f"evaluate must be one of {EVALUATIONS}, not {evaluate!r}")


def _estimate_error(costs: CostMatrixResult, legs: Sequence[tuple[tuple[int, int], tuple[int, int], float, bool]]
                    ) -> dict[str, Any]:
    """The AP's path-cost estimates against the legs robots walked (reached ones, same start and goal)."""
    errs = [(costs.estimates[(a, b)] - length) / length for a, b, length, ok in legs
            if ok and length > 0 and (a, b) in costs.estimates]
    if not errs:
        return {"matched_legs": 0}
    e = np.asarray(errs)
    return {"matched_legs": len(errs), "median_rel_error": round(float(np.median(e)), 4),
            "mean_abs_rel_error": round(float(np.mean(np.abs(e))), 4)}


def further_train(field: Fieldwork, allocator: Allocator, weights: Mapping[str, np.ndarray], seed: int, *,
                  further_seconds: float | None = None, further_steps: int | None = None, k_nearest: int = 10
                  ) -> tuple[AllocationProblem, Allocation, CostMatrixResult]:
    """Algorithm 1 lines 16-18: CCQ costs of `weights` on the knowledge map, the allocator trained further on
    them (no b_re, same starts, every victim still to rescue) and a new plan."""
    world = field.world
    points = np.concatenate([world.robot_starts, world.targets()])
    rule = world.corner_cutting
    costs = ccq_cost_matrix(weights, field.knowledge.grid, points, len(world.robot_starts),
                            partial(rollout_path, corner_cutting=rule), k_nearest=k_nearest, corner_cutting=rule)
    problem = problem_from_world(world, b_re=0.0, cost=costs.cost_model())
    if hasattr(allocator, "warm_start"):  # MHDQN / DQN: continue from the pre-trained weights
        if further_seconds is not None:  # a wall-clock cap on the `further_steps` budget
            allocator.train_seconds = further_seconds  # type: ignore[attr-defined]
        if further_steps is not None:
            allocator.fine_tune_steps = further_steps  # type: ignore[attr-defined]
    return problem, allocator.allocate(problem, seed=seed), costs


def close_loop(field: Fieldwork, loss: float | LossConfig = 0.0, recovery_order: Sequence[str] = RECOVERY_METHODS,
               seed: int | None = None, *, codec: str = "int8", chunk_bytes: int = 1024,
               fec: tuple[int, int] = (0, 0), attempts: int = 3, further_seconds: float | None = None,
               further_steps: int | None = None, evaluate: str = "rollout", k_nearest: int = 10,
               evaluate_pretrained: bool = True) -> dict[str, Any]:
    """Algorithm 1 lines 16-18 after `pretrain_and_walk`: upload, recover, further-train, evaluate.

    The allocator is copied first, so several loss settings can share one `Fieldwork`."""
    seed = field.seed if seed is None else seed
    if evaluate not in EVALUATIONS:
        raise ValueError(f"evaluate must be one of {EVALUATIONS}, not {evaluate!r}")
    t0 = time.perf_counter()
    recovered, reports = upload_models(field.models, field.groups, loss, recovery_order, seed, base=field.base,
                                       codec=codec, chunk_bytes=chunk_bytes, fec=fec, attempts=attempts)
    fleet = fleet_model(recovered)
    t1 = time.perf_counter()
    allocator = copy.deepcopy(field.allocator)
    problem, further, costs = further_train(field, allocator, fleet, seed, further_seconds=further_seconds,
                                            further_steps=further_steps, k_nearest=k_nearest)
    t2 = time.perf_counter()
    walked = evaluate_plan(field, fleet, further, evaluate)
    pre_walked = evaluate_plan(field, fleet, field.pretrained, evaluate) if evaluate_pretrained else None
    t3 = time.perf_counter()
    lost = sum(r["lost"] for r in reports)
    chunks = sum(r["chunks"] for r in reports)
    filled = {m: sum(r["filled"].get(m, 0) for r in reports) for m in RECOVERY_METHODS}
    return {
        "loss": loss.model_dump() if isinstance(loss, LossConfig) else float(loss),
        "recovery_order": list(recovery_order),
        "evaluate": evaluate,
        "recovery": {"models": reports, "chunks": chunks, "lost": lost, "filled": filled,
                     "loss_rate": lost / max(1, chunks),
                     "peer_gaps": sum(r["peer_gaps"] for r in reports),
                     "fleet_rmse_vs_lossless": _fleet_rmse(field, fleet, codec, chunk_bytes)},
        "costs": {"rollouts": costs.rollouts, "rollouts_reached": costs.reached,
                  "ratio_to_euclidean": round(costs.ratio_median, 4), "seconds": round(costs.seconds, 2),
                  "estimate_error": _estimate_error(costs, field.legs)},
        "pretrained": {"plan": evaluate_allocation(problem, field.pretrained), "walked": pre_walked},
        "further_trained": {"plan": evaluate_allocation(problem, further), "walked": walked,
                            "sequences": [list(s) for s in further.sequences]},
        "total_travel": walked["travel"],
        "seconds": {"recover": round(t1 - t0, 2), "further_train": round(t2 - t1 - costs.seconds, 2),
                    "evaluate": round(t3 - t2, 2)},
    }


def _fleet_rmse(field: Fieldwork, fleet: Mapping[str, np.ndarray], codec: str, chunk_bytes: int) -> float:
    """RMSE of the rebuilt fleet model against the fleet of lossless uploads: what the loss cost the AP."""
    names = list(field.base)
    clean = []
    for r, m in enumerate(field.models):
        manifest, chunks = encode_model({n: m[n] for n in names}, codec, chunk_bytes, r, 1, source_time=0.0)
        clean.append(unflatten(manifest, decode_blob(manifest, b"".join(c.payload for c in chunks))))
    return weight_rmse(fleet, fleet_model(clean))


def simulate_joint(world: World, allocator_name: str = "mhdqn", pathfinder_name: str = "ccq",
                   loss: float | LossConfig = 0.0, recovery_order: Sequence[str] = RECOVERY_METHODS, seed: int = 0, *,
                   weights: Mapping[str, np.ndarray] | None = None, b_re: float = 0.2,
                   pretrain_seconds: float | None = None, further_seconds: float | None = None,
                   further_steps: int | None = None, allocator_options: Mapping[str, Any] | None = None,
                   fine_tune: bool = True, n_groups: int = 2, max_moves: int | None = None, codec: str = "int8",
                   chunk_bytes: int = 1024,
                   fec: tuple[int, int] = (0, 0), attempts: int = 3, evaluate: str = "rollout",
                   k_nearest: int = 10, pretrain_steps: int | None = None) -> dict[str, Any]:
    """Algorithm 1 end to end on `world` in this process; returns the report of `close_loop` plus the walk.

    `weights`: the robots' initial CCQ model (default: the pathfinder's shipped checkpoint). MHDQN's
    budgets, in robot decisions: `pretrain_steps` (pre-training), `further_steps` (further training);
    `pretrain_seconds` / `further_seconds` are wall-clock caps on them only.
    """
    field = pretrain_and_walk(world, allocator_name, pathfinder_name, seed, weights=weights, b_re=b_re,
                              pretrain_seconds=pretrain_seconds, allocator_options=allocator_options,
                              fine_tune=fine_tune, n_groups=n_groups, max_moves=max_moves,
                              pretrain_steps=pretrain_steps)
    out = close_loop(field, loss, recovery_order, seed, codec=codec, chunk_bytes=chunk_bytes, fec=fec,
                     attempts=attempts, further_seconds=further_seconds, further_steps=further_steps,
                     evaluate=evaluate, k_nearest=k_nearest)
    return {"allocator": allocator_name, "pathfinder": pathfinder_name, "seed": seed,
            "robots": len(world.robot_starts), "victims": len(world.victims), "stations": len(world.stations),
            "groups": field.groups.tolist(), "walk": field.walk,
            "pretrained_euclidean": evaluate_allocation(field.problem, field.pretrained),
            **out, "seconds": {**field.seconds, **out["seconds"]}}


__all__ = [
    "EVALUATIONS",
    "Fieldwork",
    "close_loop",
    "evaluate_plan",
    "further_train",
    "make_loss",
    "pretrain_and_walk",
    "rollout_plan",
    "simulate_joint",
    "upload_models",
    "walk_sequences",
]
