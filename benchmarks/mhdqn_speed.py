"""Time to MHDQN's reward plateau for 6 robots / 48 victims / 6 stations (issue 4, part 4).

    .venv/bin/python benchmarks/mhdqn_speed.py [--dqn] [--head-update sequential] [--train-ratio R]
        [--n-envs B] [--mask none|explore|full] [--threads T] [--total N] [--seed S] [--json PATH]

Prints the training throughput (env steps/s, robot decisions/s, updates/s), the plateau of the
average reward per agent (smoothed over 100 episodes; the first episode from which it stays
within max(1, 5 % of the rise) of its final value) and the wall time to it, plus the greedy
(ε = 0) reward of the trained net and the heuristic reference (nearest feasible victim, else
nearest station) in the same env.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common.world import generate_map, place_pois  # noqa: E402
from edge.allocation.env import AllocationEnv, EnvConfig  # noqa: E402
from edge.allocation.mhdqn import MHDQNTrainConfig, Trainer, plateau  # noqa: E402


def heuristic_reward(env: AllocationEnv) -> float:
    """Average reward per agent per step of nearest-feasible-victim-else-nearest-station."""
    env.reset()
    v = env.n_victims
    done = np.zeros(env.n_envs, dtype=bool)
    out = np.zeros(env.n_envs)
    for _ in range(env.max_steps):
        for r in range(env.n_robots):
            m = env.action_mask_robot(r)
            d = env.cur_dist[:, r]
            vic = m.copy()
            vic[:, v:] = False
            vic[:, :v] &= ~env.visited
            st = m.copy()
            st[:, :v] = False
            a = np.where(vic.any(1), np.where(vic, d, np.inf).argmin(1), np.where(st, d, np.inf).argmin(1))
            env.step_robot(r, a)
        _, _, info = env.end_step()
        if "done_envs" in info:
            fresh = ~done[info["done_envs"]]
            out[info["done_envs"][fresh]] = info["episode_reward"][fresh]
            done[info["done_envs"]] = True
        if done.all():
            break
    return float(out.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=6)
    ap.add_argument("--victims", type=int, default=48)
    ap.add_argument("--stations", type=int, default=6)
    ap.add_argument("--dqn", action="store_true", help="the single-head DQN baseline instead")
    ap.add_argument("--head-update", default="fused", choices=["fused", "sequential"])
    ap.add_argument("--train-ratio", type=float, default=MHDQNTrainConfig.train_ratio)
    ap.add_argument("--n-envs", type=int, default=MHDQNTrainConfig.n_envs)
    ap.add_argument("--mask", default=MHDQNTrainConfig.mask, choices=["none", "explore", "full"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--total", type=int, default=MHDQNTrainConfig.total_steps, help="robot decisions")
    ap.add_argument("--eps-decay", type=int, default=MHDQNTrainConfig.eps_decay_steps)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, help="also write the result here")
    args = ap.parse_args()

    world = place_pois(generate_map("rubble", 48, args.seed), args.victims, args.stations, args.robots, args.seed)
    cfg = MHDQNTrainConfig(head_update=args.head_update, train_ratio=args.train_ratio, n_envs=args.n_envs,
                      mask=args.mask, threads=args.threads, total_steps=args.total, eps_decay_steps=args.eps_decay)
    env = AllocationEnv(world.victims, world.stations, args.robots, n_envs=cfg.n_envs,
                        config=EnvConfig(b_re=0.2, rescue="uniform"), extent=(48, 48), seed=args.seed)
    trainer = Trainer(env, multi_head=not args.dqn, config=cfg, seed=args.seed)
    t0 = time.perf_counter()
    res = trainer.train()
    wall = time.perf_counter() - t0
    pl = plateau(res.history, window=100)
    ref_env = AllocationEnv(world.victims, world.stations, args.robots, n_envs=64,
                            config=EnvConfig(b_re=0.2, rescue="uniform"), extent=(48, 48), seed=99)
    out = {
        "algorithm": "dqn" if args.dqn else "mhdqn",
        "robots": args.robots, "victims": args.victims, "stations": args.stations,
        "wall_s": round(wall, 2),
        "env_steps": res.env_steps, "decisions": trainer.decisions, "updates": res.updates,
        "episodes": len(res.history),
        "env_steps_per_s": round(res.env_steps / wall, 1),
        "decisions_per_s": round(trainer.decisions / wall, 1),
        "updates_per_s": round(res.updates / wall, 1),
        "plateau_reward": round(pl["final"], 2),
        "time_to_plateau_s": round(pl["wall_s"], 2),
        "plateau_episode": int(pl["episode"]),
        "greedy_reward": round(trainer.greedy_reward(32), 2),
        "heuristic_reward": round(heuristic_reward(ref_env), 2),
        "config": asdict(cfg),
    }
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
