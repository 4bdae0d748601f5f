"""CCQ environments: `MapBank` (grids stacked and padded, so a batch of robots on their own maps moves in a few numpy
ops), `VecGridCore` (N robots stepped together), and the Gymnasium (`CCQGymEnv`) and PettingZoo (`CCQParallelEnv`)
wrappers, under the rules of `common.world`. Observations and masks: docs/ccq.md, "Environments".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import ConfigError, MapError
from common.names import MAP_KINDS
from common.world import (
    MOVE_COSTS,
    MOVES_ARRAY,
    allowed_actions,
    generate_map,
    largest_free_component,
    validate_grid,
)
from policy.ccq import ccq_reward, feature_dim, paper_features, relative_features

try:  # the wrappers need the optional 'envs' extra; the numpy core does not
    import gymnasium as gym
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
except ImportError:  # pragma: no cover - exercised only without the extra
    gym = spaces = None  # type: ignore[assignment]
    ParallelEnv = object  # type: ignore[assignment,misc]

_DX = MOVES_ARRAY[:, 0]
_DY = MOVES_ARRAY[:, 1]
#: A robot with less energy than one straight move cannot go on.
MIN_MOVE_ENERGY = 1.0


# --------------------------------------------------------------------------- map bank


@dataclass(frozen=True)
class MapBank:
    """Grids padded into one (M, H_max + 2, W_max + 2) uint8 array, 1 outside each map, and their move rule."""

    grids: np.ndarray
    sizes: np.ndarray  # (M, 2) int64 (width, height)
    cells: tuple[np.ndarray, ...]  # per map: (K, 2) int64 (x, y), the largest connected free component
    corner_cutting: bool = False  # the move rule robots on these maps obey (see common.world)

    @classmethod
    def from_grids(cls, grids: Sequence[np.ndarray], *, corner_cutting: bool = False) -> MapBank:
        """Stack grids (any sizes); each map's start/target cells come from its largest free component (connected
        under the move rule `corner_cutting`)."""
        if not grids:
            raise MapError("a map bank needs at least one grid")
        checked = [validate_grid(np.asarray(g), source=f"grid {i}") for i, g in enumerate(grids)]
        h_max = max(g.shape[0] for g in checked)
        w_max = max(g.shape[1] for g in checked)
        padded = np.ones((len(checked), h_max + 2, w_max + 2), dtype=np.uint8)
        sizes = np.zeros((len(checked), 2), dtype=np.int64)
        cells = []
        for i, g in enumerate(checked):
            h, w = g.shape
            padded[i, 1 : h + 1, 1 : w + 1] = g
            sizes[i] = (w, h)
            comp = np.argwhere(largest_free_component(g, corner_cutting=corner_cutting))[:, ::-1].astype(np.int64)
            if len(comp) < 2:
                raise MapError(f"grid {i} ({w}x{h}) has fewer than 2 connected free cells")
            cells.append(comp)
        return cls(grids=padded, sizes=sizes, cells=tuple(cells), corner_cutting=bool(corner_cutting))

    @classmethod
    def generate(cls, n_maps: int, seed: int, kinds: Sequence[str] = MAP_KINDS,
                 sizes: Sequence[int] = (16, 24, 32, 48), density: tuple[float, float] = (0.1, 0.3), *,
                 corner_cutting: bool = False) -> MapBank:
        """`n_maps` generated maps cycling through `kinds`, with random sizes and densities (seeded)."""
        rng = np.random.default_rng([int(seed), 0xBA4C])
        grids = []
        for i in range(n_maps):
            kind = kinds[i % len(kinds)]
            size = int(rng.choice(np.asarray(sizes)))
            dens = float(rng.uniform(*density))
            grids.append(generate_map(kind, size, seed=int(seed) * 100_003 + i, density=dens))
        return cls.from_grids(grids, corner_cutting=corner_cutting)

    def __len__(self) -> int:
        return len(self.cells)

    def grid(self, m: int) -> np.ndarray:
        """Map `m` without its padding (a view)."""
        w, h = self.sizes[m]
        return self.grids[m, 1 : h + 1, 1 : w + 1]


def sample_task(bank: MapBank, m: int, rng: np.random.Generator, max_goal_distance: float,
                tries: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A start and a different target in map m's largest component, octile distance <= max_goal_distance if found."""
    cells = bank.cells[m]
    start = cells[rng.integers(len(cells))]
    cand = cells[rng.integers(len(cells), size=tries)]
    d = np.abs(cand - start)
    oct_d = d.max(axis=1) + (np.sqrt(2.0) - 1.0) * d.min(axis=1)
    ok = np.flatnonzero((oct_d > 0) & (oct_d <= max_goal_distance))
    if len(ok):
        return start, cand[ok[0]]
    others = np.flatnonzero((cells != start).any(axis=1))
    return start, cells[others[rng.integers(len(others))]]


