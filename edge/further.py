"""Joint training (Algorithm 1, lines 16-18) at the lead: once the first round is done and the robots' CCQ models
are back (or `model_wait_s` has passed), path costs from the fleet model rolled out on the knowledge map, and the
pre-trained allocator trained further on them; the pre-trained and the further-trained plans compared on the same
problem (report.json `joint`).

Pure apart from the training it runs: the time is an argument or the injected clock (how long it took). The
training runs on a thread of its own (`start`), so that the AP's loop keeps turning through it (statuses, chunks,
liveliness: seconds of training at the default size were seconds of a deaf AP); the lead plans nothing meanwhile,
since it trains the planner's own allocator (edge/lead.py).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Any

import numpy as np

from common.config import MissionConfig
from common.world import build_world
from edge.joint import ccq_cost_matrix, evaluate_allocation, fleet_model
from edge.model_receiver import ReceivedModel
from edge.replanning import Planner
from edge.view import APView

log = logging.getLogger("bjot.ap")


class JointTraining:
    def __init__(self, cfg: MissionConfig, pid: int, view: APView, planner: Planner,
                 clock: Callable[[], float]) -> None:
        self.cfg, self.pid, self.view, self.planner, self.clock = cfg, pid, view, planner, clock
        self.received: dict[int, ReceivedModel] = {}  # robot -> its latest complete model
        self.result: dict[str, Any] | None = None  # report.json `joint`: None until trained or skipped
        self.wait_since: float | None = None
        self._thread: threading.Thread | None = None

    @property
    def done(self) -> bool:
        """Trained, or skipped (and why: `result`)."""
        return self.result is not None

    def wanted(self) -> bool:
        cfg = self.cfg
        return (cfg.allocation.further_training and cfg.model.upload and self.planner.first_problem is not None
                and cfg.robot.pathfinder.startswith("ccq"))

    def expected(self, now: float) -> set[int]:
        """The robots of the plan in force still alive: whose models joint training waits for."""
        view = self.view
        assert view.plan is not None
        return {r for r in view.plan_robots(view.plan) if not view.members.robot_lost(r, now)}

    def models_in(self, now: float) -> bool:
        """Every robot of the plan still alive has sent its model, or we waited long enough."""
        expected = self.expected(now)
        if expected <= set(self.received):
            return True
        if self.wait_since is None:
            self.wait_since = now
        if now - self.wait_since >= self.cfg.model_wait_s:
            log.warning("AP %d: models of robots %s did not arrive in %.0f s: training on the %d received",
                        self.pid, sorted(expected - set(self.received)), self.cfg.model_wait_s, len(self.received))
            return True
        return False

    def announcement(self) -> tuple[str, int, int]:
        """The phase published while it trains (its budget, when the allocator has one)."""
        steps = int(getattr(self.planner.allocator, "fine_tune_steps", 0) or 0)
        return (f"further training ({steps:,} decisions)" if steps else "further training", 0, 0)

    def start(self) -> None:
        """`train` on a thread of its own (once): what it reads is taken now, on the loop's thread."""
        if self._thread is not None:
            return
        view = self.view
        assert view.knowledge is not None
        received = dict(self.received)
        grid = view.knowledge.grid.copy() if self.cfg.allocation.ap_map == "knowledge" else None
        known = view.knowledge.known_obstacles
        self._thread = threading.Thread(target=self._train_guarded, args=(received, grid, known),
                                        name="further-training", daemon=True)
        self._thread.start()

    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _train_guarded(self, received: dict[int, ReceivedModel], grid: np.ndarray | None, known: int) -> None:
        try:
            self.train(received, grid, known)
        except Exception as exc:  # the mission completes without it, and says why
            log.error("AP %d: further training failed: %s: %s", self.pid, type(exc).__name__, exc)
            self.result = {"skipped": f"further training failed: {type(exc).__name__}: {exc}"[:300]}

    def train(self, received: dict[int, ReceivedModel] | None = None, grid: np.ndarray | None = None,
              known_obstacles: int | None = None) -> None:
        """Path costs from the received CCQ models on the knowledge map; the allocator trained on them. `received`,
        `grid` (the knowledge map's cells) and `known_obstacles`: what `start` took on the loop's thread (default:
        read now)."""
        from policy.ccq_pathfinder import rollout_path  # torch-only, as in edge.ap.initial_model

        planner, view = self.planner, self.view
        assert planner.first_problem is not None and view.knowledge is not None
        received = dict(self.received) if received is None else received
        known_obstacles = view.knowledge.known_obstacles if known_obstacles is None else known_obstacles
        if planner.first_allocation is None:  # a lead that took over, whose background training failed
            self.result = {"skipped": "no pre-trained plan of the first problem: its background training failed"}
            return
        if not received:
            self.result = {"skipped": "no CCQ model was received"}
            return
        t0 = self.clock()
        weights = fleet_model([m.tensors for m in received.values()])
        if grid is None:
            grid = view.knowledge.grid if self.cfg.allocation.ap_map == "knowledge" else build_world(self.cfg).grid
        first = planner.first_problem
        points = np.concatenate([first.robot_positions, first.targets()])
        rule = self.cfg.world.corner_cutting
        costs = ccq_cost_matrix(weights, grid, points, first.n_robots, partial(rollout_path, corner_cutting=rule),
                                corner_cutting=rule, clock=self.clock)
        planner.cost_model = costs.cost_model()
        problem = replace(first, cost=planner.cost_model, b_re=0.0)  # further training: no b_re
        pre = evaluate_allocation(problem, planner.first_allocation)
        t1 = self.clock()
        further = planner.allocator.allocate(problem, seed=self.cfg.seed)
        train_s = self.clock() - t1
        self.result = {
            "ap_map": self.cfg.allocation.ap_map,
            "models_used": sorted(received),
            "known_obstacles": known_obstacles,
            "rollouts": costs.rollouts, "rollouts_reached": costs.reached,
            "rollout_ratio_to_euclidean": round(costs.ratio_median, 4),
            "cost_seconds": round(costs.seconds, 2), "train_seconds": round(train_s, 2),
            "pretrained": pre, "further_trained": evaluate_allocation(problem, further),
            "estimates": [[a[0], a[1], b[0], b[1], round(v, 3)] for (a, b), v in list(costs.estimates.items())[:4000]],
        }
        log.info("AP %d: further training with CCQ costs (%d rollouts, %.1f s): travel %.1f -> %.1f",
                 self.pid, costs.rollouts, self.clock() - t0, pre["total_travel"],
                 self.result["further_trained"]["total_travel"])
