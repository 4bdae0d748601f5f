"""MHDQN (paper §III-B, Algorithm 2) and the single-head DQN baseline, trained vectorised.

Network: a shared trunk of three 256-unit ReLU layers. MHDQN puts one output layer of size
m = V + S per robot on it; robot i's Q-values come from head i applied to robot i's own state.
The DQN baseline (paper §IV-A) has one output layer of size m × N_r over one team state; slice i
is robot i's Q-values, trained as one agent on the team reward (the mean of the robots' rewards).

Training (Algorithm 2): ε-greedy from 0.9 to 0.01 over 100k robot decisions, replay (preallocated
numpy ring buffers) starting once it holds 10 × batch transitions, Adam lr 1e-4, batch 32 per
head, MSE on the TD error against a target network synced every 100 updates. The robots act in
turn, each on the state the previous robots left; a robot's transition ends at its next turn.

- ``head_update="sequential"``: exactly Algorithm 2: per training step, for each robot i one
  batch of its transitions, one Adam step on the trunk and head i (the trunk moves N_r times,
  each head once).
- ``head_update="fused"`` (default, faster): the same N_r batches and per-head MSE losses,
  summed into one backward pass and one Adam step: every head gets its own gradient once and the
  trunk the sum of the N_r gradients.

Speed: `n_envs` episodes stepped together (numpy), one forward pass for all heads per training
step, `train_ratio` training steps per env step. Choices beyond the paper (reward scale, the
value of a finished mission, action masks in training, tie-break and polish in the rollout) are
`MHDQNTrainConfig` / `DQNAllocator` fields, listed with their reasons in docs/allocation.md.

The greedy rollout of the trained net gives each robot's task sequence; it masks only the
actions the paper's rules reject (−100, stay) or that cannot do any work (a victim already
visited, a no-op station with a full battery). Victims the policy leaves are handed to the greedy
allocator from the robots' final states (`repair`) and recorded in `Allocation.info`.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from edge.allocation.base import Allocation, AllocationProblem, sequence_cost, unreachable_victims
from edge.allocation.env import REWARD_STATION, AllocationEnv, EnvConfig
from edge.allocation.greedy import GreedyAllocator
from edge.allocation.nn2opt import search_from, two_opt
from edge.allocation.routes import RouteContext


@dataclass
class MHDQNTrainConfig:
    lr: float = 1e-4
    batch_size: int = 32  # per head
    gamma: float = 0.9
    reward_scale: float = 0.01  # the net learns Q × this (rewards stay the paper's; only the units change)
    #: Value of the state where every victim is visited: "continuing" = +10 per step at a station forever,
    #: 10 / (1 − γ) (finishing then costs no future reward); "zero" = the classic episodic 0.
    terminal_value: str = "continuing"
    #: Action masking in training: "none" (the paper: ε-greedy over every target, −100 teaches the rules),
    #: "explore" (random actions only among the targets the energy rules accept), "full" (also the greedy
    #: choice and the TD target's max over accepted targets only, as CCQ does with its moves).
    mask: str = "full"
    mask_visited: bool = True  # with a mask, also leave out victims already visited (−20, no work)
    eps_start: float = 0.9
    eps_end: float = 0.01
    eps_decay_steps: int = 100_000  # robot decisions (Algorithm 2's inner step: one robot, one action)
    learning_starts_factor: int = 10  # replay must hold this × batch_size transitions
    target_sync: int = 100  # updates between target-network syncs
    buffer_size: int = 20_000  # transitions per robot
    hidden: int = 256
    n_envs: int = 16
    train_ratio: float = 0.25  # training steps per env step (Algorithm 2 literally: 1; 0.25 = 4 steps per update)
    head_update: str = "fused"  # "fused" or "sequential" (Algorithm 2 literally)
    total_steps: int = 120_000  # robot decisions (env steps × N)
    time_budget_s: float | None = None  # wall-clock cap only (a safety net): hitting it is reported, see TrainResult
    threads: int = 1  # 1 is much faster than 2 when the 2 cores are shared
    fused_adam: bool = True


# --------------------------------------------------------------------------- networks


class QNet(nn.Module):
    """Shared 3×hidden trunk; `multi_head`: one Linear(hidden, m) per robot, else one Linear(hidden, m × N)."""

    def __init__(self, obs_dim: int, n_actions: int, n_robots: int, multi_head: bool, hidden: int = 256) -> None:
        super().__init__()
        self.multi_head, self.n_actions, self.n_robots = multi_head, n_actions, n_robots
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
        )
        self._stack_cache: tuple[tuple[int, ...], torch.Tensor, torch.Tensor] | None = None
        if multi_head:
            self.heads = nn.ModuleList(nn.Linear(hidden, n_actions) for _ in range(n_robots))
        else:
            self.out = nn.Linear(hidden, n_actions * n_robots)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Multi-head: x (..., N, d) → (..., N, m), head i on x[..., i, :]. Single: x (..., d) → (..., N, m)."""
        h = self.trunk(x)
        if not self.multi_head:
            return self.out(h).reshape(*h.shape[:-1], self.n_robots, self.n_actions)
        w, b = self._stacked_heads()
        return torch.einsum("...nk,nmk->...nm", h, w) + b

    def _stacked_heads(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every head's weights (N, m, H) and biases (N, m). Without gradients (acting, rollouts, the target net)
        the stack is kept until a head changes: at 128 robots and 512 targets it copies 67 MB, 18 ms a call,
        which made up 40 % of an allocation."""
        if torch.is_grad_enabled():
            return (torch.stack([hd.weight for hd in self.heads]),  # (N, m, H)
                    torch.stack([hd.bias for hd in self.heads]))  # (N, m)
        versions = tuple(p._version for hd in self.heads for p in (hd.weight, hd.bias))
        if self._stack_cache is None or self._stack_cache[0] != versions:
            with torch.inference_mode(False), torch.no_grad():  # ordinary tensors, usable in and out of inference
                self._stack_cache = (versions, torch.stack([hd.weight for hd in self.heads]),
                                     torch.stack([hd.bias for hd in self.heads]))
        return self._stack_cache[1], self._stack_cache[2]

    def head(self, x: torch.Tensor, robot: int) -> torch.Tensor:
        """Head `robot` only (multi-head): x (..., d) → (..., m)."""
        return self.heads[robot](self.trunk(x))


# --------------------------------------------------------------------------- replay


class Replay:
    """Preallocated ring buffer of (s, a, r, s', terminal); `per_robot` stores N slots per step."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], n_robots: int, team: bool,
                 n_actions: int = 0) -> None:
        self.capacity, self.team = capacity, team
        self.next_mask = np.ones((capacity, n_robots, n_actions), dtype=bool) if n_actions else None
        self.obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((capacity, n_robots), dtype=np.int64)
        self.rewards = np.zeros((capacity,) if team else (capacity, n_robots), dtype=np.float32)
        self.terminal = np.zeros(capacity, dtype=np.float32)
        self.size = 0
        self.ptr = 0

    def add(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray,
            terminal: np.ndarray, next_mask: np.ndarray | None = None) -> None:
        k = len(obs)
        idx = (self.ptr + np.arange(k)) % self.capacity
        if self.next_mask is not None and next_mask is not None:
            self.next_mask[idx] = next_mask
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.terminal[idx] = next_obs, terminal
        self.ptr = int((self.ptr + k) % self.capacity)
        self.size = min(self.capacity, self.size + k)


# --------------------------------------------------------------------------- trainer


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with `n` intra-op torch threads, then restore the caller's setting.

    A fixed count keeps the float reductions (and so the trained net) the same whatever else the process
    set, and one thread is the fastest on the shared 2 cores."""
    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


@dataclass
class TrainResult:
    history: list[dict[str, float]] = field(default_factory=list)  # one row per finished episode
    env_steps: int = 0
    updates: int = 0
    wall_s: float = 0.0
    steps_budget: int = 0  # robot decisions asked for in this call
    steps_done: int = 0  # robot decisions made in this call (≥ the budget by < one vector step, unless capped)
    cap_s: float | None = None  # the wall-clock cap this call ran under
    cap_hit: bool = False  # True: the cap stopped training before the budget, so the result depends on speed
    cap_reason: str = ""


class Trainer:
    """Trains MHDQN (`multi_head=True`) or the single-head DQN on an `AllocationEnv`."""

    def __init__(self, env: AllocationEnv, multi_head: bool = True, config: MHDQNTrainConfig | None = None,
                 seed: int = 0) -> None:
        self.env, self.multi_head = env, multi_head
        self.cfg = config or MHDQNTrainConfig()
        if self.cfg.head_update not in ("fused", "sequential"):
            raise ValueError(f"head_update must be 'fused' or 'sequential', not {self.cfg.head_update!r}")
        self.threads = max(1, min(2, self.cfg.threads))
        self.rng = np.random.default_rng([seed, 77])
        n, m = env.n_robots, env.n_actions
        obs_dim = env.obs_dim if multi_head else env.joint_obs_dim
        # The initial weights come from `seed` alone; fork_rng leaves the caller's global torch RNG untouched.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.q = QNet(obs_dim, m, n, multi_head, self.cfg.hidden)
        self.target = copy.deepcopy(self.q)
        self.opt = self._optimizer()
        shape = (n, env.obs_dim) if multi_head else (env.joint_obs_dim,)
        if self.cfg.mask not in ("none", "explore", "full"):
            raise ValueError(f"mask must be 'none', 'explore' or 'full', not {self.cfg.mask!r}")
        self.replay = Replay(self.cfg.buffer_size, shape, n, team=not multi_head,
                             n_actions=m if self.cfg.mask == "full" else 0)
        self.env_steps = 0
        self.updates = 0
        self.episodes = 0

    @property
    def decisions(self) -> int:
        """Robot decisions so far (env steps × robots): the unit of ε decay and of `total_steps`."""
        return self.env_steps * self.env.n_robots

    def _optimizer(self) -> torch.optim.Optimizer:
        try:
            return torch.optim.Adam(self.q.parameters(), lr=self.cfg.lr, fused=self.cfg.fused_adam)
        except (RuntimeError, TypeError):  # fused Adam not available on this build
            return torch.optim.Adam(self.q.parameters(), lr=self.cfg.lr)

    def reset_for(self, env: AllocationEnv, eps_start: float | None = None) -> None:
        """Continue training the same weights on another env of the same shape (further training)."""
        if (env.obs_dim, env.n_actions, env.n_robots) != (self.env.obs_dim, self.env.n_actions, self.env.n_robots):
            raise ValueError("further training needs an env of the same shape")
        self.env = env
        shape = self.replay.obs.shape[1:]
        self.replay = Replay(self.cfg.buffer_size, shape, env.n_robots, team=not self.multi_head,
                             n_actions=env.n_actions if self.cfg.mask == "full" else 0)
        self.env_steps = 0
        if eps_start is not None:
            self.cfg = replace(self.cfg, eps_start=eps_start)

    # -- acting
    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.decisions / max(1, c.eps_decay_steps))
        return c.eps_start + (c.eps_end - c.eps_start) * frac

    def _state(self) -> np.ndarray:
        return self.env.obs() if self.multi_head else self.env.joint_obs()

    @torch.inference_mode()
    def q_values(self, state: np.ndarray) -> np.ndarray:
        """(B, N, m) Q-values for a batch of states, all heads in one forward pass."""
        return self.q(torch.from_numpy(np.ascontiguousarray(state))).numpy()

    def masks(self) -> np.ndarray | None:
        """(B, N, m) accepted targets under `cfg.mask`, or None when training unmasked."""
        if self.cfg.mask == "none":
            return None
        m = self.env.action_masks()
        if self.cfg.mask_visited:
            m[:, :, : self.env.n_victims] &= ~self.env.visited[:, None, :]
        m[~m.any(axis=-1)] = True  # a stranded robot: every action is "allowed" (and gives −100)
        return m

    def act(self, state: np.ndarray, eps: float, mask: np.ndarray | None = None) -> np.ndarray:
        q = self.q_values(state)
        if mask is not None and self.cfg.mask == "full":
            q = np.where(mask, q, -np.inf)
        actions = q.argmax(axis=-1)
        explore = self.rng.random(actions.shape) < eps
        if explore.any():
            if mask is None:
                actions[explore] = self.rng.integers(0, self.env.n_actions, size=int(explore.sum()))
            else:
                scores = self.rng.random(mask.shape) * mask
                actions[explore] = scores.argmax(axis=-1)[explore]
        return actions

    def _next_max(self, values: torch.Tensor, idx: np.ndarray, robots: np.ndarray | int | None) -> torch.Tensor:
        """max over actions of target-net values, over accepted targets only with `mask="full"`."""
        if self.replay.next_mask is None:
            return values.max(-1).values
        nm = self.replay.next_mask[idx] if robots is None else self.replay.next_mask[idx, robots]
        return values.masked_fill(~torch.from_numpy(np.ascontiguousarray(nm)), -1e9).max(-1).values

    # -- learning
    def _sample(self, k: int, per_robot: bool) -> np.ndarray:
        n = self.env.n_robots
        return self.rng.integers(0, self.replay.size, size=(n, k) if per_robot else k)

    def _bootstrap(self, next_max: torch.Tensor, terminal: torch.Tensor) -> torch.Tensor:
        """max_a T(s', a), or the value of a finished episode where every victim is visited."""
        if self.cfg.terminal_value == "zero":
            done = 0.0
        else:  # continuing: nothing is left but +10 per step at a station, forever
            done = self.cfg.reward_scale * REWARD_STATION / (1.0 - self.cfg.gamma)
        return torch.where(terminal > 0.5, torch.full_like(next_max, done), next_max)

    def _td_fused(self) -> float:
        rp, b, n = self.replay, self.cfg.batch_size, self.env.n_robots
        idx = self._sample(b, per_robot=True)  # (N, B)
        ar = np.arange(n)[:, None]
        obs = torch.from_numpy(rp.obs[idx, ar])  # (N, B, d)
        nxt = torch.from_numpy(rp.next_obs[idx, ar])
        act = torch.from_numpy(rp.actions[idx, ar])  # (N, B)
        rew = torch.from_numpy(rp.rewards[idx, ar])
        term = torch.from_numpy(rp.terminal[idx])
        # (B, N, d): column i holds robot i's batch, which QNet sends through head i.
        q = self.q(obs.transpose(0, 1))  # (B, N, m)
        with torch.no_grad():
            t_vals = self.target(nxt.transpose(0, 1))  # (B, N, m)
            t_max = self._next_max(t_vals, idx.T, np.arange(n)[None, :])  # (B, N)
        q_sa = q.gather(-1, act.transpose(0, 1).unsqueeze(-1)).squeeze(-1)  # (B, N)
        y = rew.transpose(0, 1) + self.cfg.gamma * self._bootstrap(t_max, term.transpose(0, 1))
        loss = ((q_sa - y) ** 2).mean(dim=0).sum()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())

    def _td_sequential(self) -> float:
        rp, b, total = self.replay, self.cfg.batch_size, 0.0
        for i in range(self.env.n_robots):
            idx = self._sample(b, per_robot=False)
            obs = torch.from_numpy(rp.obs[idx, i])
            nxt = torch.from_numpy(rp.next_obs[idx, i])
            act = torch.from_numpy(rp.actions[idx, i])
            q_sa = self.q.head(obs, i).gather(-1, act[:, None]).squeeze(-1)
            with torch.no_grad():
                t_max = self._next_max(self.target.head(nxt, i), idx, i)
                y = torch.from_numpy(rp.rewards[idx, i]) + self.cfg.gamma * self._bootstrap(
                    t_max, torch.from_numpy(rp.terminal[idx]))
            loss = ((q_sa - y) ** 2).mean()
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            total += float(loss.detach())
        return total

    def _td_team(self) -> float:
        rp, b = self.replay, self.cfg.batch_size
        idx = self._sample(b, per_robot=False)
        obs, nxt = torch.from_numpy(rp.obs[idx]), torch.from_numpy(rp.next_obs[idx])
        act = torch.from_numpy(rp.actions[idx])  # (B, N)
        q_sa = self.q(obs).gather(-1, act.unsqueeze(-1)).squeeze(-1)  # (B, N)
        with torch.no_grad():
            nxt_max = self._next_max(self.target(nxt), idx, None)  # (B, N)
            y = torch.from_numpy(rp.rewards[idx])[:, None] + self.cfg.gamma * self._bootstrap(
                nxt_max, torch.from_numpy(rp.terminal[idx])[:, None])
        loss = ((q_sa - y) ** 2).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())

    def update(self) -> float:
        if not self.multi_head:
            loss = self._td_team()
        elif self.cfg.head_update == "sequential":
            loss = self._td_sequential()
        else:
            loss = self._td_fused()
        self.updates += 1
        if self.updates % self.cfg.target_sync == 0:
            self.target.load_state_dict(self.q.state_dict())
        return loss

    def _robot_mask(self, robot: int, env: AllocationEnv | None = None) -> np.ndarray | None:
        env = env or self.env
        if self.cfg.mask == "none":
            return None
        m = env.action_mask_robot(robot)
        if self.cfg.mask_visited:
            m[:, : env.n_victims] &= ~env.visited
        m[~m.any(axis=-1)] = True
        return m

    @torch.inference_mode()
    def _turns(self, eps: float, env: AllocationEnv | None = None
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """Every robot acts once in every env, in index order; returns each robot's state and mask at its
        turn, the actions and the rewards, all (B, N, ...)."""
        env = env or self.env
        b, n = env.n_envs, env.n_robots
        obs = np.empty((b, n, env.obs_dim), dtype=np.float32)
        masks = None if self.cfg.mask == "none" else np.empty((b, n, env.n_actions), dtype=bool)
        actions = np.empty((b, n), dtype=np.int64)
        rewards = np.empty((b, n))
        for i in range(n):
            o = env.obs_robot(i)
            m = self._robot_mask(i, env)
            q = self.q.head(torch.from_numpy(o), i).numpy()
            if m is not None and self.cfg.mask == "full":
                q = np.where(m, q, -np.inf)
            a = q.argmax(axis=-1)
            explore = self.rng.random(b) < eps
            if explore.any():
                if m is None:
                    a[explore] = self.rng.integers(0, env.n_actions, size=int(explore.sum()))
                else:
                    a[explore] = (self.rng.random(m.shape) * m).argmax(axis=-1)[explore]
            obs[:, i] = o
            if masks is not None:
                masks[:, i] = m
            actions[:, i] = a
            rewards[:, i] = env.step_robot(i, a)
        return obs, masks, actions, rewards

    def train(self, total_steps: int | None = None, time_budget_s: float | None = None,
              callback: Callable[[dict[str, float]], None] | None = None) -> TrainResult:
        """Run `total_steps` robot decisions; one history row per finished episode.

        The result depends only on the seed and the step counts. `time_budget_s` is a wall-clock cap:
        when it stops training early, `cap_hit` is set (and the result then depends on the machine's speed)."""
        with torch_threads(self.threads):
            return self._train(total_steps, time_budget_s, callback)

    def _train(self, total_steps: int | None, time_budget_s: float | None,
               callback: Callable[[dict[str, float]], None] | None) -> TrainResult:
        c, env = self.cfg, self.env
        total_steps = c.total_steps if total_steps is None else total_steps
        budget = c.time_budget_s if time_budget_s is None else time_budget_s
        result = TrainResult(steps_budget=int(total_steps), cap_s=budget)
        start = time.perf_counter()
        first = self.decisions
        learn_after = c.learning_starts_factor * c.batch_size
        credit = 0.0
        target = self.decisions + total_steps
        pending: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # (s, a, r, valid)
        state, mask = self._state(), self.masks()
        while self.decisions < target:
            eps = self.epsilon()
            if self.multi_head:
                # Algorithm 2: the robots act in turn, each on the state the previous ones left.
                turn_obs, turn_mask, actions, rewards = self._turns(eps)
                if pending is not None and pending[3].any():  # robot i's last transition ends at its turn now
                    v = pending[3]
                    self.replay.add(pending[0][v], pending[1][v], pending[2][v], turn_obs[v],
                                    np.zeros(int(v.sum())), None if turn_mask is None else turn_mask[v])
                term, trunc, info = env.end_step()
                valid = np.ones(env.n_envs, dtype=bool)
                scaled = rewards * c.reward_scale
                if "done_envs" in info:
                    d = info["done_envs"]
                    final_mask = self.masks()
                    self.replay.add(turn_obs[d], actions[d], scaled[d], env.obs()[d], term[d],
                                    None if final_mask is None else final_mask[d])
                    valid[d] = False
                    env.reset(d)
                pending = (turn_obs, actions, scaled, valid)
            else:
                # The single-head DQN is one agent: one joint action from the team state per step.
                actions = self.act(state, eps, mask)
                rewards, term, trunc, info = env.step(actions)
                nxt, mask = self._state(), self.masks()
                self.replay.add(state, actions, rewards.mean(axis=1) * c.reward_scale, nxt, term, mask)
                if "done_envs" in info:
                    env.reset(info["done_envs"])
                    nxt, mask = self._state(), self.masks()
                state = nxt
            self.env_steps += env.n_envs
            if "done_envs" in info:
                wall = time.perf_counter() - start
                for r, k in zip(info["episode_reward"], info["episode_rescued"], strict=True):
                    self.episodes += 1
                    row = {"episode": self.episodes, "env_steps": self.env_steps, "decisions": self.decisions,
                           "wall_s": wall, "reward": float(r), "rescued": int(k), "epsilon": eps}
                    result.history.append(row)
                    if callback:
                        callback(row)
            if self.replay.size >= learn_after:
                credit += c.train_ratio * env.n_envs
                while credit >= 1.0:
                    self.update()
                    credit -= 1.0
            if budget is not None and self.decisions < target and time.perf_counter() - start >= budget:
                result.cap_hit = True
                result.cap_reason = (f"wall-clock cap of {budget:g} s hit after {self.decisions - first} of "
                                     f"{total_steps} robot decisions")
                break
        result.env_steps, result.updates = self.env_steps, self.updates
        result.steps_done = self.decisions - first
        result.wall_s = time.perf_counter() - start
        return result

    @torch.inference_mode()
    def greedy_reward(self, episodes: int = 16, seed: int = 1) -> float:
        """Average reward per agent per step of greedy (ε = 0) episodes on fresh random starts."""
        env = self.env
        probe = AllocationEnv(env.victims, env.stations, env.n_robots, n_envs=episodes, config=env.config,
                              cost=env.cost, extent=tuple(env.extent), rescue_costs=env.budget,
                              start_pool=getattr(env, "start_pool", None), seed=seed)
        done = np.zeros(episodes, dtype=bool)
        out = np.zeros(episodes)
        for _ in range(probe.max_steps):
            if self.multi_head:
                self._turns(0.0, probe)
                _, _, info = probe.end_step()
            else:
                m = None
                if self.cfg.mask != "none":
                    m = probe.action_masks()
                    if self.cfg.mask_visited:
                        m[:, :, : probe.n_victims] &= ~probe.visited[:, None, :]
                    m[~m.any(axis=-1)] = True
                q = self.q_values(probe.joint_obs())
                if m is not None and self.cfg.mask == "full":
                    q = np.where(m, q, -np.inf)
                _, _, _, info = probe.step(q.argmax(-1))
            if "done_envs" in info:
                fresh = ~done[info["done_envs"]]
                out[info["done_envs"][fresh]] = info["episode_reward"][fresh]
                done[info["done_envs"]] = True
            if done.all():
                break
        return float(out.mean())


# --------------------------------------------------------------------------- plateau


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return values
    c = np.cumsum(np.insert(values, 0, 0.0))
    out = np.empty(len(values))
    for i in range(len(values)):
        lo = max(0, i + 1 - window)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def plateau(history: list[dict[str, float]], window: int = 200, tol: float = 0.05) -> dict[str, float]:
    """The smoothed reward's final value and the first episode/time from which it stays within
    `tol` × (final − first) of it (or within 1 reward unit if the curve is flat)."""
    if not history:
        return {"final": math.nan, "episode": math.nan, "wall_s": math.nan, "env_steps": math.nan}
    r = smooth(np.array([h["reward"] for h in history]), window)
    final = float(np.mean(r[-max(1, window // 2):]))
    band = max(1.0, tol * abs(final - float(r[0])))
    outside = np.flatnonzero(np.abs(r - final) > band)
    i = int(outside[-1] + 1) if outside.size else 0
    i = min(i, len(history) - 1)
    return {"final": final, "episode": float(history[i]["episode"]), "wall_s": float(history[i]["wall_s"]),
            "env_steps": float(history[i]["env_steps"])}


# --------------------------------------------------------------------------- rollout


def rollout(trainer: Trainer, problem: AllocationProblem, repair: bool = True,
            max_steps: int | None = None, tie_tolerance: float = 0.0) -> Allocation:
    """Greedy rollout of the trained net from the problem's real robot states → task sequences.

    `tie_tolerance` (reward units): targets whose Q-value is within it of the best count as ties,
    broken by the shorter travel (the paper's reward does not tell victims apart by distance).
    """
    env0 = trainer.env
    n, v = problem.n_robots, problem.n_victims
    cfg = replace(env0.config, b_re=problem.b_re, rescue="budget")
    env = AllocationEnv(problem.victims, problem.stations, n, n_envs=1, config=cfg, cost=problem.cost,
                        extent=tuple(env0.extent), rescue_costs=problem.rescue_vector()[:v],
                        start_pool=problem.robot_positions, seed=0)
    rows = problem.distances()[problem.n_targets:]
    env.set_state(0, problem.robot_positions, problem.robot_energy, problem.visited, dist_rows=rows)
    reasons = unreachable_victims(problem)
    seqs: list[list[int]] = [[] for _ in range(n)]
    active = np.ones(n, dtype=bool)
    wanted = ~problem.visited.copy()
    for i in reasons:
        wanted[i] = False
    limit = max_steps or (3 * (v + problem.n_stations) + 4 * n)
    picks = masked = 0
    for _ in range(limit):
        if not (wanted & ~env.visited[0]).any() or not active.any():
            break
        for r in range(n):
            if not active[r] or not (wanted & ~env.visited[0]).any():
                continue
            state = env.obs() if trainer.multi_head else env.joint_obs()
            q = trainer.q_values(state)[0, r]
            mask = env.action_masks()[0, r]
            mask[:v] &= ~env.visited[0]
            noop = env.is_station & (env.cur_dist[0, r] <= 0.0) & (env.energy[0, r] >= env.full - 1e-9)
            mask &= ~noop
            if not mask.any():
                active[r] = False
                continue
            best = int(np.argmax(q))
            qm = np.where(mask, q, -np.inf)
            a = int(np.argmax(qm))
            if tie_tolerance > 0.0:
                ties = qm >= qm[a] - tie_tolerance * trainer.cfg.reward_scale
                a = int(np.argmin(np.where(ties, env.cur_dist[0, r], np.inf)))
            picks += 1
            masked += int(best != a)
            env.step_robot(r, np.array([a]), envs=np.array([0]))
            seqs[r].append(a)
    # Stations after a robot's last victim do no work: drop them.
    for s in seqs:
        while s and s[-1] >= v:
            s.pop()
    info: dict[str, Any] = {"policy_picks": picks, "masked_picks": masked, "repaired": 0}
    left = wanted & ~env.visited[0]
    unassigned = dict(reasons)
    if left.any():
        if repair:
            energies, positions = _replay_states(problem, seqs)
            sub = replace(problem, robot_positions=positions, robot_energy=energies,
                          visited=~left, robot_ids=None)
            sub._dist = None
            extra = GreedyAllocator().allocate(sub)
            for r in range(n):
                seqs[r].extend(extra.sequences[r])
            info["repaired"] = int(left.sum()) - len(extra.unassigned)
            unassigned.update(extra.reasons)
        else:
            for i in np.flatnonzero(left):
                unassigned[int(i)] = f"victim {int(i)}: the policy did not assign it within {limit} steps"
    return Allocation(
        algorithm="mhdqn" if trainer.multi_head else "dqn",
        sequences=seqs,
        estimated_cost=[sequence_cost(problem, r, s) for r, s in enumerate(seqs)],
        unassigned=sorted(unassigned),
        reasons=unassigned,
        info=info,
    )


def _replay_states(problem: AllocationProblem, seqs: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's battery and position after its sequence."""
    targets = problem.targets()
    dist = problem.distances()
    energies = problem.robot_energy.copy()
    positions = problem.robot_positions.copy()
    for r, seq in enumerate(seqs):
        row, e = problem.robot_row(r), float(energies[r])
        for t in seq:
            e = problem.full_energy if problem.is_station(t) else e - float(dist[row, t]) - problem.rescue_of(t)
            row = t
        energies[r] = e
        if seq:
            positions[r] = targets[seq[-1]]
    return energies, positions


def polish_routes(problem: AllocationProblem, alloc: Allocation, time_limit_s: float = 5.0) -> Allocation:
    """2-opt each robot's victim order (stations re-inserted), in place; keeps a route if 2-opt cannot help."""
    ctx, v = RouteContext(problem), problem.n_victims
    start = time.perf_counter()
    hit = [False]

    def timed_out() -> bool:
        # 2-opt ends by itself (strict improvements only); the time limit is a safety net, reported if it acts.
        hit[0] = hit[0] or time.perf_counter() - start > time_limit_s
        return hit[0]

    for r, seq in enumerate(alloc.sequences):
        order = [t for t in seq if t < v]
        orders, costs = [order], [ctx.route_cost(r, order)]
        if not math.isfinite(costs[0]):
            continue
        # _two_opt works on lists indexed by robot; give it a one-robot view.
        view_o = {r: orders[0]}
        view_c = {r: costs[0]}
        two_opt(ctx, r, view_o, view_c, timed_out)
        out = ctx.with_stations(r, view_o[r])
        if out is not None and out[1] < alloc.estimated_cost[r] - 1e-9:
            alloc.sequences[r], alloc.estimated_cost[r] = out[0], out[1]
    alloc.info["polished"] = True
    alloc.info["polish_cap_hit"] = hit[0]
    return alloc


def improve_by_local_search(problem: AllocationProblem, alloc: Allocation, time_limit_s: float = 10.0) -> Allocation:
    """nn2opt's local search (2-opt and relocations, stations re-inserted) started from `alloc`, in place."""
    ctx, v = RouteContext(problem), problem.n_victims
    if not all(math.isfinite(ctx.route_cost(r, [t for t in seq if t < v])) for r, seq in enumerate(alloc.sequences)):
        alloc.info["local_search"] = "skipped: the policy's plan breaks the energy rules"
        return alloc
    start = time.perf_counter()
    alloc.sequences, alloc.estimated_cost, passes = search_from(ctx, alloc.sequences, deadline=start + time_limit_s)
    took = time.perf_counter() - start
    alloc.info["local_search"] = {"passes": passes, "seconds": round(took, 3)}
    alloc.info["polish_cap_hit"] = took > time_limit_s  # stopped by the clock: the plan depends on speed
    return alloc


# --------------------------------------------------------------------------- allocator


@dataclass
class DQNAllocator:
    """MHDQN (`multi_head=True`, registry "mhdqn") or the single-head DQN ("dqn") behind `Allocator`.

    `allocate` trains on the problem's victims/stations/cost (random robot starts, full batteries)
    for `pretrain_steps` robot decisions (default `config.total_steps`), then rolls out greedily from
    the real robot states. With `warm_start`, a later call on a problem of the same shape continues
    from the previous weights (further training, e.g. on a path-length cost) for `fine_tune_steps`.
    Every budget is a step count, so a seed gives the same plan on an idle or a loaded machine;
    `train_seconds` only caps the wall time, and `info["training"]` says whether it cut training short.
    """

    multi_head: bool = True
    config: MHDQNTrainConfig = field(default_factory=MHDQNTrainConfig)
    extent: tuple[float, float] | None = None
    rescue: str = "budget"
    observe_travel: bool = False
    repair: bool = True
    #: Reorder each robot's victims by 2-opt (stations re-inserted) after the rollout; the assignment of
    #: victims to robots stays the policy's. The raw rollout's cost is kept in info["raw_cost"].
    polish: bool = True
    tie_tolerance: float = 10.0  # see `rollout`; 0 = the plain argmax
    #: Pre-training budget in robot decisions (the AP's `allocation.pretrain_steps`); None = `config.total_steps`.
    #: ε decays over the same fraction of it as in `config` (the paper: 100k of 120k), so the schedule is in steps.
    pretrain_steps: int | None = None
    #: Wall-clock cap on each training, pre-training and further training (the AP's `pretrain_seconds`). A safety
    #: net only: when it stops training early, info["training"]["cap_hit"] is True and the plan depends on speed.
    train_seconds: float | None = None
    seed: int = 0
    warm_start: bool = True
    fine_tune_steps: int = 30_000
    fine_tune_eps: float = 0.3
    #: Beyond the paper ("mhdqn-travel"): reward −travel_weight per unit of travel (see EnvConfig.travel_weight).
    travel_weight: float = 0.0
    #: Beyond the paper ("mhdqn-travel"): the policy's plan is the start of a local search (2-opt within and
    #: relocations between robots, as nn2opt's), bounded by `search_seconds`, instead of the 2-opt polish only.
    local_search: bool = False
    search_seconds: float = 10.0
    search_starts: tuple[float, ...] = (0.0, 10.0, 40.0)
    name: str = "mhdqn"
    trainer: Trainer | None = field(default=None, repr=False)
    last_train: TrainResult | None = field(default=None, repr=False)
    phase: str = field(default="", repr=False)  # of the last training: "pretrain" or "further"

    def __post_init__(self) -> None:
        if isinstance(self.config, dict):
            self.config = MHDQNTrainConfig(**self.config)
        self.name = ("mhdqn-travel" if self.travel_weight or self.local_search else "mhdqn") if self.multi_head \
            else "dqn"

    def make_env(self, problem: AllocationProblem, seed: int) -> AllocationEnv:
        cfg = EnvConfig(b_re=problem.b_re, full_energy=problem.full_energy, rescue=self.rescue,
                        observe_travel=self.observe_travel, travel_weight=self.travel_weight)
        return AllocationEnv(problem.victims, problem.stations, problem.n_robots, n_envs=self.config.n_envs,
                             config=cfg, cost=problem.cost, extent=self.extent,
                             rescue_costs=problem.rescue_vector()[: problem.n_victims],
                             robot_positions=problem.robot_positions, seed=seed)

    def pretrain_config(self) -> MHDQNTrainConfig:
        """`config` with the pre-training budget `pretrain_steps` and ε decay over the same fraction of it."""
        c = self.config
        if self.pretrain_steps is None:
            return c
        ratio = c.eps_decay_steps / max(1, c.total_steps)
        return replace(c, total_steps=int(self.pretrain_steps),
                       eps_decay_steps=max(1, round(self.pretrain_steps * ratio)))

    def train(self, problem: AllocationProblem, seed: int = 0) -> TrainResult:
        """Pre-train a fresh net, or (`warm_start`, same shape) train the last one further; budgets in steps."""
        env = self.make_env(problem, seed)
        t = self.trainer
        if self.warm_start and t is not None and (t.env.obs_dim, t.env.n_actions, t.env.n_robots) == (
                env.obs_dim, env.n_actions, env.n_robots):
            self.phase = "further"
            t.reset_for(env, eps_start=self.fine_tune_eps)
            t.cfg = replace(t.cfg, eps_decay_steps=max(1, self.fine_tune_steps // 2))
            self.last_train = t.train(total_steps=self.fine_tune_steps, time_budget_s=self.train_seconds)
        else:
            self.phase = "pretrain"
            self.trainer = Trainer(env, multi_head=self.multi_head, config=self.pretrain_config(), seed=seed)
            self.last_train = self.trainer.train(time_budget_s=self.train_seconds)
        return self.last_train

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        if problem.n_victims == 0 or (problem.visited.all() if problem.n_victims else True):
            reasons = unreachable_victims(problem)
            return Allocation(self.name, [[] for _ in range(problem.n_robots)], [0.0] * problem.n_robots,
                              sorted(reasons), reasons)
        t0 = time.perf_counter()
        seed = seed if seed else self.seed
        result = self.train(problem, seed)
        alloc = self.replan(problem)
        alloc.info.update({"train_s": result.wall_s, "env_steps": result.env_steps, "updates": result.updates,
                           "episodes": len(result.history), "total_s": time.perf_counter() - t0,
                           "config": asdict(self.trainer.cfg)})
        alloc.info["training"] = self.training_record(result, seed, alloc.info.get("polish_cap_hit", False))
        if result.history:
            alloc.info["final_reward"] = float(np.mean([h["reward"] for h in result.history[-50:]]))
        return alloc

    def replan(self, problem: AllocationProblem) -> Allocation:
        """The trained net's plan for `problem` (same robots, victims and stations as it was trained on; any robot
        states and visited victims), improved as configured. No training: milliseconds to a second or so."""
        if self.trainer is None:
            raise RuntimeError(f"{self.name}: replan before any training")
        if self.local_search:
            return self._searched(problem)
        with torch_threads(self.trainer.threads):  # the rollout's argmax on the same float path as training
            alloc = rollout(self.trainer, problem, repair=self.repair, tie_tolerance=self.tie_tolerance)
        alloc.algorithm = self.name
        alloc.info["raw_cost"] = alloc.total_cost
        alloc.info["raw_sequences"] = [list(sq) for sq in alloc.sequences]
        if self.polish:
            polish_routes(problem, alloc)
        return alloc

    def _searched(self, problem: AllocationProblem) -> Allocation:
        """One rollout per tie tolerance in `search_starts` (how far the policy's values may be bent towards the
        nearer target), each the start of a local search; the cheapest result wins."""
        assert self.trainer is not None
        best: Allocation | None = None
        budget = self.search_seconds / max(1, len(self.search_starts))
        cap_hit = False
        for tolerance in self.search_starts:
            with torch_threads(self.trainer.threads):
                alloc = rollout(self.trainer, problem, repair=self.repair, tie_tolerance=tolerance)
            raw = alloc.total_cost
            improve_by_local_search(problem, alloc, budget)
            cap_hit = cap_hit or bool(alloc.info.get("polish_cap_hit"))
            alloc.info.update({"raw_cost": raw, "tie_tolerance": tolerance})
            if best is None or (len(alloc.unassigned), alloc.total_cost) < (len(best.unassigned), best.total_cost):
                best = alloc
        assert best is not None
        best.algorithm = self.name
        best.info["polish_cap_hit"] = cap_hit
        return best

    def training_record(self, result: TrainResult, seed: int, polish_cap_hit: bool = False) -> dict[str, Any]:
        """What the AP puts in its plan record: the budget in steps, what ran, and whether a time cap acted.

        `cap_hit` False means the plan is a function of the problem and the seed only."""
        reasons = [result.cap_reason] if result.cap_hit else []
        if polish_cap_hit:
            reasons.append("2-opt polish stopped at its time limit")
        return {"phase": self.phase, "seed": int(seed), "steps_budget": result.steps_budget,
                "steps_done": result.steps_done, "wall_s": round(result.wall_s, 3), "cap_s": result.cap_s,
                "cap_hit": bool(reasons), "cap_reason": "; ".join(reasons),
                "steps_per_s": round(result.steps_done / max(result.wall_s, 1e-9), 1)}
