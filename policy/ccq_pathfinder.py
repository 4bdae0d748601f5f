"""CCQ behind the robot's `Pathfinder` interface: `CCQPathfinder` ("ccq", the paper's policy, fine-tuned online),
`CCQMemoryPathfinder` ("ccq-memory", with visit memory and an A* fallback out of loops), `simulate` (a pathfinder
driven on a grid as the robot process does), `rollout_path` (the AP's rollouts on its knowledge map) and
`make_pathfinder` (what the robot process calls). Every pathfinder ends every task; how each works: docs/ccq.md.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.names import PATHFINDERS
from common.world import FULL_ENERGY, MOVE_COSTS, MOVES, allowed_actions, sense
from policy.ccq import (
    CCQLearner,
    LearnerConfig,
    ccq_reward,
    check_weights,
    features_for_dim,
    load_checkpoint,
    numpy_forward,
    paper_features,
    relative_features,
)
from policy.pathfinding import AStarReplanner, AStarReplanPathfinder, Pathfinder

CHECKPOINT_DIR = Path(__file__).parent / "checkpoints"
DEFAULT_CHECKPOINTS = {
    "ccq": CHECKPOINT_DIR / "ccq.safetensors",
    "ccq-memory": CHECKPOINT_DIR / "ccq_memory.safetensors",
}
#: On-robot learning rate (choice): at the paper's 1e-4 a fresh Adam moves every weight of the converged
#: net by ~1e-4 per update whatever its gradient, on the robot's own greedy moves only, and the policy
#: drifts (unseen maps: 83.5 % -> 76.7 % success for ccq); 1e-5 keeps what pre-training learnt.
FINE_TUNE_LR = 1e-5


def default_step_budget(width: int, height: int) -> int:
    """Moves a pathfinder may spend on one target before it gives up: generous, but finite."""
    return 4 * (int(width) + int(height))


class CCQPathfinder:
    """The paper's CCQ policy for one robot: greedy masked actions, optional online fine-tuning."""

    name = "ccq"

    def __init__(self, width: int, height: int, weights: Mapping[str, np.ndarray], *, fine_tune: bool = True,
                 seed: int = 0, max_steps: int | None = None, learner: LearnerConfig | None = None,
                 update_every: int = 4, corner_cutting: bool = False) -> None:
        in_dim = check_weights(weights)
        self.width, self.height = int(width), int(height)
        self.corner_cutting = bool(corner_cutting)
        self.features = features_for_dim(in_dim)
        self.weights = {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}
        self.fine_tune = fine_tune
        self.seed = int(seed)
        self.max_steps = max_steps if max_steps is not None else default_step_budget(width, height)
        # Fine-tuning on a robot: the paper's batch 32, one update per `update_every` moves, so that
        # learning costs a fraction of a millisecond per move on a small CPU.
        self.learner_cfg = learner or LearnerConfig(batch_size=32, buffer_size=20_000, lr=FINE_TUNE_LR)
        self.update_every = max(1, int(update_every))
        self._learner: CCQLearner | None = None
        self._size = np.array([[self.width, self.height]], dtype=np.float32)
        self.goal: tuple[int, int] | None = None
        self.d0 = 1.0
        self.steps = 0
        self.decisions = 0
        self.recorded = 0
        self.failure: str | None = None
        self._pending: tuple[tuple[int, int], int, np.ndarray, np.ndarray] | None = None

    # ----------------------------------------------------------------- Pathfinder interface

    def set_goal(self, pos: tuple[int, int], goal: tuple[int, int], battery: float) -> None:
        """Start a task; d_0 of eq. (6) is the straight-line distance from here to the target."""
        self.goal = (int(goal[0]), int(goal[1]))
        self.d0 = max(math.hypot(self.goal[0] - pos[0], self.goal[1] - pos[1]), 1.0)
        self.steps = 0
        self.failure = None
        self._pending = None

    def next_action(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> int | None:
        """The next move, or None at the target or when giving up (see `failure`)."""
        pos = (int(pos[0]), int(pos[1]))
        if self._finished(pos):
            return None
        obs, mask = self._observe(pos, bits, battery)
        action = self._choose(pos, obs, mask)
        if action is None:
            return None
        self._pending = (pos, action, obs, mask)
        self.steps += 1
        self.decisions += 1
        return action

    def record_step(self, pos: tuple[int, int], action: int, next_pos: tuple[int, int], next_bits: np.ndarray,
                    battery: float, arrived: bool) -> None:
        """Online learning: store the transition and, every few moves, run one TD update."""
        if not self.fine_tune or self.goal is None:
            return
        pos = (int(pos[0]), int(pos[1]))
        if self._pending is not None and self._pending[0] == pos and self._pending[1] == action:
            obs, mask = self._pending[2], self._pending[3]
        else:  # the robot moved without asking us (e.g. a manual override): rebuild the state it left
            obs = self._features(pos, np.ones(8, dtype=np.uint8), battery + float(MOVE_COSTS[action]))
            mask = np.ones(8, dtype=bool)
        next_obs, next_mask = self._observe((int(next_pos[0]), int(next_pos[1])), next_bits, battery)
        dist = math.hypot(self.goal[0] - next_pos[0], self.goal[1] - next_pos[1])
        reward = ccq_reward(np.array([dist]), np.array([self.d0]), np.array([arrived]))
        dead = not arrived and battery < 1.0
        learner = self._get_learner()
        learner.add(obs, np.array([action]), reward, next_obs, next_mask[None, :], np.array([arrived]),
                    np.array([dead]), mask[None, :])
        self.recorded += 1
        if self.recorded % self.update_every == 0 and learner.ready():
            learner.update(1)
            self.weights = learner.weights()

    def expanded_cells(self) -> int:
        """Cells examined: one per decision (the cell the robot stands on, with its 8 sensed neighbours)."""
        return self.decisions

    # ----------------------------------------------------------------- model

    def model_weights(self) -> dict[str, np.ndarray]:
        """The current evaluation-network weights (what the robot uploads)."""
        return {k: v.copy() for k, v in self.weights.items()}

    @property
    def updates(self) -> int:
        return self._learner.updates if self._learner is not None else 0

    # ----------------------------------------------------------------- internals

    def _finished(self, pos: tuple[int, int]) -> bool:
        assert self.goal is not None, "set_goal first"
        if pos == self.goal:
            return True
        if self.steps >= self.max_steps:
            self.failure = "step_budget"
            return True
        return False

    def _features(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> np.ndarray:
        assert self.goal is not None
        p = np.array([pos], dtype=np.float32)
        g = np.array([self.goal], dtype=np.float32)
        b = np.array([battery], dtype=np.float32)
        bb = np.asarray(bits, dtype=np.float32)[None, :]
        if self.features == "paper":
            return paper_features(p, g, b, bb, self._size)
        return relative_features(p, g, b, bb, np.array([self.d0], dtype=np.float32))

    def _observe(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> tuple[np.ndarray, np.ndarray]:
        return self._features(pos, bits, battery), allowed_actions(bits, self.corner_cutting)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        return numpy_forward(self.weights, obs)[0]

    def _choose(self, pos: tuple[int, int], obs: np.ndarray, mask: np.ndarray) -> int | None:
        if not mask.any():
            self.failure = "no_move"
            return None
        q = np.where(mask, self.q_values(obs), -np.inf)
        return int(np.argmax(q))

    def warm_up(self) -> None:
        """Import what the online learner needs (torch's optimisers: seconds on a loaded machine), which the first
        move of the mission would otherwise wait for. Safe on any thread: Python's import lock orders it."""
        if self.fine_tune:
            importlib.import_module("torch.optim")

    def _get_learner(self) -> CCQLearner:
        if self._learner is None:
            self._learner = CCQLearner(self.weights["fc1.weight"].shape[1], self.learner_cfg, seed=self.seed,
                                       weights=self.weights)
        return self._learner


class CCQMemoryPathfinder(CCQPathfinder):
    """bjot's variant: CCQ + a visit penalty + loop detection with A* on the sensed cells as the fallback.

    `visit_penalty` is in Q units (the network learns Q / 100) and breaks near-ties towards unvisited
    cells. The fallback starts when the robot stands on a cell for the `loop_visits`-th time, or is more
    than `escape_slack` farther from the target than its best so far (None: loops only); it plans on
    what the robot has sensed (unknown = free) and hands back as soon as the robot is closer to the
    target than it ever was (a Bug-like leave rule, so the hand-overs cannot cycle).
    """

    name = "ccq-memory"

    def __init__(self, width: int, height: int, weights: Mapping[str, np.ndarray], *, fine_tune: bool = True,
                 seed: int = 0, max_steps: int | None = None, learner: LearnerConfig | None = None,
                 update_every: int = 4, visit_penalty: float = 0.05, loop_visits: int = 2,
                 escape_slack: float | None = 0.0, corner_cutting: bool = False) -> None:
        super().__init__(width, height, weights, fine_tune=fine_tune, seed=seed, max_steps=max_steps,
                         learner=learner, update_every=update_every, corner_cutting=corner_cutting)
        self.visit_penalty = float(visit_penalty)
        self.loop_visits = int(loop_visits)
        self.escape_slack = escape_slack
        # The sensed map persists across targets: what the robot saw stays true.
        self.replanner = AStarReplanner(self.width, self.height, self.corner_cutting)
        self.visits = np.zeros((self.height, self.width), dtype=np.int32)
        self.escaping = False
        self.best_distance = math.inf
        self.escape_steps = 0
        self.loops = 0

    def set_goal(self, pos: tuple[int, int], goal: tuple[int, int], battery: float) -> None:
        super().set_goal(pos, goal, battery)
        self.replanner.set_goal(self.goal)
        self.visits[:] = 0
        self.escaping = False
        self.best_distance = math.inf

    def next_action(self, pos: tuple[int, int], bits: np.ndarray, battery: float) -> int | None:
        pos = (int(pos[0]), int(pos[1]))
        if self._finished(pos):
            return None
        self.replanner.observe(pos, bits)
        self.visits[pos[1], pos[0]] += 1
        assert self.goal is not None
        dist = math.hypot(self.goal[0] - pos[0], self.goal[1] - pos[1])
        if self.escaping and dist < self.best_distance:
            self.escaping = False  # closer than ever before the loop: the policy takes over again
        if not self.escaping and (self.visits[pos[1], pos[0]] >= self.loop_visits or (
                self.escape_slack is not None and dist > self.best_distance + self.escape_slack)):
            self.escaping = True
            self.loops += 1
        obs, mask = self._observe(pos, bits, battery)
        if self.escaping:
            action = self.replanner.next_action(pos)
            if action is None:
                self.failure = "unreachable"  # no path even with every unknown cell taken as free
                return None
            self.escape_steps += 1
        else:
            self.best_distance = min(self.best_distance, dist)
            action = self._choose(pos, obs, mask)
            if action is None:
                return None
        self._pending = (pos, action, obs, mask)
        self.steps += 1
        self.decisions += 1
        return action

    def _choose(self, pos: tuple[int, int], obs: np.ndarray, mask: np.ndarray) -> int | None:
        if not mask.any():
            self.failure = "no_move"
            return None
        visited = np.zeros(8)
        for k, (dx, dy) in enumerate(MOVES):
            nx, ny = pos[0] + dx, pos[1] + dy
            if mask[k]:
                visited[k] = self.visits[ny, nx]
        q = self.q_values(obs) - self.visit_penalty * visited
        return int(np.argmax(np.where(mask, q, -np.inf)))

    def expanded_cells(self) -> int:
        """One cell per decision plus every cell the fallback's A* expanded."""
        return self.decisions + self.replanner.expanded


# --------------------------------------------------------------------------- simulation and rollouts


@dataclass
class Episode:
    """One task driven to its end: the walked cells (start included), their length, and why it ended."""

    path: list[tuple[int, int]]
    length: float
    reached: bool
    steps: int
    battery: float
    reason: str  # arrived | out_of_energy | step_budget | unreachable | no_move | gave_up
    expanded: int = 0  # cells the pathfinder examined for this task


def simulate(pathfinder: Pathfinder, grid: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
             battery: float = FULL_ENERGY, max_steps: int | None = None, *, corner_cutting: bool | None = None
             ) -> Episode:
    """Drive `pathfinder` from start to goal on `grid` with the robot's rules; always ends.

    `corner_cutting` is the grid's move rule; by default the one the pathfinder plans with."""
    h, w = grid.shape
    rule = bool(pathfinder.corner_cutting if corner_cutting is None else corner_cutting)
    budget = max_steps if max_steps is not None else default_step_budget(w, h)
    pos = (int(start[0]), int(start[1]))
    goal = (int(goal[0]), int(goal[1]))
    path = [pos]
    length = 0.0
    expanded0 = pathfinder.expanded_cells()
    pathfinder.set_goal(pos, goal, battery)
    reason = "arrived" if pos == goal else "step_budget"
    for _ in range(budget):
        if pos == goal:
            reason = "arrived"
            break
        bits = sense(grid, pos)
        action = pathfinder.next_action(pos, bits, battery)
        if action is None:
            reason = getattr(pathfinder, "failure", None) or "gave_up"
            break
        dx, dy = MOVES[action]
        nxt = (pos[0] + dx, pos[1] + dy)
        if not allowed_actions(bits, rule)[action]:  # a pathfinder must never pick an ineligible move: a failure
            reason = "no_move"
            break
        cost = float(MOVE_COSTS[action])
        if cost > battery:
            reason = "out_of_energy"
            break
        battery -= cost
        length += cost
        pos = nxt
        path.append(pos)
        pathfinder.record_step(path[-2], action, pos, sense(grid, pos), battery, pos == goal)
    else:
        reason = "arrived" if pos == goal else "step_budget"
    return Episode(path=path, length=length, reached=pos == goal, steps=len(path) - 1, battery=battery,
                   reason=reason, expanded=pathfinder.expanded_cells() - expanded0)


def rollout_path(weights: Mapping[str, np.ndarray], known_grid: np.ndarray, start: tuple[int, int],
                 goal: tuple[int, int], battery: float, max_steps: int, *, variant: str | None = None,
                 corner_cutting: bool = False) -> tuple[list[tuple[int, int]], float, bool]:
    """Roll a CCQ model out greedily (masked, no learning) on `known_grid` (the AP's knowledge map).

    known_grid: 1 = obstacle; anything else (0 free, -1 unknown) is taken as free, as the AP assumes.

    variant: "ccq" or "ccq-memory"; by default the one its features belong to (paper -> ccq,
    relative -> ccq-memory). `corner_cutting`: the move rule. Returns (walked cells including start, length,
    reached).
    """
    in_dim = check_weights(weights)
    if variant is None:
        variant = "ccq" if features_for_dim(in_dim) == "paper" else "ccq-memory"
    h, w = known_grid.shape
    pf = _construct(variant, w, h, weights, seed=0, fine_tune=False, max_steps=max_steps,
                    corner_cutting=corner_cutting)
    ep = simulate(pf, (np.asarray(known_grid) == 1).astype(np.uint8), start, goal, battery, max_steps)
    return ep.path, ep.length, ep.reached


# --------------------------------------------------------------------------- factory


def _construct(name: str, width: int, height: int, weights: Mapping[str, np.ndarray], seed: int, fine_tune: bool,
               max_steps: int | None, corner_cutting: bool = False) -> CCQPathfinder:
    if name == "ccq":
        return CCQPathfinder(width, height, weights, fine_tune=fine_tune, seed=seed, max_steps=max_steps,
                             corner_cutting=corner_cutting)
    if name == "ccq-memory":
        return CCQMemoryPathfinder(width, height, weights, fine_tune=fine_tune, seed=seed, max_steps=max_steps,
                                   corner_cutting=corner_cutting)
    raise ConfigError(f"unknown CCQ pathfinder {name!r}; expected ccq or ccq-memory")


def fine_tune_config(metadata: Mapping[str, str]) -> LearnerConfig:
    """The on-robot learner: batch 32 (paper), lr `FINE_TUNE_LR`, γ and advantage-learning α of pre-training."""
    cfg = LearnerConfig(batch_size=32, buffer_size=20_000, lr=FINE_TUNE_LR)
    try:
        update = {k: float(metadata[k]) for k in ("gamma", "advantage_learning") if k in metadata}
    except ValueError as e:
        raise ConfigError(f"CCQ checkpoint metadata holds a non-numeric learner setting: {e}") from None
    return cfg.model_copy(update=update)


def make_pathfinder(name: str, width: int, height: int, seed: int, checkpoint: str | Path | None = None, *,
                    fine_tune: bool = True, max_steps: int | None = None, corner_cutting: bool = False) -> Pathfinder:
    """The robot's pathfinder by name: "ccq" (default checkpoint ccq.safetensors), "ccq-memory", "astar-replan";
    `corner_cutting` is the world's move rule."""
    if name == "astar-replan":
        return AStarReplanPathfinder(width, height, corner_cutting=corner_cutting)
    if name not in DEFAULT_CHECKPOINTS:
        raise ConfigError(f"unknown pathfinder {name!r}; expected one of {', '.join(PATHFINDERS)}")
    weights, meta = load_checkpoint(checkpoint if checkpoint is not None else DEFAULT_CHECKPOINTS[name])
    pf = _construct(name, width, height, weights, seed=seed, fine_tune=fine_tune, max_steps=max_steps,
                    corner_cutting=corner_cutting)
    pf.learner_cfg = fine_tune_config(meta)
    return pf