# --------------------------------------------------------------------------- vectorised core


@dataclass
class StepResult:
    """One vectorised step. `next_obs`/`next_mask` belong to the transition; `obs`/`mask` come after auto-reset."""

    obs: np.ndarray
    mask: np.ndarray
    reward: np.ndarray
    arrived: np.ndarray
    dead: np.ndarray
    truncated: np.ndarray
    invalid: np.ndarray
    next_obs: np.ndarray
    next_mask: np.ndarray
    #: per finished episode (in the order of `finished`): mean reward per step, success, steps, path length
    finished: np.ndarray
    episode_reward_per_step: np.ndarray
    episode_success: np.ndarray
    episode_steps: np.ndarray
    episode_length: np.ndarray


class VecGridCore:
    """N robots, each on a map of the bank with its own start, target and battery, stepped in numpy.

    `group_size` robots in a row share a map (the PettingZoo env puts all robots on one map).
    With `auto_reset`, a finished robot immediately gets a new task (on a new map if `new_map_on_reset`).
    """

    def __init__(self, bank: MapBank, n_envs: int, features: str = "paper", *, max_steps: int = 256,
                 max_goal_distance: float = 40.0, battery_min: float = 20.0, group_size: int = 1,
                 auto_reset: bool = True, new_map_on_reset: bool = True, seed: int = 0) -> None:
        if n_envs < 1 or group_size < 1 or n_envs % group_size:
            raise ConfigError(f"n_envs ({n_envs}) must be a positive multiple of group_size ({group_size})")
        self.bank = bank
        self.n = n_envs
        self.features = features
        self.obs_dim = feature_dim(features)
        self.max_steps = int(max_steps)
        self.max_goal_distance = float(max_goal_distance)
        self.battery_min = float(battery_min)
        self.group_size = group_size
        self.auto_reset = auto_reset
        self.new_map_on_reset = new_map_on_reset
        self.rng = np.random.default_rng([int(seed), 0xE4F])
        n = n_envs
        self.map_idx = np.zeros(n, dtype=np.int64)
        self.pos = np.zeros((n, 2), dtype=np.int64)
        self.goal = np.zeros((n, 2), dtype=np.int64)
        self.battery = np.zeros(n, dtype=np.float64)
        self.d0 = np.ones(n, dtype=np.float64)
        self.steps = np.zeros(n, dtype=np.int64)
        self.ep_reward = np.zeros(n, dtype=np.float64)
        self.ep_length = np.zeros(n, dtype=np.float64)

    # ----------------------------------------------------------------- resets

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        """New tasks for every robot (each group on one random map). Returns (obs, mask)."""
        maps = np.repeat(self.rng.integers(len(self.bank), size=self.n // self.group_size), self.group_size)
        self.reset_envs(np.arange(self.n), maps=maps)
        return self.observe()

    def reset_envs(self, idx: np.ndarray, maps: np.ndarray | None = None, starts: np.ndarray | None = None,
                   goals: np.ndarray | None = None, batteries: np.ndarray | None = None) -> None:
        """Give robots `idx` new tasks; any of map, start, goal and battery may be given, the rest is sampled."""
        idx = np.asarray(idx, dtype=np.int64)
        if maps is not None:
            self.map_idx[idx] = maps
        elif self.new_map_on_reset:
            self.map_idx[idx] = self.rng.integers(len(self.bank), size=len(idx))
        for j, i in enumerate(idx):
            m = int(self.map_idx[i])
            if starts is None or goals is None:
                start, goal = sample_task(self.bank, m, self.rng, self.max_goal_distance)
            if starts is not None:
                start = np.asarray(starts[j], dtype=np.int64)
            if goals is not None:
                goal = np.asarray(goals[j], dtype=np.int64)
            self._check_cell(m, start, "start")
            self._check_cell(m, goal, "target", allow_obstacle=True)
            self.pos[i] = start
            self.goal[i] = goal
        rel = (self.goal[idx] - self.pos[idx]).astype(np.float64)
        self.d0[idx] = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1.0)
        if batteries is not None:
            self.battery[idx] = batteries
        else:
            # Enough energy for twice the octile distance, so that most tasks are feasible but
            # the battery input still spans the range a mission produces.
            d = np.abs(rel)
            need = np.minimum(2.0 * (d.max(axis=1) + (np.sqrt(2.0) - 1.0) * d.min(axis=1)), 100.0)
            low = np.maximum(self.battery_min, need)
            self.battery[idx] = low + self.rng.random(len(idx)) * (100.0 - low)
        self.steps[idx] = 0
        self.ep_reward[idx] = 0.0
        self.ep_length[idx] = 0.0

    def _check_cell(self, m: int, cell: np.ndarray, what: str, allow_obstacle: bool = False) -> None:
        w, h = self.bank.sizes[m]
        x, y = int(cell[0]), int(cell[1])
        if not (0 <= x < w and 0 <= y < h):
            raise MapError(f"{what} ({x}, {y}) is outside the {w}x{h} map")
        if not allow_obstacle and self.bank.grids[m, y + 1, x + 1]:
            raise MapError(f"{what} ({x}, {y}) is an obstacle")

    # ----------------------------------------------------------------- observation

    def sense(self, idx: np.ndarray | None = None) -> np.ndarray:
        """The 8 obstacle bits of robots `idx` (all if None): (k, 8) uint8."""
        sel = slice(None) if idx is None else idx
        m = self.map_idx[sel]
        pos = self.pos[sel]
        return self.bank.grids[m[:, None], pos[:, 1:2] + 1 + _DY[None, :], pos[:, 0:1] + 1 + _DX[None, :]]

    def observe(self, idx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(features float32 (k, F), eligible-move mask bool (k, 8)) of robots `idx` (all if None)."""
        sel = slice(None) if idx is None else idx
        bits = self.sense(idx)
        if self.features == "paper":
            obs = paper_features(self.pos[sel], self.goal[sel], self.battery[sel], bits,
                                 self.bank.sizes[self.map_idx[sel]])
        else:
            obs = relative_features(self.pos[sel], self.goal[sel], self.battery[sel], bits, self.d0[sel])
        return obs, allowed_actions(bits, self.bank.corner_cutting)

    # ----------------------------------------------------------------- step

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Move every (active) robot; an ineligible move leaves the robot in place at no cost."""
        a = np.asarray(actions, dtype=np.int64)
        act = np.ones(self.n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        bad = ((a < 0) | (a >= 8)) & act
        if bad.any():
            raise ConfigError(f"actions must be in 0..7, got {a[bad][:5].tolist()}")
        a = np.clip(a, 0, 7)
        dest = self.pos + MOVES_ARRAY[a]
        free = allowed_actions(self.sense(), self.bank.corner_cutting)[np.arange(self.n), a]
        valid = free & act
        invalid = act & ~free
        self.pos = np.where(valid[:, None], dest, self.pos)
        self.battery = self.battery - np.where(valid, MOVE_COSTS[a], 0.0)
        self.steps += act
        at_goal = (self.pos == self.goal).all(axis=1) & act
        dead = act & ((self.battery < 0.0) | (~at_goal & (self.battery < MIN_MOVE_ENERGY)))
        arrived = at_goal & ~dead
        rel = (self.goal - self.pos).astype(np.float64)
        reward = np.where(act, ccq_reward(np.hypot(rel[:, 0], rel[:, 1]), self.d0, arrived), 0.0)
        truncated = act & ~(arrived | dead) & (self.steps >= self.max_steps)
        self.ep_reward += reward
        self.ep_length += np.where(valid, MOVE_COSTS[a], 0.0)
        next_obs, next_mask = self.observe()
        finished = np.flatnonzero(arrived | dead | truncated)
        rps = self.ep_reward[finished] / np.maximum(self.steps[finished], 1)
        result = StepResult(
            obs=next_obs, mask=next_mask, reward=reward, arrived=arrived, dead=dead, truncated=truncated,
            invalid=invalid, next_obs=next_obs, next_mask=next_mask, finished=finished,
            episode_reward_per_step=rps, episode_success=arrived[finished].copy(),
            episode_steps=self.steps[finished].copy(), episode_length=self.ep_length[finished].copy(),
        )
        if self.auto_reset and len(finished):
            self.reset_envs(finished)
            obs, mask = next_obs.copy(), next_mask.copy()
            obs[finished], mask[finished] = self.observe(finished)
            result.obs, result.mask = obs, mask
        return result


# --------------------------------------------------------------------------- Gymnasium (one robot)


def _require_envs_extra() -> None:
    if gym is None:
        raise ImportError("the CCQ Gymnasium/PettingZoo envs need the 'envs' extra: pip install 'bjot[envs]'")


def _obs_space(features: str) -> Any:
    dim = feature_dim(features)
    return spaces.Dict({
        "observation": spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32),
        "action_mask": spaces.MultiBinary(8),
    })


class CCQGymEnv(gym.Env if gym is not None else object):  # type: ignore[misc]
    """One robot, one task per episode, on a random map of `bank` (or on `options["grid"]`).

    reset options: ``grid`` (a 0/1 array, under the move rule of `bank`), ``start``, ``goal`` ((x, y)),
    ``battery``. The move rule is the bank's (`MapBank.corner_cutting`).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, bank: MapBank | None = None, features: str = "paper", max_steps: int = 256,
                 max_goal_distance: float = 40.0, battery_min: float = 20.0) -> None:
        _require_envs_extra()
        super().__init__()
        self._default_bank = bank or MapBank.generate(8, seed=0)
        self._kwargs = dict(features=features, max_steps=max_steps, max_goal_distance=max_goal_distance,
                            battery_min=battery_min, auto_reset=False)
        self.core = VecGridCore(self._default_bank, 1, **self._kwargs)
        self.observation_space = _obs_space(features)
        self.action_space = spaces.Discrete(8)

    def _obs(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, mask = self.core.observe()
        mask8 = mask[0].astype(np.int8)
        return {"observation": obs[0], "action_mask": mask8}, {"action_mask": mask8.copy()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        opts = options or {}
        bank = MapBank.from_grids([opts["grid"]], corner_cutting=self._default_bank.corner_cutting) \
            if "grid" in opts else self._default_bank
        if seed is not None or bank is not self.core.bank:
            core_seed = int(self.np_random.integers(2**31)) if seed is not None else 0
            self.core = VecGridCore(bank, 1, seed=core_seed, **self._kwargs)
        maps = np.array([0]) if "grid" in opts else None
        starts = np.array([opts["start"]]) if "start" in opts else None
        goals = np.array([opts["goal"]]) if "goal" in opts else None
        batteries = np.array([float(opts["battery"])]) if "battery" in opts else None
        self.core.reset_envs(np.array([0]), maps=maps, starts=starts, goals=goals, batteries=batteries)
        return self._obs()

    def step(self, action: int) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        r = self.core.step(np.array([int(action)]))
        obs, info = self._obs()
        info.update(arrived=bool(r.arrived[0]), out_of_energy=bool(r.dead[0]), invalid_action=bool(r.invalid[0]),
                    battery=float(self.core.battery[0]), position=tuple(int(v) for v in self.core.pos[0]))
        return obs, float(r.reward[0]), bool(r.arrived[0] or r.dead[0]), bool(r.truncated[0]), info


# --------------------------------------------------------------------------- PettingZoo (all robots of one map)


class CCQParallelEnv(ParallelEnv):  # type: ignore[misc]
    """`n_robots` robots on one map, each with its own target; a robot leaves `agents` when its task ends. The move
    rule is the bank's (`MapBank.corner_cutting`)."""

    metadata: dict[str, Any] = {"name": "bjot_ccq_v0", "render_modes": []}

    def __init__(self, n_robots: int = 4, bank: MapBank | None = None, features: str = "paper",
                 max_steps: int = 256, max_goal_distance: float = 40.0, battery_min: float = 20.0) -> None:
        _require_envs_extra()
        self.possible_agents = [f"robot_{i}" for i in range(n_robots)]
        self.agents: list[str] = []
        self._bank = bank or MapBank.generate(4, seed=0)
        self._kwargs = dict(features=features, max_steps=max_steps, max_goal_distance=max_goal_distance,
                            battery_min=battery_min, group_size=n_robots, auto_reset=False)
        self.core = VecGridCore(self._bank, n_robots, **self._kwargs)
        self._alive = np.zeros(n_robots, dtype=bool)
        self._obs_space = _obs_space(features)
        self._act_space = spaces.Discrete(8)

    def observation_space(self, agent: str) -> Any:
        # PettingZoo requires the very same space object on every call.
        return self._obs_space

    def action_space(self, agent: str) -> Any:
        return self._act_space

    def _per_agent(self) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, mask = self.core.observe()
        out, infos = {}, {}
        for i, agent in enumerate(self.possible_agents):
            if self._alive[i]:
                m = mask[i].astype(np.int8)
                out[agent] = {"observation": obs[i], "action_mask": m}
                infos[agent] = {"action_mask": m.copy()}
        return out, infos

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            self.core = VecGridCore(self._bank, self.core.n, seed=int(seed), **self._kwargs)
        self.core.reset()
        self._alive[:] = True
        self.agents = list(self.possible_agents)
        return self._per_agent()

    def step(self, actions: dict[str, int]) -> tuple[dict[str, Any], dict[str, float], dict[str, bool],
                                                      dict[str, bool], dict[str, Any]]:
        acting = self._alive.copy()
        acts = np.zeros(self.core.n, dtype=np.int64)
        for i, agent in enumerate(self.possible_agents):
            if acting[i]:
                if agent not in actions:
                    raise ConfigError(f"no action given for live agent {agent!r}")
                acts[i] = int(actions[agent])
        r = self.core.step(acts, active=acting)
        obs, mask = self.core.observe()
        observations, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        for i, agent in enumerate(self.possible_agents):
            if not acting[i]:
                continue
            m = mask[i].astype(np.int8)
            observations[agent] = {"observation": obs[i], "action_mask": m}
            rewards[agent] = float(r.reward[i])
            terms[agent] = bool(r.arrived[i] or r.dead[i])
            truncs[agent] = bool(r.truncated[i])
            infos[agent] = {"action_mask": m.copy(), "arrived": bool(r.arrived[i])}
        self._alive &= ~(r.arrived | r.dead | r.truncated)
        self.agents = [a for i, a in enumerate(self.possible_agents) if self._alive[i]]
        return observations, rewards, terms, truncs, infos
