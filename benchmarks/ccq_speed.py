"""CCQ training speed: bjot's vectorised trainer against stable-baselines3's DQN, printed as JSON.

Both learn the same task (policy/envs.py, the same training maps and features), with the same
network (3 x 256 ReLU -> 8), optimiser (Adam), loss (MSE, no gradient clipping), discount,
reward scaling, ε schedule, target sync every 100 updates, the action mask in acting, in the
ε branch and in the TD max. SB3 runs as designed: one batch-32 update per env step at the paper's
lr 1e-4. bjot steps ENVS envs at once and runs UPDATES batch-512 updates per vector step; the
default config (1e-4:16:1) keeps the paper's lr and SB3's 32 replayed samples per env step, others
trade replayed samples for env steps and raise the lr with the batch. Both are evaluated greedily on
the same held-out tasks every `--eval-every` env steps; evaluation time is excluded from both clocks.

    python benchmarks/ccq_speed.py [--features paper|relative] [--target 0.6] [--cap 420] [--bjot LR:ENVS:UPDATES]...

Reported: wall time until held-out success >= target (or the cap, then a lower bound), env
steps per second, and bjot / SB3 ratios. SB3 is a benchmark-only extra (pip install 'bjot[bench]').
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from torch import nn
from torch.nn import functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from policy.ccq import LearnerConfig, feature_dim  # noqa: E402
from policy.envs import CCQGymEnv, MapBank  # noqa: E402
from policy.train_ccq import CCQTrainConfig, evaluate_greedy, make_eval_tasks, train  # noqa: E402


class FlatMaskedObs(gym.ObservationWrapper):
    """SB3's MlpPolicy needs a Box: pass the state only; the mask is recovered from its 8 obstacle bits."""

    def __init__(self, env: CCQGymEnv) -> None:
        super().__init__(env)
        self.observation_space = env.observation_space["observation"]

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return observation["observation"]


class ScaledReward(gym.RewardWrapper):
    """The reward in network units, as bjot's learner stores it; arrival adds γ / (1 - γ), the absorbing value."""

    def __init__(self, env: gym.Env, scale: float, gamma: float, absorbing: bool) -> None:
        super().__init__(env)
        self.scale, self.bonus = scale, (gamma / (1.0 - gamma) if absorbing else 0.0)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = self.env.step(action)
        r = reward * self.scale + (self.bonus if info.get("arrived") else 0.0)
        return obs, r, term, trunc, info


def mask_of(obs: torch.Tensor | np.ndarray, features: str) -> Any:
    """Eligible moves from the observation's obstacle bits (columns 5:13 paper, 7:15 relative)."""
    lo = 5 if features == "paper" else 7
    return obs[:, lo : lo + 8] < 0.5


class MaskedDQN(DQN):
    """SB3 DQN with CCQ's masks (acting, ε branch, TD max) and MSE loss; everything else is SB3's."""

    features = "paper"

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        obs = np.asarray(observation, dtype=np.float32).reshape(-1, feature_dim(self.features))
        mask = mask_of(obs, self.features)
        if not deterministic and np.random.rand() < self.exploration_rate:
            action = np.argmax(np.where(mask, np.random.rand(*mask.shape), -1.0), axis=1)
        else:
            with torch.no_grad():
                q = self.q_net(torch.as_tensor(obs)).numpy()
            action = np.argmax(np.where(mask, q, -np.inf), axis=1)
        return action, state

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            with torch.no_grad():
                next_q = self.q_net_target(data.next_observations)
                next_q = torch.where(mask_of(data.next_observations, self.features), next_q,
                                     torch.full_like(next_q, torch.finfo(next_q.dtype).min)).max(dim=1).values
                target = data.rewards.flatten() + (1 - data.dones.flatten()) * self.gamma * next_q
            q = torch.gather(self.q_net(data.observations), dim=1, index=data.actions.long()).flatten()
            loss = F.mse_loss(q, target)
            self.policy.optimizer.zero_grad()
            loss.backward()
            self.policy.optimizer.step()
        self._n_updates += gradient_steps


class EvalStop(BaseCallback):
    """Evaluate every `every` env steps; stop at the target success or the wall-time cap (eval time excluded)."""

    def __init__(self, tasks: Any, features: str, every: int, target: float, cap_s: float) -> None:
        super().__init__()
        self.tasks, self.features, self.every, self.target, self.cap_s = tasks, features, every, target, cap_s
        self.evals: list[dict[str, float]] = []
        self.eval_time = 0.0
        self.t0 = 0.0
        self.time_to_success: float | None = None

    def _on_training_start(self) -> None:
        self.t0 = time.perf_counter()

    def wall(self) -> float:
        return time.perf_counter() - self.t0 - self.eval_time

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            te = time.perf_counter()
            q_net = self.model.q_net  # type: ignore[attr-defined]

            def q_fn(obs: np.ndarray) -> np.ndarray:
                with torch.no_grad():
                    return q_net(torch.as_tensor(obs)).numpy()

            res = evaluate_greedy(q_fn, self.tasks, self.features)
            self.eval_time += time.perf_counter() - te
            self.evals.append({"env_steps": float(self.num_timesteps), "wall_s": self.wall(), "success": res.success,
                               "ratio_median": res.ratio_median})
            if res.success >= self.target:
                self.time_to_success = self.wall()
                return False
        return self.wall() < self.cap_s


