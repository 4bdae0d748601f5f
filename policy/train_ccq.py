"""Vectorised CCQ pre-training over many generated maps, and the checkpoint regeneration entry point.

`train(cfg, rng) -> TrainResult` reads top to bottom: build the map bank and held-out tasks, then
loop { act masked-ε-greedy for all envs at once -> step the numpy core -> store the batch ->
every vector step run a few large batched TD updates -> now and then evaluate greedily on
held-out maps }. Speed comes from fewer, larger updates (docs/contract.md §8), not from the env.

Regenerate the shipped checkpoints (each run <= 10 min on the shared 2-core machine, one torch thread):

    python -m policy.train_ccq --features paper --out policy/checkpoints/ccq.safetensors --steps 350000
    python -m policy.train_ccq --features relative --out policy/checkpoints/ccq_memory.safetensors \
        --steps 300000 --set learner.advantage_learning=0.9
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from common.errors import ConfigError
from common.names import MAP_KINDS
from common.world import distance_field
from policy.ccq import CCQLearner, LearnerConfig, feature_dim, masked_argmax, parameter_count, save_checkpoint
from policy.envs import MapBank, VecGridCore, sample_task

#: Held-out maps are generated from seeds no training bank uses.
EVAL_SEED_OFFSET = 1_000_003


class CCQTrainConfig(BaseModel):
    """One pre-training run of CCQ (vectorised envs, batched updates)."""

    model_config = ConfigDict(extra="forbid")

    features: str = Field("paper", description="'paper' (the paper's state) or 'relative' (ccq-memory's)")
    seed: int = Field(0, ge=0, description="seeds maps, tasks, exploration and the network")
    n_maps: int = Field(256, ge=1, description="training maps in the bank")
    map_kinds: tuple[str, ...] = Field(MAP_KINDS, description="generator kinds cycled")
    map_sizes: tuple[int, ...] = Field((16, 24, 32, 48), description="square map sides drawn from")
    density: tuple[float, float] = Field((0.1, 0.3), description="obstacle density range")
    n_envs: int = Field(16, ge=1, description="robots stepped together")
    total_steps: int = Field(500_000, ge=1, description="env steps (robot moves) in all")
    time_limit_s: float | None = Field(None, gt=0, description="stop after this wall time")
    batch_size: int = Field(512, ge=1, description="samples per update")
    updates_per_vector_step: float = Field(1.0, gt=0, description="updates per n_envs env steps (may be < 1)")
    eps_start: float = Field(0.9, ge=0, le=1, description="ε at the start (paper's MHDQN schedule)")
    eps_end: float = Field(0.01, ge=0, le=1)
    eps_decay_steps: int = Field(100_000, ge=1, description="env steps of linear ε decay")
    max_steps: int = Field(256, ge=1, description="moves per task before truncation")
    max_goal_distance: float = Field(40.0, gt=0, description="octile start-target distance bound of a task")
    battery_min: float = Field(20.0, ge=1, le=100)
    corner_cutting: bool = Field(False, description="the move rule of the training maps: true, the paper's (a "
                                                    "diagonal may pass between two obstacles; the shipped checkpoints "
                                                    "were trained so); false, both sides of a diagonal must be free")
    eval_every_steps: int = Field(25_000, ge=1, description="env steps between held-out evaluations")
    eval_tasks: int = Field(300, ge=1, description="held-out tasks per evaluation")
    eval_map_sizes: tuple[int, ...] = Field((24, 48), description="held-out map sides")
    eval_maps: int = Field(12, ge=1)
    stop_at_success: float | None = Field(None, gt=0, le=1, description="stop once held-out success reaches this")
    keep_best: bool = Field(True, description="return the weights of the best held-out evaluation, not the last")
    threads: int = Field(1, ge=1, le=2, description=(
        "torch threads (2 at most here); 1 by default: on a loaded 2-core box two OpenMP threads wait on each other"))
    learner: LearnerConfig = Field(default_factory=LearnerConfig)


@dataclass
class EvalTasks:
    """Fixed held-out tasks: map, start, target, battery and the optimal (full-map A*) length."""

    bank: MapBank
    maps: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    battery: np.ndarray
    optimal: np.ndarray


@dataclass
class EvalResult:
    success: float
    ratio_median: float
    ratio_p90: float
    arrived: np.ndarray
    lengths: np.ndarray
    steps: np.ndarray


@dataclass
class TrainResult:
    """What a run produced: the weights, its speed, held-out evaluations and per-episode rewards."""

    weights: dict[str, np.ndarray]
    features: str
    env_steps: int
    updates: int
    wall_s: float
    env_steps_per_s: float
    evals: list[dict[str, float]] = field(default_factory=list)
    episode_reward_per_step: np.ndarray = field(default_factory=lambda: np.zeros(0))
    episode_success: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    time_to_success_s: float | None = None
    parameters: int = 0
    selected_env_steps: int | None = None  # the evaluation whose weights were kept (keep_best)

    def summary(self) -> dict[str, object]:
        last = self.evals[-1] if self.evals else {}
        return {
            "features": self.features, "env_steps": self.env_steps, "updates": self.updates,
            "wall_s": round(self.wall_s, 2), "env_steps_per_s": round(self.env_steps_per_s, 1),
            "parameters": self.parameters, "time_to_success_s": self.time_to_success_s,
            "selected_env_steps": self.selected_env_steps,
            "final_eval": last,
        }


# --------------------------------------------------------------------------- held-out tasks and evaluation


def make_eval_tasks(n_tasks: int, seed: int, sizes: tuple[int, ...] = (24, 48), n_maps: int = 12,
                    kinds: tuple[str, ...] = MAP_KINDS, max_goal_distance: float = 40.0,
                    battery: float = 100.0, bank: MapBank | None = None, *,
                    corner_cutting: bool = False) -> EvalTasks:
    """Tasks on maps generated from unseen seeds (or on `bank`, under its move rule), with their optimal path
    lengths."""
    rng = np.random.default_rng([int(seed), 0xE7A1])
    if bank is None:
        bank = MapBank.generate(n_maps, seed=seed + EVAL_SEED_OFFSET, kinds=kinds, sizes=sizes,
                                corner_cutting=corner_cutting)
    maps = np.arange(n_tasks) % len(bank)
    starts = np.zeros((n_tasks, 2), dtype=np.int64)
    goals = np.zeros((n_tasks, 2), dtype=np.int64)
    optimal = np.zeros(n_tasks)
    for i, m in enumerate(maps):
        start, goal = sample_task(bank, int(m), rng, max_goal_distance)
        starts[i], goals[i] = start, goal
        optimal[i] = distance_field(bank.grid(int(m)), [tuple(int(v) for v in start)],
                                    corner_cutting=bank.corner_cutting)[goal[1], goal[0]]
    return EvalTasks(bank=bank, maps=maps, starts=starts, goals=goals, battery=np.full(n_tasks, battery),
                     optimal=optimal)


def evaluate_greedy(q_fn: Callable[[np.ndarray], np.ndarray], tasks: EvalTasks, features: str,
                    max_steps: int = 256) -> EvalResult:
    """Roll the policy out greedily (masked) on every task at once; success = reached within energy and steps."""
    n = len(tasks.maps)
    core = VecGridCore(tasks.bank, n, features, max_steps=max_steps, auto_reset=False)
    core.reset_envs(np.arange(n), maps=tasks.maps, starts=tasks.starts, goals=tasks.goals, batteries=tasks.battery)
    active = np.ones(n, dtype=bool)
    arrived = np.zeros(n, dtype=bool)
    lengths = np.zeros(n)
    steps = np.zeros(n, dtype=np.int64)
    obs, mask = core.observe()
    while active.any():
        actions = masked_argmax(q_fn(obs), mask)
        stuck = actions < 0  # no eligible move at all: the task fails here
        active &= ~stuck
        r = core.step(np.maximum(actions, 0), active=active)
        ended = r.arrived | r.dead | r.truncated
        arrived |= r.arrived
        lengths[r.finished] = r.episode_length
        steps[r.finished] = r.episode_steps
        active &= ~ended
        obs, mask = r.obs, r.mask
    ratios = lengths[arrived] / np.maximum(tasks.optimal[arrived], 1e-9)
    med = float(np.median(ratios)) if len(ratios) else float("nan")
    p90 = float(np.percentile(ratios, 90)) if len(ratios) else float("nan")
    return EvalResult(success=float(arrived.mean()), ratio_median=med, ratio_p90=p90, arrived=arrived,
                      lengths=lengths, steps=steps)


def selection_score(success: float, ratio_median: float) -> float:
    """Held-out model selection: success first, then path quality (DQN policies oscillate between evaluations)."""
    return success - (ratio_median - 1.0 if np.isfinite(ratio_median) else 1.0)


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """ε at env step t: linear from start to end over duration, then end."""
    return end + (start - end) * max(0.0, 1.0 - t / duration)


# --------------------------------------------------------------------------- training


def train(cfg: CCQTrainConfig, rng: np.random.Generator | None = None,
          progress: Callable[[dict[str, float]], None] | None = None, bank: MapBank | None = None) -> TrainResult:
    """Pre-train one CCQ network; `progress` receives each held-out evaluation; `bank` replaces generated maps."""
    torch.set_num_threads(cfg.threads)
    rng = rng or np.random.default_rng(cfg.seed)
    seed = int(rng.integers(2**31))
    # 1. Worlds: a bank of training maps and held-out tasks on maps of unseen seeds.
    if bank is None:
        bank = MapBank.generate(cfg.n_maps, seed=cfg.seed, kinds=cfg.map_kinds, sizes=cfg.map_sizes,
                                density=cfg.density, corner_cutting=cfg.corner_cutting)
    elif bank.corner_cutting != cfg.corner_cutting:
        raise ConfigError(f"the map bank's move rule (corner_cutting={bank.corner_cutting}) is not the training "
                          f"config's (corner_cutting={cfg.corner_cutting})")
    eval_tasks = make_eval_tasks(cfg.eval_tasks, cfg.seed, sizes=cfg.eval_map_sizes, n_maps=cfg.eval_maps,
                                 kinds=cfg.map_kinds, max_goal_distance=cfg.max_goal_distance,
                                 corner_cutting=cfg.corner_cutting)
    core = VecGridCore(bank, cfg.n_envs, cfg.features, max_steps=cfg.max_steps,
                       max_goal_distance=cfg.max_goal_distance, battery_min=cfg.battery_min, seed=seed)
    learner = CCQLearner(feature_dim(cfg.features), cfg.learner, seed=seed)
    obs, mask = core.reset()
    evals: list[dict[str, float]] = []
    ep_rps: list[np.ndarray] = []
    ep_succ: list[np.ndarray] = []
    update_credit = 0.0
    env_steps = 0
    next_eval = cfg.eval_every_steps
    time_to_success: float | None = None
    best: tuple[float, dict[str, np.ndarray], int] | None = None
    eval_time = 0.0
    t0 = time.perf_counter()
    while env_steps < cfg.total_steps:
        # 2. Act: masked ε-greedy for the whole batch, one forward pass.
        eps = linear_schedule(cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps, env_steps)
        actions = learner.act(obs, mask, eps)
        r = core.step(actions)
        learner.add(obs, actions, r.reward, r.next_obs, r.next_mask, r.arrived, r.dead, mask)
        env_steps += cfg.n_envs
        if len(r.finished):
            ep_rps.append(r.episode_reward_per_step)
            ep_succ.append(r.episode_success)
        obs, mask = r.obs, r.mask
        # 3. Learn: a few large batched updates per vector step.
        if learner.ready():
            update_credit += cfg.updates_per_vector_step
            n_up = int(update_credit)
            if n_up:
                learner.update(n_up, cfg.batch_size)
                update_credit -= n_up
        # 4. Evaluate greedily on held-out maps (its time is excluded from the training wall time).
        done = env_steps >= cfg.total_steps
        if env_steps >= next_eval or done:
            next_eval += cfg.eval_every_steps
            te = time.perf_counter()
            res = evaluate_greedy(learner.q_values, eval_tasks, cfg.features, cfg.max_steps)
            eval_time += time.perf_counter() - te
            wall = time.perf_counter() - t0 - eval_time
            point = {"env_steps": float(env_steps), "wall_s": wall, "updates": float(learner.updates),
                     "success": res.success, "ratio_median": res.ratio_median, "ratio_p90": res.ratio_p90,
                     "eps": eps, "loss": learner.last_loss}
            evals.append(point)
            score = selection_score(res.success, res.ratio_median)
            if cfg.keep_best and (best is None or score > best[0]):
                best = (score, learner.weights(), env_steps)
                point["selected"] = 1.0
            if progress is not None:
                progress(point)
            if cfg.stop_at_success is not None and res.success >= cfg.stop_at_success:
                time_to_success = wall
                break
        if cfg.time_limit_s is not None and time.perf_counter() - t0 - eval_time >= cfg.time_limit_s:
            break
    wall = time.perf_counter() - t0 - eval_time
    return TrainResult(
        weights=best[1] if best is not None else learner.weights(), features=cfg.features, env_steps=env_steps,
        updates=learner.updates, wall_s=wall,
        env_steps_per_s=env_steps / max(wall, 1e-9), evals=evals,
        episode_reward_per_step=np.concatenate(ep_rps) if ep_rps else np.zeros(0),
        episode_success=np.concatenate(ep_succ) if ep_succ else np.zeros(0, dtype=bool),
        time_to_success_s=time_to_success, parameters=parameter_count(learner.q),
        selected_env_steps=best[2] if best is not None else None,
    )


# --------------------------------------------------------------------------- entry point (I/O)


def main(argv: list[str] | None = None) -> int:
    """Train and write a checkpoint (safetensors, float16) plus a JSON summary beside it."""
    ap = argparse.ArgumentParser(prog="python -m policy.train_ccq", description=__doc__.split("\n\n")[0])
    ap.add_argument("--features", choices=("paper", "relative"), default="paper")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint path (.safetensors)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=None, help="env steps (default: the config's)")
    ap.add_argument("--time-limit", type=float, default=None, help="seconds of training at most")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="override a CCQTrainConfig field, e.g. --set n_envs=32 --set learner.gamma=0.95")
    args = ap.parse_args(argv)
    data: dict[str, object] = {"features": args.features, "seed": args.seed}
    if args.steps is not None:
        data["total_steps"] = args.steps
    if args.time_limit is not None:
        data["time_limit_s"] = args.time_limit
    for item in args.set:
        key, _, raw = item.partition("=")
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})  # type: ignore[assignment]
        node[parts[-1]] = json.loads(raw)  # type: ignore[index]
    cfg = CCQTrainConfig.model_validate(data)

    def show(point: dict[str, float]) -> None:
        print(json.dumps({k: round(v, 4) for k, v in point.items()}), file=sys.stderr, flush=True)

    result = train(cfg, np.random.default_rng(cfg.seed), progress=show)
    save_checkpoint(result.weights, args.out, metadata={
        "features": cfg.features, "seed": str(cfg.seed), "env_steps": str(result.env_steps),
        "gamma": str(cfg.learner.gamma), "advantage_learning": str(cfg.learner.advantage_learning),
        "selected_env_steps": str(result.selected_env_steps),
        "corner_cutting": str(cfg.corner_cutting).lower()})  # the move rule it was trained under
    summary = result.summary() | {"checkpoint": str(args.out), "bytes": args.out.stat().st_size,
                                  "config": cfg.model_dump(mode="json")}
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(result.summary()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
