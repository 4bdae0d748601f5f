"""Anytime allocation: a fast plan now, the learned allocator trained in the background, its plan taken later
only when it beats the plan in force on the robots' current states (docs/allocation.md, "Anytime allocation").

`BackgroundTraining` runs one allocator call on a worker thread, so the AP's loop keeps dispatching and
re-planning while MHDQN trains. `commit_problem` and `learned_orders` are pure: they build the problem a trained
net re-plans from (each robot's leg in progress kept as its first task, so no rescue under way is dropped or done
twice) and turn its plan back into per-robot victim orders.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from edge.allocation import Allocation, AllocationProblem, Allocator

log = logging.getLogger("bjot.ap")


class BackgroundTraining:
    """`allocator.allocate(problem, seed)` on a daemon thread. Read `result` / `error` once `done()`."""

    def __init__(self, allocator: Allocator, problem: AllocationProblem, seed: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """`clock`: the AP's (how long the training ran, for the report)."""
        self.allocator, self.problem, self.seed, self.clock = allocator, problem, seed, clock
        self.result: Allocation | None = None
        self.error: BaseException | None = None
        self.started_at = clock()
        self.finished_at: float | None = None
        self._thread = threading.Thread(target=self._run, name="allocator-training", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.result = self.allocator.allocate(self.problem, seed=self.seed)
        except Exception as exc:  # reported by the AP's loop; the plan in force stays
            self.error = exc
        finally:
            self.finished_at = self.clock()

    def done(self) -> bool:
        return not self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return self.done()


def commit_problem(trained_on: AllocationProblem, positions: dict[int, tuple[float, float]],
                   batteries: dict[int, float], open_victims: list[int],
                   committed: dict[int, int]) -> AllocationProblem:
    """The problem a trained allocator re-plans from now: the same robots, victims and stations it trained on;
    each robot where it will be after its committed task (the victim it is walking to) with the battery that leg
    leaves (straight-line estimate, never below 0); every victim not open, or committed, counted as visited."""
    ids = list(trained_on.robot_ids or range(trained_on.n_robots))
    victims = trained_on.victims
    pos = np.array([positions[r] for r in ids], dtype=np.float64)
    energy = np.array([batteries[r] for r in ids], dtype=np.float64)
    visited = np.ones(trained_on.n_victims, dtype=bool)
    visited[open_victims] = False
    for i, r in enumerate(ids):
        v = committed.get(r)
        if v is None:
            continue
        leg = math.hypot(*(victims[v] - pos[i]))
        energy[i] = max(0.0, energy[i] - leg - trained_on.rescue_of(v))
        pos[i] = victims[v]
        visited[v] = True
    out = replace(trained_on, robot_positions=pos, robot_energy=energy, visited=visited)
    out._dist = None  # the cached distances were for the old positions
    return out


def learned_orders(allocation: Allocation, robot_ids: list[int], n_victims: int, open_victims: set[int],
                   committed: dict[int, int]) -> dict[int, list[int]]:
    """Per robot id: its committed victim first, then the allocation's open victims in its order."""
    orders: dict[int, list[int]] = {}
    for r, seq in zip(robot_ids, allocation.sequences, strict=True):
        head = [committed[r]] if r in committed else []
        orders[r] = head + [int(t) for t in seq if int(t) < n_victims and int(t) in open_victims
                            and int(t) not in head]
    return orders


def switch_decision(in_force: float, unplaced_in_force: int, learned: float, unplaced_learned: int,
                    margin: float) -> tuple[bool, str]:
    """Whether a learned plan replaces the plan in force (both estimated on the same current states), and why."""
    if unplaced_learned > unplaced_in_force:
        return False, f"it leaves {unplaced_learned} victims unplaced against {unplaced_in_force}"
    if unplaced_learned < unplaced_in_force:
        return True, f"it places {unplaced_in_force - unplaced_learned} more victims"
    if learned < in_force * (1.0 - margin):  # strictly: a plan no better (0.0 against 0.0) is no new version
        return True, f"estimate {learned:.1f} < {in_force:.1f} of the plan in force (margin {margin:.0%})"
    return False, f"estimate {learned:.1f} not below {in_force:.1f} of the plan in force by {margin:.0%}"


def training_summary(job: BackgroundTraining) -> dict[str, Any]:
    """For the plan record: how long the background training ran, on what."""
    took = (job.finished_at or job.clock()) - job.started_at
    return {"seconds": round(took, 2), "victims": int((~job.problem.visited).sum()), "robots": job.problem.n_robots}