def run_sb3(cfg: CCQTrainConfig, bank: MapBank, tasks: Any, target: float, cap_s: float,
            max_steps: int) -> dict[str, Any]:
    lc = cfg.learner
    env = ScaledReward(FlatMaskedObs(CCQGymEnv(bank, features=cfg.features, max_steps=cfg.max_steps,
                                               max_goal_distance=cfg.max_goal_distance, battery_min=cfg.battery_min)),
                       lc.reward_scale, lc.gamma, lc.absorbing_target)
    model = MaskedDQN(
        "MlpPolicy", env, learning_rate=lc.lr, buffer_size=lc.buffer_size, learning_starts=lc.learning_starts,
        batch_size=32, gamma=lc.gamma, train_freq=1, gradient_steps=1, target_update_interval=lc.target_sync,
        exploration_initial_eps=cfg.eps_start, exploration_final_eps=cfg.eps_end,
        exploration_fraction=min(1.0, cfg.eps_decay_steps / max_steps), max_grad_norm=1e9,
        policy_kwargs={"net_arch": [256, 256, 256], "activation_fn": nn.ReLU}, seed=cfg.seed, device="cpu",
        verbose=0,
    )
    model.features = cfg.features
    cb = EvalStop(tasks, cfg.features, cfg.eval_every_steps, target, cap_s)
    model.learn(total_timesteps=max_steps, callback=cb)
    wall = cb.wall()
    return {"time_to_success_s": cb.time_to_success, "wall_s": wall, "env_steps": int(model.num_timesteps),
            "env_steps_per_s": model.num_timesteps / max(wall, 1e-9), "updates": int(model._n_updates),
            "evals": cb.evals}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--features", choices=("paper", "relative"), default="paper")
    ap.add_argument("--target", type=float, default=0.6, help="held-out success rate to reach")
    ap.add_argument("--cap", type=float, default=300.0, help="wall-time cap per trainer, seconds")
    ap.add_argument("--eval-every", type=int, default=2000, help="env steps between evaluations")
    ap.add_argument("--bjot", action="append", default=None, metavar="LR:ENVS:UPDATES",
                    help="a bjot config: learning rate, envs stepped together, batch-512 updates per vector step "
                         "(repeatable; default 1e-4:16:1, the paper's lr and SB3's 32 samples per env step)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for both trainers")
    ap.add_argument("--skip-sb3", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    max_steps = 2_000_000
    base = CCQTrainConfig(features=args.features, seed=args.seed, n_maps=256, eval_every_steps=args.eval_every,
                       threads=args.threads,
                       eval_tasks=300, total_steps=max_steps, eps_decay_steps=40_000,
                       learner=LearnerConfig(lr=1e-4))
    bank = MapBank.generate(base.n_maps, seed=base.seed, kinds=base.map_kinds, sizes=base.map_sizes,
                            density=base.density)
    tasks = make_eval_tasks(base.eval_tasks, base.seed, sizes=base.eval_map_sizes, n_maps=base.eval_maps,
                            kinds=base.map_kinds, max_goal_distance=base.max_goal_distance)
    load0 = os.getloadavg()[0]
    out: dict[str, Any] = {"features": args.features, "target_success": args.target, "cap_s": args.cap,
                           "threads": args.threads, "loadavg_start": load0, "bjot": []}
    for spec in args.bjot or ["1e-4:16:1"]:
        lr_s, envs_s, upd_s = spec.split(":")
        lr, envs, upd = float(lr_s), int(envs_s), float(upd_s)
        cfg = base.model_copy(update={"stop_at_success": args.target, "time_limit_s": args.cap, "n_envs": envs,
                                      "updates_per_vector_step": upd, "learner": LearnerConfig(lr=lr)})
        bj = train(cfg, np.random.default_rng(args.seed), bank=bank)
        out["bjot"].append({
            "lr": lr, "batch": 512, "n_envs": envs, "updates_per_vector_step": upd,
            "samples_per_env_step": 512 * upd / envs, "time_to_success_s": bj.time_to_success_s,
            "wall_s": bj.wall_s, "env_steps": bj.env_steps, "env_steps_per_s": bj.env_steps_per_s,
            "updates": bj.updates, "success_curve": [[e["env_steps"], round(e["success"], 3)] for e in bj.evals],
        })
    if not args.skip_sb3:
        sb3 = run_sb3(base, bank, tasks, args.target, args.cap, max_steps)
        sb3.update({"lr": 1e-4, "batch": 32, "samples_per_env_step": 32.0})
        sb3["success_curve"] = [[e["env_steps"], round(e["success"], 3)] for e in sb3.pop("evals")]
        out["sb3"] = sb3
        for b in out["bjot"]:
            b["env_steps_per_s_ratio"] = b["env_steps_per_s"] / sb3["env_steps_per_s"]
            if b["time_to_success_s"] is None:
                continue
            if sb3["time_to_success_s"] is not None:
                b["time_to_success_ratio"] = sb3["time_to_success_s"] / b["time_to_success_s"]
            else:  # SB3 hit the cap: its time to success is at least the cap
                b["time_to_success_ratio_at_least"] = sb3["wall_s"] / b["time_to_success_s"]
    out["loadavg_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
