"""The allocation environment of MHDQN (paper §III-B), vectorised over many episodes, plus a PettingZoo wrapper.

One episode: N robots, fixed victims and stations, robots start at random positions with full
batteries (Algorithm 2: "P_r reset randomly, P_v and P_cs unchanged"). At every step each robot
picks a target id ``a`` in victims (0..V-1) then stations (V..V+S-1). With ``c`` = travel to the
target (+ the rescue cost if it is a not-yet-visited victim) and ``b`` the battery:

- ``b - c < b_re``                                  → the robot stays, reward −100;
- ``b - c - b_re < travel(target, nearest station)`` → the robot stays, reward −100;
- otherwise it moves: +40 for a new victim (battery −c), +10 for a station (battery refills to
  full), −20 for a victim already visited (battery −travel).

``b_re`` is a fraction of full energy. Robots act in index order within a step (each sees the
victims the earlier ones took). An episode ends when every victim is visited (terminated) or
after `max_steps` steps (truncated). Travel costs come from a pluggable `CostModel`: Euclidean
for pre-training, a path-length matrix or callback for further training.

Robot i's state (normalised): own position, own battery, all robot positions, station positions,
victims-visited flags. Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from common.world import FULL_ENERGY, RESCUE_COST_MAX, RESCUE_COST_MIN
from edge.allocation.base import ENERGY_EPS, AllocationProblem, CostModel, EuclideanCost, pairwise_costs

try:  # optional: the PettingZoo wrapper
    from gymnasium import spaces as _spaces
    from pettingzoo import ParallelEnv as _ParallelEnv
except ImportError:  # pragma: no cover - exercised only without the extras
    _spaces = None
    _ParallelEnv = object

REWARD_STAY = -100.0
REWARD_NEW_VICTIM = 40.0
REWARD_STATION = 10.0
REWARD_VISITED = -20.0


@dataclass
class EnvConfig:
    b_re: float = 0.2  # fraction of full energy
    full_energy: float = FULL_ENERGY
    rescue: str = "uniform"  # "uniform": U[10, 20] drawn per victim per episode; "budget": the given costs
    max_steps: int | None = None  # default: 3 * ceil(V / N) + 4
    start: str = "uniform"  # "uniform" over the map extent, or "pool" (rows of start_pool)
    #: Append each target's travel cost from the robot (÷ full energy) to the paper's state. The paper's
    #: state holds it implicitly (own position, fixed targets); making it explicit is an input feature only.
    observe_travel: bool = False
    #: Beyond the paper (the "mhdqn-travel" variant): every move also costs this much reward per unit of travel,
    #: so the learned values tell near targets from far ones. 0 = the paper's reward, which ignores distance.
    travel_weight: float = 0.0


class AllocationEnv:
    """`n_envs` independent allocation episodes stepped together (numpy).

    `victims` (V, 2), `stations` (S, 2), `extent` = (width, height) of the map (for random starts
    and normalisation). `cost` is any `CostModel`; for one that is not Euclidean, starts are drawn
    from `start_pool` (default: the targets plus `robot_positions`), whose costs are computed once.
    """

    def __init__(
        self,
        victims: np.ndarray,
        stations: np.ndarray,
        n_robots: int,
        n_envs: int = 1,
        config: EnvConfig | None = None,
        cost: CostModel | None = None,
        extent: tuple[float, float] | None = None,
        rescue_costs: np.ndarray | None = None,
        start_pool: np.ndarray | None = None,
        robot_positions: np.ndarray | None = None,
        seed: int = 0,
    ) -> None:
        self.config = config or EnvConfig()
        if not 0.0 <= self.config.b_re < 1.0:
            raise ValueError(f"b_re {self.config.b_re} must be a fraction of full energy in [0, 1)")
        self.victims = np.asarray(victims, dtype=np.float64).reshape(-1, 2)
        self.stations = np.asarray(stations, dtype=np.float64).reshape(-1, 2)
        self.n_robots, self.n_envs = int(n_robots), int(n_envs)
        self.n_victims, self.n_stations = len(self.victims), len(self.stations)
        self.n_actions = self.n_victims + self.n_stations
        if self.n_robots < 1 or self.n_actions < 1:
            raise ValueError("need at least one robot and one target")
        self.cost = cost or EuclideanCost()
        self.targets = np.concatenate([self.victims, self.stations])
        pts = self.targets if robot_positions is None else np.concatenate([self.targets, robot_positions])
        if extent is None:
            extent = (float(pts[:, 0].max()) + 1.0, float(pts[:, 1].max()) + 1.0)
        self.extent = np.asarray(extent, dtype=np.float64)
        self.full = float(self.config.full_energy)
        self.reserve = self.config.b_re * self.full
        self.rng = np.random.default_rng(seed)
        self.dist_tt = pairwise_costs(self.cost, self.targets, self.targets)  # (T, T)
        v = self.n_victims
        self.station_dist = self.dist_tt[:, v:].min(axis=1) if self.n_stations else np.zeros(self.n_actions)
        self.is_station = np.arange(self.n_actions) >= v
        self.budget = (
            np.full(v, RESCUE_COST_MAX) if rescue_costs is None else np.asarray(rescue_costs, np.float64).reshape(v)
        )
        self.euclidean = isinstance(self.cost, EuclideanCost)
        self.start_mode = self.config.start
        if start_pool is not None or not self.euclidean:
            self.start_mode = "pool"
        if self.start_mode == "pool":
            if start_pool is None:
                start_pool = pts
            self.start_pool = np.asarray(start_pool, dtype=np.float64).reshape(-1, 2)
            self.pool_dist = pairwise_costs(self.cost, self.start_pool, self.targets)
        self.max_steps = self.config.max_steps or 3 * -(-v // self.n_robots) + 4
        # State arrays.
        b, n = self.n_envs, self.n_robots
        self.pos = np.zeros((b, n, 2))
        self.energy = np.full((b, n), self.full)
        self.cur_dist = np.zeros((b, n, self.n_actions))
        self.visited = np.zeros((b, v), dtype=bool)
        self.rescue = np.zeros((b, v))
        self.steps = np.zeros(b, dtype=np.int64)
        self.returns = np.zeros((b, n))
        self._stations_flat = (self.stations / self.extent).reshape(-1).astype(np.float32)
        self.observe_travel = bool(self.config.observe_travel)
        extra = self.n_actions if self.observe_travel else 0
        self.obs_dim = 3 + 2 * n + 2 * self.n_stations + v + extra
        self.joint_obs_dim = 3 * n + 2 * self.n_stations + v + n * extra
        self.reset()

    # ------------------------------------------------------------------ episodes

    def reset(self, envs: np.ndarray | None = None) -> np.ndarray:
        """Reset all (or the given) episodes; returns `obs()`."""
        idx = np.arange(self.n_envs) if envs is None else np.asarray(envs)
        k, n = len(idx), self.n_robots
        if k == 0:
            return self.obs()
        if self.start_mode == "pool":
            rows = self.rng.integers(0, len(self.start_pool), size=(k, n))
            self.pos[idx] = self.start_pool[rows]
            self.cur_dist[idx] = self.pool_dist[rows]
        else:
            p = self.rng.random((k, n, 2)) * self.extent
            self.pos[idx] = p
            self.cur_dist[idx] = pairwise_costs(self.cost, p.reshape(-1, 2), self.targets).reshape(k, n, -1)
        self.energy[idx] = self.full
        self.visited[idx] = False
        if self.config.rescue == "uniform":
            self.rescue[idx] = self.rng.uniform(RESCUE_COST_MIN, RESCUE_COST_MAX, size=(k, self.n_victims))
        else:
            self.rescue[idx] = self.budget
        self.steps[idx] = 0
        self.returns[idx] = 0.0
        return self.obs()

    def set_state(self, env: int, positions: np.ndarray, energy: np.ndarray, visited: np.ndarray,
                  dist_rows: np.ndarray | None = None) -> None:
        """Put episode `env` into a given state (e.g. the real robots before a rollout)."""
        positions = np.asarray(positions, dtype=np.float64).reshape(self.n_robots, 2)
        self.pos[env] = positions
        self.energy[env] = energy
        self.visited[env] = visited
        self.rescue[env] = self.budget
        self.cur_dist[env] = pairwise_costs(self.cost, positions, self.targets) if dist_rows is None else dist_rows
        self.steps[env] = 0
        self.returns[env] = 0.0

    # ------------------------------------------------------------------ observations

    def obs(self) -> np.ndarray:
        """(n_envs, N, obs_dim) float32: robot i's own state, as in the paper."""
        b, n = self.n_envs, self.n_robots
        out = np.empty((b, n, self.obs_dim), dtype=np.float32)
        norm = self.pos / self.extent
        out[:, :, 0:2] = norm
        out[:, :, 2] = self.energy / self.full
        out[:, :, 3 : 3 + 2 * n] = norm.reshape(b, 1, 2 * n)
        s0 = 3 + 2 * n
        out[:, :, s0 : s0 + 2 * self.n_stations] = self._stations_flat
        s1 = s0 + 2 * self.n_stations
        out[:, :, s1 : s1 + self.n_victims] = self.visited[:, None, :]
        if self.observe_travel:
            out[:, :, s1 + self.n_victims :] = np.minimum(self.cur_dist / self.full, 10.0)
        return out

    def obs_robot(self, robot: int) -> np.ndarray:
        """(n_envs, obs_dim) float32: robot `robot`'s state now (cheaper than `obs()[:, robot]`)."""
        b, n = self.n_envs, self.n_robots
        out = np.empty((b, self.obs_dim), dtype=np.float32)
        norm = self.pos / self.extent
        out[:, 0:2] = norm[:, robot]
        out[:, 2] = self.energy[:, robot] / self.full
        out[:, 3 : 3 + 2 * n] = norm.reshape(b, 2 * n)
        s0 = 3 + 2 * n
        out[:, s0 : s0 + 2 * self.n_stations] = self._stations_flat
        s1 = s0 + 2 * self.n_stations
        out[:, s1 : s1 + self.n_victims] = self.visited
        if self.observe_travel:
            out[:, s1 + self.n_victims :] = np.minimum(self.cur_dist[:, robot] / self.full, 10.0)
        return out

    def joint_obs(self) -> np.ndarray:
        """(n_envs, joint_obs_dim) float32: one state for the whole team (for the single-head DQN)."""
        b, n = self.n_envs, self.n_robots
        out = np.empty((b, self.joint_obs_dim), dtype=np.float32)
        out[:, : 2 * n] = (self.pos / self.extent).reshape(b, -1)
        out[:, 2 * n : 3 * n] = self.energy / self.full
        s0 = 3 * n
        out[:, s0 : s0 + 2 * self.n_stations] = self._stations_flat
        s1 = s0 + 2 * self.n_stations
        out[:, s1 : s1 + self.n_victims] = self.visited
        if self.observe_travel:
            out[:, s1 + self.n_victims :] = np.minimum(self.cur_dist / self.full, 10.0).reshape(b, -1)
        return out

    def action_masks(self) -> np.ndarray:
        """(n_envs, N, V+S) bool: the actions the energy rules accept (the others give −100 and stay)."""
        cost = self.cur_dist.copy()
        cost[:, :, : self.n_victims] += (self.rescue * ~self.visited)[:, None, :]
        left = self.energy[:, :, None] - cost - self.reserve
        return np.isfinite(left) & (left >= self.station_dist[None, None, :] - ENERGY_EPS)

    def action_mask_robot(self, robot: int) -> np.ndarray:
        """(n_envs, V+S) bool: `action_masks()[:, robot]`."""
        cost = self.cur_dist[:, robot].copy()
        cost[:, : self.n_victims] += self.rescue * ~self.visited
        left = self.energy[:, robot, None] - cost - self.reserve
        return np.isfinite(left) & (left >= self.station_dist[None, :] - ENERGY_EPS)

    # ------------------------------------------------------------------ dynamics

    def step_robot(self, robot: int, actions: np.ndarray, envs: np.ndarray | None = None) -> np.ndarray:
        """Apply one robot's actions (one per env in `envs`); returns the rewards."""
        idx = np.arange(self.n_envs) if envs is None else np.asarray(envs)
        a = np.asarray(actions, dtype=np.int64)
        travel = self.cur_dist[idx, robot, a]
        is_st = self.is_station[a]
        vic = np.where(is_st, 0, a)
        was_visited = np.where(is_st, False, self.visited[idx, vic])
        resc = np.where(is_st | was_visited, 0.0, self.rescue[idx, vic])
        e = self.energy[idx, robot]
        left = e - travel - resc - self.reserve
        accept = np.isfinite(left) & (left >= self.station_dist[a] - ENERGY_EPS)
        reward = np.where(
            ~accept, REWARD_STAY,
            np.where(is_st, REWARD_STATION, np.where(was_visited, REWARD_VISITED, REWARD_NEW_VICTIM)),
        )
        if self.config.travel_weight:
            reward = reward - np.where(accept, self.config.travel_weight * np.nan_to_num(travel, posinf=0.0), 0.0)
        moved = idx[accept]
        am = a[accept]
        self.energy[moved, robot] = np.where(is_st[accept], self.full, (e - travel - resc)[accept])
        self.pos[moved, robot] = self.targets[am]
        self.cur_dist[moved, robot] = self.dist_tt[am]
        newv = accept & ~is_st
        self.visited[idx[newv], a[newv]] = True
        self.returns[idx, robot] += reward
        return reward

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """All robots act (in index order). `actions` (n_envs, N). Returns rewards (n_envs, N),
        terminated (n_envs,), truncated (n_envs,), info with the finished episodes' average reward
        per agent per step (`episode_reward`). Finished episodes are NOT reset here (call `reset(envs)`).
        """
        actions = np.asarray(actions, dtype=np.int64).reshape(self.n_envs, self.n_robots)
        rewards = np.empty((self.n_envs, self.n_robots))
        for r in range(self.n_robots):
            rewards[:, r] = self.step_robot(r, actions[:, r])
        terminated, truncated, info = self.end_step()
        return rewards, terminated, truncated, info

    def end_step(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Close a step whose robots acted through `step_robot`: count it, report finished episodes."""
        self.steps += 1
        terminated = self.visited.all(axis=1)
        truncated = ~terminated & (self.steps >= self.max_steps)
        done = terminated | truncated
        info: dict[str, Any] = {}
        if done.any():
            d = np.flatnonzero(done)
            info["done_envs"] = d
            info["episode_reward"] = (self.returns[d] / self.steps[d, None]).mean(axis=1)
            info["episode_rescued"] = self.visited[d].sum(axis=1)
        return terminated, truncated, info


def env_from_problem(problem: AllocationProblem, n_envs: int = 1, extent: tuple[float, float] | None = None,
                     rescue: str = "budget", seed: int = 0, max_steps: int | None = None) -> AllocationEnv:
    """An env over a problem's victims, stations, cost model, b_re and rescue budget."""
    cfg = EnvConfig(b_re=problem.b_re, full_energy=problem.full_energy, rescue=rescue, max_steps=max_steps)
    return AllocationEnv(
        problem.victims, problem.stations, problem.n_robots, n_envs=n_envs, config=cfg, cost=problem.cost,
        extent=extent, rescue_costs=problem.rescue_vector()[: problem.n_victims],
        robot_positions=problem.robot_positions, seed=seed,
    )


# --------------------------------------------------------------------------- PettingZoo wrapper


def make_parallel_env(victims: np.ndarray, stations: np.ndarray, n_robots: int, config: EnvConfig | None = None,
                      cost: CostModel | None = None, extent: tuple[float, float] | None = None,
                      seed: int = 0) -> Any:
    """A PettingZoo `ParallelEnv` over one allocation episode; observations carry an `action_mask`.

    Needs the optional `pettingzoo` and `gymnasium` packages (``bjot[envs]``).
    """
    if _ParallelEnv is object:
        raise ImportError("the PettingZoo wrapper needs pettingzoo and gymnasium: pip install 'bjot[envs]'")
    core = AllocationEnv(victims, stations, n_robots, n_envs=1, config=config, cost=cost, extent=extent, seed=seed)
    return AllocationParallelEnv(core)


class AllocationParallelEnv(_ParallelEnv):  # type: ignore[misc,valid-type]
    """PettingZoo parallel API over one `AllocationEnv` episode.

    Agents ``robot_0..robot_{N-1}``; each observation is ``{"observation": float32 vector,
    "action_mask": int8 vector}``; the mask marks the targets the energy rules accept. Actions
    outside the mask are still legal (they give −100 and the robot stays, as in the paper).
    """

    metadata = {"name": "bjot_allocation_v0", "render_modes": []}

    def __init__(self, core: AllocationEnv) -> None:
        if core.n_envs != 1:
            raise ValueError("the PettingZoo wrapper drives a single episode (n_envs=1)")
        self.core = core
        self.possible_agents = [f"robot_{i}" for i in range(core.n_robots)]
        self.agents: list[str] = []
        obs_space = _spaces.Dict({
            "observation": _spaces.Box(-np.inf, np.inf, shape=(core.obs_dim,), dtype=np.float32),
            "action_mask": _spaces.Box(0, 1, shape=(core.n_actions,), dtype=np.int8),
        })
        self._obs_spaces = {a: obs_space for a in self.possible_agents}
        self._act_spaces = {a: _spaces.Discrete(core.n_actions) for a in self.possible_agents}

    def observation_space(self, agent: str) -> Any:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> Any:
        return self._act_spaces[agent]

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        obs, masks = self.core.obs()[0], self.core.action_masks()[0].astype(np.int8)
        return {a: {"observation": obs[i], "action_mask": masks[i]} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self.core.rng = np.random.default_rng(seed)
        self.core.reset()
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        a = np.array([[int(actions[ag]) for ag in self.possible_agents]])
        rewards, term, trunc, info = self.core.step(a)
        obs = self._observations()
        done_t, done_u = bool(term[0]), bool(trunc[0])
        out = (
            obs,
            {ag: float(rewards[0, i]) for i, ag in enumerate(self.possible_agents)},
            {ag: done_t for ag in self.possible_agents},
            {ag: done_u for ag in self.possible_agents},
            {ag: {} for ag in self.possible_agents},
        )
        if done_t or done_u:
            self.agents = []
        return out
