"""The AP (edge access point) process.

Every AP hears every robot's status and events. The lead AP (the lowest AP id alive) groups the
robots, runs the allocator and publishes the plan to the other APs over the cable link; each AP
dispatches its own group's task sequences over the wireless link and re-sends them until the
robot's status shows it has them. When every robot is done and victims remain, the lead
re-allocates the remaining victims. The lead declares the mission complete.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from common import wire
from common.config import MissionConfig
from common.errors import ConfigError
from common.resend import Backoff, ControlNumbers, Resend
from common.role import RoleProcess
from common.transport import Bus, Inbound, Presence
from common.trust import MAX_SEQ_STEP, MAX_VERSION, MAX_VERSION_STEP, id_in_key, next_version
from common.world import FULL_ENERGY, RESCUE_COST_MAX, build_world, octile
from edge.allocation import Allocation, AllocationProblem, CostModel, allocator_options, make_allocator
from edge.anytime import BackgroundTraining, commit_problem, learned_orders, switch_decision, training_summary
from edge.claims import RESCUE_REACH, RobotTrail, SpeedBound, beyond_reach_refuted, chebyshev, top_speed
from edge.grouping import group_robots
from edge.joint import KnowledgeMap, ccq_cost_matrix, evaluate_allocation, fleet_model
from edge.model_checks import OffLoop
from edge.model_receiver import ModelReceiver, ReceivedModel
from edge.planning import FleetPlan, RobotPlanState, knowledge_distances, plan_routes

log = logging.getLogger("bjot.ap")

#: Re-sends (docs/wire.md "What is re-sent"): a robot's tasks until its status shows their allocation version; the
#: lead's plan until every robot alive in it shows its version (a robot takes tasks only with their plan, from
#: the AP the plan names, so that also says each robot's AP had it); mission_complete until the launcher's stop.
#: Each backs off while its receiver says nothing and stops after `max_silent` such sends; a robot whose status
#: shows it lacks the version (its tasks or the plan lost on a lossy link) gets both again at the first gap.
TASKS_BACKOFF = Backoff(first_s=1.5, factor=2.0, cap_s=8.0, max_silent=4)
PLAN_BACKOFF = Backoff(first_s=2.0, factor=2.0, cap_s=16.0, max_silent=5)
COMPLETE_BACKOFF = Backoff(first_s=3.0, factor=2.0, cap_s=12.0, max_silent=4)
#: Once every robot alive has reported, the first plan waits until no new robot has reported for this long
#: (robots still starting; at most `join_timeout_s` from the first report).
JOIN_GRACE_S = 10.0
#: Robots that report after the plan they could have been in (a fleet still starting, a robot restarted fresh):
#: the lead re-plans the open victims over every robot once no new one has reported for `JOINER_SETTLE_S`, or
#: `JOINER_MAX_WAIT_S` after the first of them, and takes that plan if it ends the mission sooner.
JOINER_SETTLE_S = 3.0
JOINER_MAX_WAIT_S = 15.0
#: The lead AP sends its phase to the launcher this often (and at every change), and logs it this often.
PHASE_EVERY_S = 2.0
PHASE_LOG_S = 10.0
#: Anytime mode: a safety cap on the first plan's local search (about 0.6 s for 48 victims on the idle dev machine;
#: the search ends by itself, so the plan does not depend on speed unless the cap acts).
FAST_PLAN_SECONDS = 20.0
#: Anytime mode: every victim is rescued and the background pre-training still runs. The lead waits for it, so
#: that joint training (Algorithm 1) follows: its training stops at `allocation.pretrain_seconds`, and set-up and
#: the learned plan's rollout come on top (128 robots, 384 victims: 13 s idle; the whole training ran past 210 s
#: beside 137 processes), so the wait is twice that cap plus this slack; past it the mission completes without
#: joint training, and says so.
PRETRAIN_WAIT_SLACK_S = 30.0
#: Refusal codes that carry a proof that no robot can do the victim (the robot's known map is a lower bound).
PROOF_CODES = ("beyond_reach",)
#: The most statuses a robot sends per status period (edge/ap.py `_seq_bound`): one per period, one per new plan,
#: one per end of a walk, with room to spare.
SEQ_PER_PERIOD = 4.0
#: The model receiver's counts that are refusals of edge/model_checks.py (report.json `refused.by_type.model`).
MODEL_REFUSALS = ("tensors_mismatch", "shape_mismatch", "too_large", "version_ahead")
#: A robot that refused one victim this many times (from wherever it stood) is not offered it again in the mission.
MAX_REFUSALS_PER_VICTIM = 3
#: Robot states that take a robot out of every plan: run dry, or stranded before its first charge with no station
#: within its battery (it stopped with energy left; optimistic distances only grow, so it stays so).
OUT_OF_SERVICE = ("out_of_energy", "stuck")


@dataclass
class MissionState:
    """What an AP knows of the mission (pure bookkeeping, no I/O).

    A victim is given up only with a proof that no full battery can reach it (`give_up`); a refusal
    without one only keeps that robot from being offered the victim again in the same state.
    """

    n_victims: int = 0
    rescued: dict[int, int] = field(default_factory=dict)  # victim -> robot that rescued it first
    duplicate_rescues: int = 0
    given_up: dict[int, str] = field(default_factory=dict)
    proofs: dict[int, dict[str, Any]] = field(default_factory=dict)
    #: victim -> robot -> the robot's (x, y) when it refused or had the victim taken back
    refused: dict[int, dict[int, tuple[int, int] | None]] = field(default_factory=dict)
    refusals: list[dict[str, Any]] = field(default_factory=list)

    def record_rescue(self, victim: int, robot: int) -> bool:
        if not 0 <= victim < self.n_victims:
            return False
        if victim in self.rescued:
            if self.rescued[victim] != robot:
                self.duplicate_rescues += 1
            return False
        self.rescued[victim] = robot
        self.given_up.pop(victim, None)
        self.proofs.pop(victim, None)
        return True

    def record_refusal(self, victim: int, robot: int, where: tuple[int, int] | None, record: dict[str, Any]) -> bool:
        """Note that `robot` will not take `victim` from `where`; False if the victim is not open any more."""
        if not 0 <= victim < self.n_victims or victim in self.rescued or victim in self.given_up:
            return False
        by = self.refused.setdefault(victim, {})
        times = 1 + sum(1 for r in self.refusals if r.get("robot") == robot and r.get("victim") == victim)
        # Refused from where it stands, it may be offered again elsewhere; refused this often, not in this mission.
        by[robot] = None if times >= MAX_REFUSALS_PER_VICTIM or by.get(robot, ()) is None else where
        self.refusals.append(record)
        return True

    def give_up(self, victim: int, reason: str, proof: dict[str, Any]) -> None:
        if victim not in self.rescued:
            self.given_up[victim] = reason
            self.proofs[victim] = proof

    def forbidden(self, positions: dict[int, tuple[int, int]]) -> dict[int, set[int]]:
        """Victim -> robots not to offer it to: those that refused it and stand where they refused it, and those
        it was taken back from by the watchdog (position None: for good)."""
        return {v: {r for r, at in by.items() if at is None or positions.get(r) == at}
                for v, by in self.refused.items()}

    def refusers(self, positions: dict[int, tuple[int, int]]) -> dict[int, set[int]]:
        """Victim -> robots that refused it with a reason and stand where they refused it, and those the watchdog
        took it back from (they tried, and made no progress for `watchdog_s`): a tether proof needs every robot
        among them."""
        return {v: {r for r, at in by.items() if at is None or positions.get(r) == at}
                for v, by in self.refused.items()}

    def tried(self) -> dict[int, set[int]]:
        """Victim -> every robot that refused it or had it taken back, wherever it stood: a victim no robot can
        prove a route for is offered first to a robot that has not tried it."""
        return {v: set(by) for v, by in self.refused.items()}

    def remaining(self) -> list[int]:
        return [v for v in range(self.n_victims) if v not in self.rescued and v not in self.given_up]


def initial_model(cfg: MissionConfig) -> dict[str, np.ndarray] | None:
    """The shared pre-trained CCQ model every robot starts from: the last-resort fallback for lost chunks."""
    if not cfg.robot.pathfinder.startswith("ccq"):
        return None
    # torch-only (CCQ robots): an AP of an A* mission never loads torch
    from robot.ccq import load_checkpoint
    from robot.ccq_pathfinder import DEFAULT_CHECKPOINTS

    path = DEFAULT_CHECKPOINTS.get(cfg.robot.pathfinder)
    if path is None or not path.exists():
        return None
    return load_checkpoint(path)[0]


class APProcess(RoleProcess):
    role = "ap"

    @classmethod
    def check_id(cls, cfg: MissionConfig, pid: int) -> None:
        if not 0 <= pid < cfg.aps:
            raise ConfigError(f"AP id {pid} outside 0..{cfg.aps - 1}")

    def __init__(self, cfg: MissionConfig, pid: int, bus: Bus) -> None:
        super().__init__(cfg, pid, bus)
        self.poi: wire.PoiMessage | None = None
        self.status: dict[int, wire.StatusMessage] = {}
        self.alive_aps: set[int] = {pid}
        self.alive_robots: set[int] = set()
        self.gone_since: dict[tuple[str, int], float] = {}
        self.state = MissionState()
        self.plan: wire.PlanMessage | None = None
        self.plans: list[dict[str, Any]] = []
        self.task_resends: dict[int, tuple[int, Resend]] = {}  # robot -> (allocation version, its re-send state)
        self.plan_resend: tuple[int, Resend] | None = None  # this AP's own plan in force: (version, re-send state)
        self.complete_resend: Resend | None = None
        self.control_numbers = ControlNumbers()  # seq of this AP's control messages (a repeat keeps its number)
        self.small_sends = {"tasks": 0, "tasks_repeats": 0, "plan": 0, "plan_repeats": 0, "mission_complete": 0}
        self._now = time.monotonic()  # the current tick's time (tick(now): a benchmark's fake clock)
        self.first_dispatch_mono: dict[int, float] = {}  # robot -> time.monotonic() of its first tasks message
        self.heard_at: dict[int, float] = {}  # robot -> when its first status was accepted
        self.planned_for: set[int] = set()  # robots some plan (made, adopted, or weighed) was made with
        self.all_done_since: float | None = None
        self.completed_at: float | None = None
        self._next_poi_query = 0.0
        self._phase_name = ""  # the phase last published (`phase`), and when it is due again
        self._next_phase = 0.0
        self._next_phase_log = 0.0
        self.allocator = make_allocator(cfg.allocation.algorithm, **allocator_options(cfg.allocation, cfg.seed))
        # Anytime mode (the default) with a learned allocator: the first plan comes from a fast heuristic, and the
        # learned one trains in the background (`background`) and replaces it only where it is better.
        self.anytime = cfg.allocation.mode == "anytime" and hasattr(self.allocator, "replan")
        self.fast_allocator = make_allocator("nn2opt", time_limit_s=FAST_PLAN_SECONDS)
        self.background: BackgroundTraining | None = None
        self.background_done = False
        self._all_rescued_at: float | None = None
        self.candidates: list[dict[str, Any]] = []  # learned plans weighed against the plan in force
        self.poi_at: float | None = None
        # Every AP hears every robot's uploads and keeps every model, so any AP can take over as lead;
        # peer-mean recovery uses the robots of the same group.
        self.models = ModelReceiver(self.bus, cfg.model, robots=None, initial=initial_model(cfg),
                                    output_dir=cfg.output_dir)
        self.received: dict[int, ReceivedModel] = {}
        self.model_poll = OffLoop(f"ap-{pid}-models")
        self.knowledge: KnowledgeMap | None = None
        self.first_problem: AllocationProblem | None = None
        self.first_allocation: Allocation | None = None
        self.cost_model: CostModel | None = None
        self.joint: dict[str, Any] | None = None
        self._joint_wait_since: float | None = None
        self.started_at = time.monotonic()
        self.last_charge: dict[int, int] = {}  # robot -> target id of the station it last charged at
        self.stations_charged: set[int] = set()  # target ids of every station a robot has charged at
        self.returned: dict[int, str] = {}  # victims to re-plan now -> why
        self.taken_back: set[int] = set()  # robots whose tasks were taken back (lost, dry, watchdog) in this plan
        self.progress: dict[int, tuple[float, tuple[int, int, int], float]] = {}  # robot -> (since, key, best dist)
        self.watchdog_events: list[dict[str, Any]] = []
        self._next_no_robot_log = 0.0
        self.adopted: list[dict[str, Any]] = []  # plans other APs made, as this AP received them
        self._to_estimate: list[tuple[dict[str, Any], wire.PlanMessage]] = []  # adopted plans not costed yet
        self._futile_key: tuple | None = None
        self.trails: dict[int, RobotTrail] = {}  # robot -> its reported (steps, position) points
        self.own_versions: set[int] = set()  # plan versions this AP made (its own plans come back to it)
        self.refused_claims: set[tuple[int, int]] = set()  # (robot, victim) rescue claims refused
        self.unverified_claims: list[dict[str, int]] = []  # claims in the first status heard: nothing to check
        # Steps bounded by elapsed time at the robot's top speed (edge/claims.py SpeedBound), per robot.
        self.speed = top_speed(cfg.robot.step_delay_s)
        self.speed_bounds: dict[int, SpeedBound] = {}
        self.seq_bounds: dict[int, SpeedBound] = {}  # status numbers bounded by time the same way
        self.assigned_ever: dict[int, set[int]] = {}  # robot -> every victim a plan this AP knows gave it
        self.deferred_claims: set[tuple[int, int]] = set()  # (robot, victim) claims no known plan gave it (yet)
        self.refuted_proofs: list[dict[str, Any]] = []  # beyond_reach claims this AP's own map refutes

    @property
    def is_lead(self) -> bool:
        """The lowest AP id alive, or gone for less than its grace time (a router restart is not a loss)."""
        now = time.monotonic()
        recent = {a for (role, a), t in self.gone_since.items() if role == "ap" and now - t <= self.cfg.ap_lost_s}
        return self.pid == min(self.alive_aps | recent)

    def setup(self) -> None:
        self.bus.subscribe(self.keys.poi())
        self.bus.subscribe(self.keys.status())
        self.bus.subscribe(self.keys.event())
        self.bus.subscribe(self.keys.knowledge())
        self.bus.subscribe(self.keys.plan())
        self.bus.watch_presence("*")
        self.models.subscribe()

    # ----------------------------------------------------------------- inbound

    def handle(self, item: Inbound | Presence) -> None:
        if isinstance(item, Presence):
            if self.presence_in_range(item):
                self._presence(item)
            return
        if self.models.handle(item):
            return
        msg = item.message
        if isinstance(msg, wire.PoiMessage):
            if (len(msg.victims), len(msg.stations)) != (self.cfg.victims, self.cfg.n_stations):
                self.refusals.refuse("poi", "not this mission's victims and stations",
                                     f"{len(msg.victims)} victims, {len(msg.stations)} stations")
            elif self.poi is not None and msg != self.poi:
                # Plans and rescues index the PoI set in force: one that changes under them is refused.
                self.refusals.refuse("poi", "differs from the PoI set in force", f"v{msg.version}")
            elif self.poi is None:
                self.poi = msg
                if self.poi_at is None:
                    self.poi_at = round(time.monotonic() - self.started_at, 3)
                self.state.n_victims = len(msg.victims)
                self.knowledge = KnowledgeMap(msg.width, msg.height)
                for rid in [r for r, st in self.status.items() if not self._on_map(st.x, st.y)]:
                    self.refusals.refuse("status", "position off the map", f"robot {rid}")
                    del self.status[rid]  # heard before the map was known
        elif isinstance(msg, wire.KnowledgeMessage):
            if self.knowledge is not None and self._robot_sender_ok("knowledge", msg.robot_id, item.key):
                self.knowledge.add(msg.obstacles)
        elif isinstance(msg, wire.StatusMessage):
            self._on_status(msg, item.key)
        elif isinstance(msg, wire.EventMessage):
            self._on_event(msg, item.key)
        elif isinstance(msg, wire.PlanMessage):
            if not self._plan_plausible(msg, item.key):
                return
            # Ties (two APs both believed they led, e.g. across a router restart) go to the lower AP id.
            if self.plan is None or (msg.allocation_version, -msg.ap_id) > (self.plan.allocation_version,
                                                                              -self.plan.ap_id):
                self._adopt_plan(msg)
                if msg.ap_id != self.pid:
                    self._keep_others_plan(msg)

    def _keep_others_plan(self, msg: wire.PlanMessage) -> None:
        """Another AP's plan, just adopted: what this AP needs if it takes over, and the plan for the report."""
        if self.anytime and self.first_problem is None and self.poi is not None:
            # What the lead pre-trains on, as this AP sees it: if it takes over, Algorithm 1 goes on here.
            self.first_problem = self._current_problem(
                [r for r in self._plan_robots(msg) if r in self.status], self.state.remaining())
        if not any(p["version"] == msg.allocation_version for p in self.plans):
            # Kept here too, so the report has it whichever AP leads at the end.
            self.adopted.append({"version": msg.allocation_version, "algorithm": msg.algorithm,
                                 "by_ap": msg.ap_id, "adopted": True,
                                 "sequences": {str(r): [int(t) for t in msg.sequence(r)]
                                               for r in range(len(msg.groups)) if len(msg.sequence(r))}})
            self._to_estimate.append((self.adopted[-1], msg))  # after its tasks are out: see tick

    def _presence(self, p: Presence) -> None:
        alive = self.alive_aps if p.role == "ap" else self.alive_robots if p.role == "robot" else None
        if alive is None:
            return
        if p.alive:
            if p.pid not in alive and (p.role, p.pid) != ("ap", self.pid):
                self._rearm_resends(p.role, p.pid)  # a process (re)started: what it had may be lost
            alive.add(p.pid)
            if self.gone_since.pop((p.role, p.pid), None) is not None and p.role == "robot":
                self.models.forget_versions(p.pid)  # a restarted robot numbers its models afresh
                self.taken_back.discard(p.pid)
        elif (p.role, p.pid) != ("ap", self.pid):
            alive.discard(p.pid)
            self.gone_since[(p.role, p.pid)] = time.monotonic()
            log.warning("AP %d: %s %d left", self.pid, p.role, p.pid)

    def _rearm_resends(self, role: str, pid: int) -> None:
        """A robot or AP came (back): the plan goes out again at once, and so do the robot's tasks."""
        if self.plan_resend is not None:
            self.plan_resend[1].rearm(owed=role == "ap")  # an AP acknowledges nothing: it gets one copy
        if role == "robot" and pid in self.task_resends:
            self.task_resends[pid][1].rearm()

    def _gone_for(self, role: str, pid: int, now: float) -> float:
        """Seconds since a process's liveliness token vanished (0 while it is alive)."""
        t = self.gone_since.get((role, pid))
        return 0.0 if t is None else now - t

    def _robot_lost(self, rid: int, now: float) -> bool:
        """A robot without a liveliness token for `robot_lost_s`: since its token vanished, or, for one this AP
        never saw alive (it died before this AP started), since this AP started."""
        if rid in self.alive_robots:
            return False
        since = self.gone_since.get(("robot", rid), self.started_at)
        return now - since > self.cfg.robot_lost_s

    def _check_lost_aps(self, now: float) -> None:
        """Hand the robots of an AP gone past its grace time to the APs still alive (lead only)."""
        if self.plan is None:
            return
        owners = {int(self.plan.groups[r]) for r in self._plan_robots(self.plan)}
        lost = {a for a in owners if a not in self.alive_aps and self._gone_for("ap", a, now) > self.cfg.ap_lost_s}
        if lost:
            log.warning("AP %d: APs %s lost: taking over their robots", self.pid, sorted(lost))
            self._regroup_after_ap_loss()

    # ----------------------------------------------------------------- checks on what robots and APs say

    def _robot_sender_ok(self, msg_type: str, rid: int, key: str) -> bool:
        """A robot id of this mission, the one its key names."""
        if not 0 <= rid < self.cfg.robots:
            self.refusals.refuse(msg_type, "robot id outside the mission", f"robot {rid}")
            return False
        if id_in_key(key, "robot") != rid:
            self.refusals.refuse(msg_type, "robot id differs from its key", f"robot {rid} on {key}")
            return False
        return True

    def _plan_plausible(self, msg: wire.PlanMessage, key: str) -> bool:
        """A plan from an AP of this mission, on that AP's own key, for this fleet, a plausible version step
        ahead; a plan in this AP's own name that it never made is refused and overtaken by its own."""
        v = msg.allocation_version
        if msg.ap_id >= self.cfg.aps or id_in_key(key, "ap") != msg.ap_id:
            self.refusals.refuse("plan", "ap id outside the mission or differs from its key", f"AP {msg.ap_id}")
            return False
        if len(msg.groups) != self.cfg.robots or (len(msg.groups) and int(msg.groups.max()) >= self.cfg.aps):
            self.refusals.refuse("plan", "groups do not fit the mission", f"{len(msg.groups)} robots")
            return False
        if self.poi is not None and len(msg.targets) and int(msg.targets.max()) >= len(self.poi.targets):
            self.refusals.refuse("plan", "target id outside the PoI set")
            return False
        if msg.ap_id == self.pid:
            if v not in self.own_versions:
                self.refusals.refuse("plan", "in this AP's name, never made by it", f"v{v}")
                self._overtake(v)
            return False  # its own plans come back to it: nothing to adopt
        known = self.plan.allocation_version if self.plan is not None else 0
        if v > min(known + MAX_VERSION_STEP, MAX_VERSION):
            self.refusals.refuse("plan", "version jump", f"v{v} after v{known}")
            return False
        return True

    def _overtake(self, forged_version: int) -> None:
        """Someone published a plan in this AP's name: as lead, publish the plan in force again under a version
        above it (if plausible), so that robots and APs that took the forgery come back."""
        known = self.plan.allocation_version if self.plan is not None else 0
        if not self.is_lead or self.plan is None or self.plan.ap_id != self.pid or forged_version <= known:
            return
        if forged_version > min(known + MAX_VERSION_STEP, MAX_VERSION - 1):
            return  # an implausible version: no robot or AP takes it
        plan = wire.PlanMessage(self.pid, forged_version + 1, self.plan.algorithm, self.plan.groups,
                                self.plan.targets, self.plan.offsets)
        log.warning("AP %d: a plan v%d in this AP's name: the plan in force again as v%d", self.pid, forged_version,
                    plan.allocation_version)
        self.plans.append({"version": plan.allocation_version, "algorithm": "overtake", "seconds": 0.0,
                           "total_travel": None, "reason": f"a forged plan v{forged_version} in this AP's name"})
        self._send_plan(plan)

    def _send_plan(self, plan: wire.PlanMessage) -> None:
        """Adopt and publish one of this AP's own plans."""
        self.own_versions.add(plan.allocation_version)
        self._adopt_plan(plan)
        self.bus.publish(self.keys.plan(self.pid), plan, receiver="ap")
        self.small_sends["plan"] += 1
        resend = Resend(PLAN_BACKOFF)
        resend.sent(self._now)
        self.plan_resend = (plan.allocation_version, resend)

    def _on_map(self, x: int, y: int) -> bool:
        """Whether (x, y) is a cell of the mission's map (unknown before the PoIs: then every cell is)."""
        k = self.knowledge
        return k is None or (0 <= int(x) < k.width and 0 <= int(y) < k.height)

    def _on_status(self, msg: wire.StatusMessage, key: str) -> None:
        rid = msg.robot_id
        if not self._robot_sender_ok("status", rid, key):
            return
        prev = self.status.get(rid)
        restarted = False
        if prev is not None:
            # A robot process that restarted numbers its statuses afresh (lower) and holds no allocation yet.
            restarted = msg.allocation_version < 0 and msg.seq <= prev.seq
            if msg.seq <= prev.seq and not restarted:
                return  # an old one, overtaken on the way
            if msg.seq > prev.seq + MAX_SEQ_STEP:
                self.refusals.refuse("status", "sequence jump", f"robot {rid} seq {msg.seq} after {prev.seq}")
                return
            if not restarted and not self._seq_bound(rid).allows(int(msg.seq), time.monotonic()):
                # a status far ahead of the robot's pace would make its genuine ones look old, for minutes
                self.refusals.refuse("status", "sequence ahead of the robot's pace",
                                     f"robot {rid} seq {msg.seq} after {prev.seq}")
                return
        if not self._on_map(msg.x, msg.y):  # a route planned from there would index outside the map
            self.refusals.refuse("status", "position off the map", f"robot {rid} at ({msg.x},{msg.y})")
            return
        # a move costs at most sqrt(2), a rescue at most RESCUE_COST_MAX, a charge fills to FULL_ENERGY: no more
        if msg.battery > FULL_ENERGY + 1e-3 or \
                msg.energy_used > msg.steps * math.sqrt(2.0) + len(msg.rescued) * RESCUE_COST_MAX + 1e-3:
            self.refusals.refuse("status", "energy beyond what its steps and rescues cost",
                                 f"robot {rid} battery {msg.battery:.1f}, used {msg.energy_used:.1f} in "
                                 f"{msg.steps} steps")
            return
        trail = self.trails.setdefault(rid, RobotTrail())
        xy = (int(msg.x), int(msg.y))
        body_reset = prev is not None and msg.steps < prev.steps
        if body_reset:
            if msg.allocation_version >= 0 or len(msg.rescued):
                self.refusals.refuse("status", "steps went back", f"robot {rid} {msg.steps} after {prev.steps}")
                return
            trail.reset()  # a robot whose body started afresh (no state file): nothing done yet, a new trail
            self._speed_bound(rid).reset()
        elif not trail.consistent(int(msg.steps), xy):
            self.refusals.refuse("status", "position unreachable from its last reports",
                                 f"robot {rid} at {xy} after {msg.steps} steps")
            return
        if not self._steps_in_time("status", rid, int(msg.steps)):
            return
        trail.add(int(msg.steps), xy)
        if restarted:
            self._seq_bound(rid).reset()  # a restarted process numbers afresh
        self._seq_bound(rid).note(int(msg.seq), time.monotonic())
        self.status[rid] = msg
        self._heard_robot(rid, msg.allocation_version)
        self.heard_at.setdefault(rid, time.monotonic())
        first_heard = prev is None  # an AP that (re)started mid-mission: nothing to check the claims against
        for v in msg.rescued.tolist():
            v = int(v)
            if v in self.state.rescued:
                continue
            if (rid, v) in self.refused_claims:
                # refused before (counted once): possible after all if the trail has come near the victim since
                # (a rescue whose event was lost, claimed ahead of the robot by a forger on its key)
                if self._claim_now_near(rid, v, trail, int(msg.steps)):
                    self.refused_claims.discard((rid, v))
                    self.state.record_rescue(v, rid)
                continue
            if self._claim_possible("status", rid, v, trail, first_heard):
                self.state.record_rescue(v, rid)

    def _claim_now_near(self, rid: int, v: int, trail: RobotTrail, steps: int) -> bool:
        if self.poi is None or not 0 <= v < len(self.poi.victims) or \
                (self.assigned_ever and v not in self.assigned_ever.get(rid, set())):
            return False
        return trail.passed_near_around(steps, (int(self.poi.victims[v][0]), int(self.poi.victims[v][1])))

    def _claim_possible(self, msg_type: str, rid: int, v: int, trail: RobotTrail, first_heard: bool) -> bool:
        """A rescue claim whose victim the robot's reported trail came near; refused (once per robot and victim,
        counted, logged) if it never did. Claims in the first status heard of a robot cannot be checked."""
        if self.poi is None:
            return False  # the status repeats every rescue: checked once the PoIs are known
        if not 0 <= v < len(self.poi.victims):
            self.refusals.refuse(msg_type, "victim id outside the PoI set", f"robot {rid} victim {v}")
            self.refused_claims.add((rid, v))
            return False
        if first_heard:
            self.unverified_claims.append({"robot": rid, "victim": v})
            return True
        if not self._claim_assigned(msg_type, rid, v):
            return False
        xy = (int(self.poi.victims[v][0]), int(self.poi.victims[v][1]))
        if trail.passed_near(xy):
            return True
        self.refused_claims.add((rid, v))
        self.refusals.refuse(msg_type, "rescue claim off the robot's reported path",
                             f"robot {rid} victim {v} at {xy}")
        return False

    def _speed_bound(self, rid: int) -> SpeedBound:
        if rid not in self.speed_bounds:
            limit = self.speed * (self.cfg.timeout_s + 60.0)  # no mission runs longer: no report passes it
            self.speed_bounds[rid] = SpeedBound(self.speed, limit)
        return self.speed_bounds[rid]

    def _seq_bound(self, rid: int) -> SpeedBound:
        """Status numbers bounded by time like steps: a robot sends at most a few statuses per status period (the
        period, plus one on each new plan and each end of a walk)."""
        if rid not in self.seq_bounds:
            period = min(self.cfg.robot.status_period_s, self.cfg.robot.idle_status_period_s)
            self.seq_bounds[rid] = SpeedBound(SEQ_PER_PERIOD / period, float("inf"))
        return self.seq_bounds[rid]

    def _steps_in_time(self, msg_type: str, rid: int, steps: int) -> bool:
        """Steps a robot can have made in the time since this AP first heard it, at its top speed; refused (and
        counted) otherwise. Noted as accepted when they are."""
        bound, now = self._speed_bound(rid), time.monotonic()
        if not bound.allows(steps, now):
            self.refusals.refuse(msg_type, "steps beyond the robot's top speed",
                                 f"robot {rid} {steps} steps, anchor {bound.anchor}")
            return False
        bound.note(steps, now)
        return True

    def _claim_assigned(self, msg_type: str, rid: int, v: int) -> bool:
        """A robot rescues only targets a plan gave it: a claim of a victim that no plan this AP knows gave that
        robot is not credited (counted once per robot and victim, kept open: a plan that came late credits it
        with the next status, which repeats every rescue). An AP that knows no plan at all cannot check it."""
        if not self.assigned_ever or v in self.assigned_ever.get(rid, set()):
            return True
        if (rid, v) not in self.deferred_claims:
            self.deferred_claims.add((rid, v))
            self.refusals.refuse(msg_type, "rescue claim of a victim no plan gave the robot", f"robot {rid} victim {v}")
        return False

    def _on_event(self, msg: wire.EventMessage, key: str) -> None:
        rid = msg.robot_id
        if not self._robot_sender_ok("event", rid, key):
            return
        if not self._on_map(msg.x, msg.y):  # a route planned from there would index outside the map
            self.refusals.refuse("status", "position off the map", f"robot {rid} at ({msg.x},{msg.y})")
            return
        trail = self.trails.setdefault(rid, RobotTrail())
        xy = (int(msg.x), int(msg.y))
        if not trail.consistent(int(msg.steps), xy):
            self.refusals.refuse("event", "position unreachable from its last reports",
                                 f"robot {rid} {msg.kind.name} at {xy} after {msg.steps} steps")
            return
        if not self._steps_in_time("event", rid, int(msg.steps)):
            return
        if msg.kind.name == "rescued":
            v = msg.target_id
            if self.poi is None or not 0 <= v < len(self.poi.victims):
                return  # the status repeats it once the PoIs are known
            if not self._claim_assigned("event", rid, v):
                return  # the status repeats it: credited once a plan this AP knows gave it to the robot
            if chebyshev(xy, (int(self.poi.victims[v][0]), int(self.poi.victims[v][1]))) > RESCUE_REACH:
                self.refused_claims.add((rid, v))
                self.refusals.refuse("event", "rescue away from the victim", f"robot {rid} victim {v} at {xy}")
                return
        trail.add(int(msg.steps), xy)
        if msg.kind.name == "rescued":
            if self.state.record_rescue(msg.target_id, msg.robot_id):
                log.info("AP %d: victim %d rescued by robot %d (%d/%d)", self.pid, msg.target_id, msg.robot_id,
                         len(self.state.rescued), self.state.n_victims)
        elif msg.kind.name == "charged" and self.poi is not None and msg.target_id >= len(self.poi.victims):
            self.last_charge[msg.robot_id] = msg.target_id
            self.stations_charged.add(msg.target_id)
        elif msg.kind.name == "unreachable" and self.poi is not None and 0 <= msg.target_id < len(self.poi.victims):
            self._on_refusal(msg)

    def _on_refusal(self, msg: wire.EventMessage) -> None:
        v, code = msg.target_id, msg.reason.name
        record = {"robot": msg.robot_id, "victim": v, "code": code, "position": [msg.x, msg.y],
                  "battery": round(msg.battery, 3), "need": round(msg.need, 3), "home": round(msg.home, 3),
                  "t": round(time.monotonic() - self.started_at, 2)}
        if not self.state.record_refusal(v, msg.robot_id, (msg.x, msg.y), record):
            return
        log.info("AP %d: robot %d refused victim %d (%s: battery %.1f at (%d,%d), needs %.1f, way home %.1f)",
                 self.pid, msg.robot_id, v, code, msg.battery, msg.x, msg.y, msg.need, msg.home)
        if code in PROOF_CODES and self._proof_refuted(msg):
            self.returned[v] = f"refused by robot {msg.robot_id} ({code}, refuted by AP {self.pid}'s map)"
        elif code in PROOF_CODES:
            home = msg.home if msg.home < 65_535 else float("inf")
            proof = {"victim": v, "distance_to_station": None if home == float("inf") else round(home, 3),
                     "need_from_full": round(msg.need, 3), "full_energy": FULL_ENERGY, "reachable": False,
                     "on": f"robot {msg.robot_id}'s sensed map (unknown cells free: a lower bound)"}
            self.state.give_up(v, f"beyond reach: {code} reported by robot {msg.robot_id}", proof)
        else:
            self.returned[v] = f"refused by robot {msg.robot_id} ({code})"

    def _proof_refuted(self, msg: wire.EventMessage) -> bool:
        """One robot's `beyond_reach` is not a proof: this AP checks it on its own knowledge map (every robot's
        sensed obstacles, unknown cells free) with its own distances. Refuted, the victim is re-planned to another
        robot (the refuser stays forbidden it where it stands); if the AP's map agrees, it is given up."""
        if self.poi is None or self.knowledge is None:
            return False
        v = msg.target_id
        xy = (int(self.poi.victims[v][0]), int(self.poi.victims[v][1]))
        stations = [(int(x), int(y)) for x, y in self.poi.stations]
        refuted, home = beyond_reach_refuted(self.knowledge.grid, xy, stations,
                                             corner_cutting=self.cfg.world.corner_cutting)
        if refuted:
            self.refuted_proofs.append({"robot": msg.robot_id, "victim": v, "ap_distance_to_station": round(home, 3),
                                        "robot_distance_to_station": round(msg.home, 3)})
            self.refusals.refuse("event", "beyond_reach the AP's own map refutes",
                                 f"robot {msg.robot_id} victim {v}: {home:.1f} to a station on the AP's map")
        return refuted

    # ----------------------------------------------------------------- periodic work

    def tick(self, now: float | None = None) -> bool:
        """One round of periodic work; `now` (default time.monotonic()) drives the re-sends, so that a benchmark
        can run them on a fake clock."""
        now = time.monotonic() if now is None else now
        self._now = now
        if self.poi is None:
            if now >= self._next_poi_query:
                self._next_poi_query = now + 1.0
                for reply in self.bus.query(self.keys.poi(), timeout=1.0):
                    self.handle(reply)
            return False
        self._poll_models(now)
        if self.is_lead:
            self._lead_tick(now)
            self._publish_phase(now)
        self._dispatch(now)
        if self._to_estimate:  # one a tick, once the plan's tasks are out: the estimate costs a routing step
            record, plan = self._to_estimate.pop(0)
            try:
                record.update(self._estimate_adopted(plan))
            except Exception:  # for the report alone: a bug here must not stop the AP's work
                log.exception("AP %d: could not cost the adopted plan v%d", self.pid, plan.allocation_version)
        return False

    def _group_of(self, rid: int) -> list[int]:
        """The other robots of `rid`'s group in the current plan (the peers for peer-mean recovery)."""
        if self.plan is None:
            return [r for r in range(self.cfg.robots) if r != rid]
        g = int(self.plan.groups[rid])
        return [r for r in range(len(self.plan.groups)) if r != rid and int(self.plan.groups[r]) == g]

    def _poll_models(self, now: float) -> None:
        # Off the loop (edge/model_checks.py OffLoop): a model whose finishing blocks on a query the robot never
        # answers holds the loop up for at most POLL_WAIT_S a tick, not the retransmission budget.
        done = self.model_poll.take(lambda: self.models.poll(now, peers_of=lambda r: self.models.peers(
            r, self._group_of(r))))
        for model in done or []:
            self.received[model.robot_id] = model
            rep = model.report
            log.info("AP %d: model of robot %d v%d: %d chunks, %d lost, filled %s", self.pid, model.robot_id,
                     model.version, rep.get("chunks", 0), rep.get("lost", 0), rep.get("filled"))

    def _lead_tick(self, now: float) -> None:
        if self.plan is None:
            joined = len(self.status) >= self.cfg.robots
            waited = bool(self.heard_at) and now - min(self.heard_at.values()) >= self.cfg.join_timeout_s
            # A robot that died before reporting need not cost the whole join timeout: once every robot alive has
            # reported and none has joined for a short grace, the robots still starting are folded in later.
            alive_reported = bool(self.alive_robots) and self.alive_robots <= set(self.status)
            last_join = max(self.heard_at.values(), default=now)
            waited = waited or (alive_reported and now - last_join >= min(self.cfg.join_timeout_s, JOIN_GRACE_S))
            if joined or waited:
                self._make_plan(reason="first plan")
            return
        if self.anytime and self.background is None and self.first_problem is not None:
            # This AP took over from a lead that died with its background training: train here, from the first
            # problem as this AP saw it, so that the learned plan and joint training still come (Algorithm 1).
            self.background = BackgroundTraining(self.allocator, self.first_problem, self.cfg.seed)
            log.info("AP %d: took over as lead: %s training in the background on the first problem (%d victims)",
                     self.pid, self.allocator.name, int((~self.first_problem.visited).sum()))
        self._check_lost_aps(now)
        self._take_back(now)
        self._prune_rescued_elsewhere()
        self._fold_in_joiners(now)
        if self.background is not None and not self.background_done and self.background.done():
            self._consider_learned()
        if self.returned and self.state.remaining():
            self._make_plan(reason="; ".join(sorted(set(self.returned.values())))[:200], quick=True)
        self._repeat_plan(now)
        remaining = self.state.remaining()
        all_done = self._all_robots_done(now)
        training = self.background is not None and not self.background_done
        if (all_done or not remaining) and self.joint is None and self._joint_wanted():
            if training and not remaining:
                # Algorithm 1 trains the pre-trained allocator further once the models are back: wait for the
                # background pre-training, but not for ever (every victim is rescued already).
                self._all_rescued_at = self._all_rescued_at or now
                wait = 2.0 * self.cfg.allocation.pretrain_seconds + PRETRAIN_WAIT_SLACK_S
                if now - self._all_rescued_at < wait:
                    return
                self.joint = {"skipped": f"the background pre-training had not finished {wait:.0f} s after the "
                                         "last rescue"}
            elif training:
                pass  # victims remain: re-dispatch below; joint training once pre-training is done
            elif not self._models_in(now):
                return  # Algorithm 1: the models come back before the allocator trains further
            else:
                self._further_train()
        if not remaining:
            self._declare_complete(now)
            return
        if all_done:
            if self.all_done_since is None:
                self.all_done_since = now
            elif now - self.all_done_since > 1.0 and self._replan_key() != self._futile_key:  # late events may arrive
                self.all_done_since = None
                log.info("AP %d: %d victims remain after allocation v%d: re-dispatching", self.pid,
                         len(remaining), self.plan.allocation_version)
                self._make_plan(reason=f"{len(remaining)} victims left when every robot was done")
                last = self.plans[-1].get("sequences") or {} if self.plans else {}
                placed = {t for seq in last.values() for t in seq}
                # A plan that placed none of them, in a state that has not changed, is not made again and again.
                self._futile_key = self._replan_key() if not placed & set(remaining) else None
        else:
            self.all_done_since = None

    def _declare_complete(self, now: float) -> None:
        """mission_complete to the launcher: once, then repeated (the same seq) on a back-off until its stop comes
        (the stop ends this process) or the launcher is silent for `COMPLETE_BACKOFF.max_silent` sends."""
        if self.completed_at is None:
            self.completed_at = now
            self.complete_resend = Resend(COMPLETE_BACKOFF)
            log.info("AP %d: mission complete: %d/%d rescued, %d given up", self.pid,
                     len(self.state.rescued), self.state.n_victims, len(self.state.given_up))
        if self.complete_resend is None or not self.complete_resend.is_due(now):
            return
        self.complete_resend.sent(now)
        self.small_sends["mission_complete"] += 1
        reason = "all victims rescued" if not self.state.given_up else f"{len(self.state.given_up)} victims given up"
        self._publish_control("mission_complete", len(self.state.rescued), self.state.n_victims, reason)

    def _publish_control(self, kind: str, done: int, total: int, reason: str) -> None:
        """A control message to the launcher, numbered: new content a new seq, a repeat the seq it had."""
        seq = self.control_numbers.number(kind, (done, total, reason))
        msg = wire.ControlMessage(kind=kind, victims_rescued=done, victims_total=total, reason=reason,
                                  sender_role="ap", sender_id=self.pid, seq=seq)
        self.bus.publish(self.keys.control(), msg, receiver="launcher")

    def _repeat_plan(self, now: float) -> None:
        """The lead's own plan again, on its back-off, until every robot alive it names shows its version (the
        cable may lose a plan, and robots hear it on the radio)."""
        if self.plan is None or self.plan.ap_id != self.pid or self.plan_resend is None:
            return  # another AP's plan is its maker's to repeat, on its own key
        version, resend = self.plan_resend
        if version != self.plan.allocation_version:
            return
        if not self._plan_unacked(now):
            resend.acked()
        elif resend.done == "acked":
            resend.rearm()  # a robot went back (restarted fresh): it needs the plan again
        if resend.is_due(now):
            resend.sent(now)
            self.bus.publish(self.keys.plan(self.pid), self.plan, receiver="ap")
            self.small_sends["plan"] += 1
            self.small_sends["plan_repeats"] += 1

    def _plan_unacked(self, now: float) -> list[int]:
        """Robots alive the plan in force is sent for whose status does not show its version yet."""
        assert self.plan is not None
        v = self.plan.allocation_version
        return [r for r in self._dispatch_robots(self.plan) if not self._robot_lost(r, now)
                and (r not in self.status or self.status[r].allocation_version < v)]

    def _heard_robot(self, rid: int, version: int) -> None:
        """A status from `rid` that shows `version`: the re-sends waiting on it know the robot is alive."""
        tasks = self.task_resends.get(rid)
        if tasks is not None and version < tasks[0]:
            tasks[1].heard(nack=True)  # the robot talks without them: lost on the way, not queued
        if (self.plan_resend is not None and version < self.plan_resend[0] and self.plan is not None
                and rid in self._dispatch_robots(self.plan)):
            # Only a robot the plan waits on (a joiner outside it must not wake it); lacking the version, it lacks
            # the plan or its tasks (a robot takes tasks only with their plan): both go again at the first gap.
            self.plan_resend[1].heard(nack=True)

    # ----------------------------------------------------------------- phase

    def phase(self, now: float) -> tuple[str, int, int]:
        """The lead's phase (docs/wire.md, control kind 2): its name, and its progress as done, total."""
        rescued, victims = len(self.state.rescued), self.state.n_victims
        if self.plan is None:
            return "joining", min(len(self.status), self.cfg.robots), self.cfg.robots
        if self.completed_at is not None:
            return "complete", rescued, victims
        remaining = self.state.remaining()
        if self.background is not None and not self.background_done:
            alloc = self.background.allocator
            trainer = getattr(alloc, "trainer", None)  # MHDQN's, created when its training starts
            total = int(alloc.pretrain_config().total_steps) if hasattr(alloc, "pretrain_config") else 0
            done = min(int(trainer.decisions), total) if trainer is not None and total else 0
            head = "walking; " if remaining else "all rescued; waiting for the "
            return f"{head}{alloc.name} pre-training", done, total
        if self.joint is None and self._joint_wanted() and (not remaining or self._all_robots_done(now)):
            expected = len([r for r in self._plan_robots(self.plan) if not self._robot_lost(r, now)])
            return "waiting for models", min(len(self.received), expected), expected
        return "walking", rescued, victims

    def _publish_phase(self, now: float, phase: tuple[str, int, int] | None = None) -> None:
        """To the launcher on the control key, on a change and every PHASE_EVERY_S; logged on a change and every
        PHASE_LOG_S with its progress."""
        name, done, total = phase or self.phase(now)
        changed = name != self._phase_name
        if not changed and now < self._next_phase:
            return
        self._next_phase = now + PHASE_EVERY_S
        self._phase_name = name
        if changed or now >= self._next_phase_log:
            self._next_phase_log = now + PHASE_LOG_S
            log.info("AP %d: phase %s%s", self.pid, name, f" ({done}/{total})" if total else "")
        self._publish_control("phase", min(done, total), total, name[:256])

    # ----------------------------------------------------------------- joint training

    def _joint_wanted(self) -> bool:
        return (self.cfg.allocation.further_training and self.cfg.model.upload and self.first_problem is not None
                and self.cfg.robot.pathfinder.startswith("ccq"))

    def _models_in(self, now: float) -> bool:
        """Every robot of the plan still alive has sent its model, or we waited long enough."""
        assert self.plan is not None
        expected = {r for r in self._plan_robots(self.plan) if not self._robot_lost(r, now)}
        if expected <= set(self.received):
            return True
        if self._joint_wait_since is None:
            self._joint_wait_since = now
        if now - self._joint_wait_since >= self.cfg.model_wait_s:
            log.warning("AP %d: models of robots %s did not arrive in %.0f s: training on the %d received",
                        self.pid, sorted(expected - set(self.received)), self.cfg.model_wait_s, len(self.received))
            return True
        return False

    def _further_train(self) -> None:
        """Path costs from the received CCQ models on the knowledge map; the allocator trained on them."""
        from robot.ccq_pathfinder import rollout_path  # torch-only, as in initial_model

        assert self.first_problem is not None and self.knowledge is not None
        if self.first_allocation is None:  # a lead that took over, whose background training failed
            self.joint = {"skipped": "no pre-trained plan of the first problem: its background training failed"}
            return
        if not self.received:
            self.joint = {"skipped": "no CCQ model was received"}
            return
        t0 = time.monotonic()
        weights = fleet_model([m.tensors for m in self.received.values()])
        grid = self.knowledge.grid if self.cfg.allocation.ap_map == "knowledge" else build_world(self.cfg).grid
        first = self.first_problem
        points = np.concatenate([first.robot_positions, first.targets()])
        rule = self.cfg.world.corner_cutting
        costs = ccq_cost_matrix(weights, grid, points, first.n_robots, partial(rollout_path, corner_cutting=rule),
                                corner_cutting=rule)
        self.cost_model = costs.cost_model()
        problem = replace(first, cost=self.cost_model, b_re=0.0)  # further training: no b_re
        pre = evaluate_allocation(problem, self.first_allocation)
        t1 = time.monotonic()
        # the training blocks this loop: say so first (its budget, when the allocator has one)
        steps = int(getattr(self.allocator, "fine_tune_steps", 0) or 0)  # no progress to send: it blocks the loop
        self._publish_phase(t1, (f"further training ({steps:,} decisions)" if steps else "further training", 0, 0))
        further = self.allocator.allocate(problem, seed=self.cfg.seed)
        train_s = time.monotonic() - t1
        self.joint = {
            "ap_map": self.cfg.allocation.ap_map,
            "models_used": sorted(self.received),
            "known_obstacles": self.knowledge.known_obstacles,
            "rollouts": costs.rollouts, "rollouts_reached": costs.reached,
            "rollout_ratio_to_euclidean": round(costs.ratio_median, 4),
            "cost_seconds": round(costs.seconds, 2), "train_seconds": round(train_s, 2),
            "pretrained": pre, "further_trained": evaluate_allocation(problem, further),
            "estimates": [[a[0], a[1], b[0], b[1], round(v, 3)] for (a, b), v in list(costs.estimates.items())[:4000]],
        }
        log.info("AP %d: further training with CCQ costs (%d rollouts, %.1f s): travel %.1f -> %.1f",
                 self.pid, costs.rollouts, time.monotonic() - t0, pre["total_travel"],
                 self.joint["further_trained"]["total_travel"])

    def _all_robots_done(self, now: float) -> bool:
        assert self.plan is not None
        for rid in self._plan_robots(self.plan):
            st = self.status.get(rid)
            if self._robot_lost(rid, now) or (st is not None and st.state.name in OUT_OF_SERVICE):
                continue  # its victims go to the others at the next allocation
            if st is None:
                return False
            if st.allocation_version < self.plan.allocation_version or st.state.name != "done":
                return False
        return True

    # ----------------------------------------------------------------- allocation

    def _replan_key(self) -> tuple:
        """What a re-plan depends on: the victims left, and where every robot is and what it refused."""
        return (tuple(self.state.remaining()), tuple(sorted((r, s.x, s.y) for r, s in self.status.items())),
                len(self.state.refusals), tuple(sorted(self.alive_robots)))

    def _planning_robots(self) -> list[int]:
        """Robots a plan may use: alive now (liveliness token present), reporting, not dry, not taken back."""
        return [r for r in sorted(self.status) if r in self.alive_robots and r not in self.taken_back
                and self.status[r].state.name not in OUT_OF_SERVICE]

    def _remaining_orders(self, robot_ids: list[int]) -> dict[int, list[int]]:
        """Per robot, the victims it still has to do in the plan in force, in order."""
        assert self.plan is not None
        open_ = set(self.state.remaining())
        return {r: [t for t in self._ahead(r) if t in open_] for r in robot_ids}

    def _ahead(self, rid: int) -> list[int]:
        """Robot `rid`'s targets in the plan in force that its status does not show done yet (all of them while
        its status is of another version)."""
        assert self.plan is not None
        st = self.status.get(rid)
        done = st.task_index if st is not None and st.allocation_version == self.plan.allocation_version else 0
        return [int(t) for t in self.plan.sequence(rid)[done:]]

    def _robot_states(self, robot_ids: list[int]) -> list[RobotPlanState]:
        # A robot's known way home is at most what it walked since its last charge, which is at most the energy
        # it spent since (full - battery): the AP's upper bound; the robot knows its own exactly.
        states = []
        for r in robot_ids:
            st = self.status[r]
            charged = r in self.last_charge
            states.append(RobotPlanState(r, (int(st.x), int(st.y)), float(st.battery),
                                         back=max(0.0, FULL_ENERGY - float(st.battery)) if charged else float("inf"),
                                         last_station=self.last_charge.get(r)))
        return states

    def _make_plan(self, reason: str, quick: bool = False) -> None:
        """A new plan version: the allocator's (first plan, or every robot done), or, for victims that came back
        (refused, a robot lost or stalled), the plan in force with those victims inserted where they cost least."""
        assert self.poi is not None and self.knowledge is not None
        robot_ids = self._planning_robots()
        if not robot_ids:
            now = time.monotonic()
            if now >= self._next_no_robot_log:  # asked again every tick: say it now and then
                self._next_no_robot_log = now + 5.0
                log.error("AP %d: no robot can take tasks (none alive and able among %s)", self.pid,
                          sorted(self.status))
            return
        remaining = self.state.remaining()
        open_ = set(remaining)
        returned = [v for v in self.returned if v in open_]
        self.returned = {}
        t0 = time.monotonic()
        allocation: Allocation | None = None
        learn_from: AllocationProblem | None = None
        # Anytime: after the first plan every re-plan is an insertion into the plan in force (milliseconds);
        # the learned allocator's plan arrives through `_consider_learned`.
        if (quick or self.anytime) and self.plan is not None:
            orders = self._remaining_orders(robot_ids)
            algorithm = "insertion"
        else:
            problem = self._current_problem(robot_ids, remaining)
            if self.anytime:
                allocation = self.fast_allocator.allocate(problem, seed=self.cfg.seed)
                learn_from = problem
            else:
                allocation = self.allocator.allocate(problem, seed=self.cfg.seed)
            if self.first_problem is None:
                self.first_problem, self.first_allocation = problem, allocation
            orders = {r: [int(t) for t in seq if int(t) in open_]
                      for r, seq in zip(robot_ids, allocation.sequences, strict=True)}
            algorithm = allocation.algorithm
        in_orders = {v for order in orders.values() for v in order}
        extra = returned + [v for v in remaining if v not in in_orders and v not in returned]
        fleet = self._route_planner(robot_ids)(orders, extra)
        for v, proof in fleet.beyond_reach.items():
            self.state.give_up(v, "beyond reach: no full battery gets there and home from its nearest station", proof)
        if fleet.seeded:
            log.info("AP %d: robots sent first to a station group no robot would be in: %s", self.pid,
                     {r: [t - len(self.poi.victims) for t in st] for r, st in sorted(fleet.seeded.items())})
        for v, proof in fleet.beyond_tether.items():
            self.state.give_up(v, "beyond the tether: every robot refused it, and no chain of station hops a robot "
                                  "may walk reaches a station it fits from", proof)
        took = time.monotonic() - t0
        self._publish_plan(fleet, algorithm, reason, robot_ids, allocation, took, len(remaining))
        if learn_from is not None and self.background is None:  # after the plan is out: the thread takes CPU
            self.background = BackgroundTraining(self.allocator, learn_from, self.cfg.seed)
            log.info("AP %d: %s training in the background on %d victims", self.pid, self.allocator.name,
                     len(remaining))

    def _current_problem(self, robot_ids: list[int], remaining: list[int]) -> AllocationProblem:
        """The allocation problem of these robots, where they are now, and the open victims."""
        assert self.poi is not None
        visited = np.ones(len(self.poi.victims), dtype=bool)
        visited[remaining] = False
        return AllocationProblem(
            robot_positions=np.array([[self.status[r].x, self.status[r].y] for r in robot_ids], dtype=np.float64),
            robot_energy=np.array([self.status[r].battery for r in robot_ids], dtype=np.float64),
            victims=self.poi.victims.astype(np.float64), stations=self.poi.stations.astype(np.float64),
            visited=visited, robot_ids=robot_ids,
            # Pre-training: Euclidean costs and the buffer b_re; after the models came back: their costs, no b_re.
            b_re=0.0 if self.cost_model is not None else self.cfg.allocation.b_re,
            **({"cost": self.cost_model} if self.cost_model is not None else {}),
        )

    def _fold_in_joiners(self, now: float) -> None:
        """Robots that reported after every plan so far was made get work: once they have settled, one re-plan of
        the open victims over every robot (`_rebalance`)."""
        joiners = [r for r in self._planning_robots() if r not in self.planned_for]
        if not joiners:
            return
        heard = [self.heard_at.get(r, now) for r in joiners]
        if now - max(heard) < JOINER_SETTLE_S and now - min(heard) < JOINER_MAX_WAIT_S:
            return
        self._rebalance(joiners)

    def _rebalance(self, joiners: list[int]) -> None:
        """The fast allocator's plan of the open victims over every robot able now, each robot's leg in progress
        kept; taken when it ends the mission sooner (estimated makespan) without leaving more victims unplaced."""
        assert self.plan is not None and self.poi is not None
        robot_ids = self._planning_robots()
        self.planned_for.update(robot_ids)
        remaining = self.state.remaining()
        if not remaining:
            return
        t0 = time.monotonic()
        committed = {r: order[0] for r, order in self._remaining_orders(robot_ids).items() if order}
        problem = commit_problem(self._current_problem(robot_ids, remaining),
                                 {r: (self.status[r].x, self.status[r].y) for r in robot_ids},
                                 {r: float(self.status[r].battery) for r in robot_ids}, remaining, committed)
        allocation = self.fast_allocator.allocate(problem, seed=self.cfg.seed)
        # The robots walked on while it planned: take in what they reported meanwhile, then weigh both plans from
        # where they are now (victims rescued meanwhile dropped, each leg in progress first).
        self._drain(0.0)
        robot_ids = [r for r in self._planning_robots() if r in robot_ids]
        remaining = self.state.remaining()
        if not remaining:
            log.info("AP %d: robots %s joined after v%d; no victim was left when their re-plan was ready (%.1f s)",
                     self.pid, joiners, self.plan.allocation_version, time.monotonic() - t0)
            return
        in_force = self._remaining_orders(robot_ids)
        committed = {r: order[0] for r, order in in_force.items() if order}
        orders = learned_orders(allocation, list(problem.robot_ids or []), len(self.poi.victims),
                                set(remaining), committed)
        orders = {r: orders.get(r, [committed[r]] if r in committed else []) for r in robot_ids}
        current, candidate = self._fleets(robot_ids, remaining, in_force, orders)
        take, why = switch_decision(current.makespan, len(current.unplaced), candidate.makespan,
                                    len(candidate.unplaced), self.cfg.allocation.switch_margin)
        log.info("AP %d: robots %s joined after v%d; a re-plan over %d robots %s: makespan %s", self.pid, joiners,
                 self.plan.allocation_version, len(robot_ids), "taken" if take else "not taken", why)
        if take:
            self._publish_plan(candidate, allocation.algorithm, f"robots {joiners} joined: makespan {why}"[:200],
                               robot_ids, allocation, time.monotonic() - t0, len(remaining))

    def _fleets(self, robot_ids: list[int], remaining: list[int], *plans: dict[int, list[int]]) -> list[FleetPlan]:
        """Each plan's victim orders as routes from these robots' current states, the open victims it leaves out
        inserted where they cost least: plans weighed against each other on the same footing."""
        route = self._route_planner(robot_ids)
        fleets = []
        for orders in plans:
            placed = {v for order in orders.values() for v in order}
            fleets.append(route(orders, [v for v in remaining if v not in placed]))
        return fleets

    def _estimate_adopted(self, plan: wire.PlanMessage) -> dict[str, Any]:
        """Another AP's plan costed here, from the robots' states as this AP has them: its maker's own estimate
        dies with it if it is killed, and the report then still has the walked travel against a plan."""
        if self.poi is None or self.knowledge is None:
            return {}
        n_v = len(self.poi.victims)
        robot_ids = [r for r in self._plan_robots(plan) if r in self.status]
        if not robot_ids:
            return {}
        fleet = self._route_planner(robot_ids)({r: [int(t) for t in plan.sequence(r) if int(t) < n_v]
                                                for r in robot_ids}, [])
        return {"total_travel": round(fleet.total_travel, 3), "makespan": round(fleet.makespan, 3),
                "estimated_by_ap": self.pid}

    def _route_planner(self, robot_ids: list[int]) -> Callable[[dict[int, list[int]], list[int]], FleetPlan]:
        """`plan_routes` from these robots' current states on the knowledge map (distances computed once), as a
        function of the victim orders and the victims still to insert."""
        assert self.poi is not None and self.knowledge is not None
        states = self._robot_states(robot_ids)
        targets = np.concatenate([self.poi.victims, self.poi.stations]).astype(np.int64)
        dist = knowledge_distances(self.knowledge.grid, targets, states, corner_cutting=self.cfg.world.corner_cutting)
        positions = {r: (int(self.status[r].x), int(self.status[r].y)) for r in robot_ids}
        forbidden, refused = self.state.forbidden(positions), self.state.refusers(positions)
        n_v = len(self.poi.victims)
        reached = set(self.stations_charged)
        tried = self.state.tried()
        return lambda orders, extra: plan_routes(orders, extra, states, dist, n_v, forbidden,
                                                 reached_stations=reached, refused=refused, tried=tried)

    def _consider_learned(self) -> None:
        """The background training is done: re-plan with the trained net from the robots' current states and take
        its plan if it beats the plan in force there (each robot's leg in progress kept)."""
        job, self.background_done = self.background, True
        assert job is not None and self.plan is not None and self.poi is not None and self.knowledge is not None
        made_at = round(time.monotonic() - self.started_at, 2)
        record: dict[str, Any] = {"algorithm": self.allocator.name, "made_at_s": made_at,
                                  "training": training_summary(job), "in_force": self.plan.allocation_version}
        if job.error is not None or job.result is None:
            log.error("AP %d: background %s training failed: %s", self.pid, self.allocator.name, job.error)
            self.candidates.append({**record, "taken": False, "why": f"training failed: {job.error}"})
            return
        if job.result.info.get("training") is not None:
            record["training"]["record"] = job.result.info["training"]
        if job.problem is self.first_problem:  # joint training compares against the pre-trained allocator's plan
            self.first_allocation = job.result
        robot_ids = self._planning_robots()
        trained_ids = list(job.problem.robot_ids or [])
        remaining = self.state.remaining()
        if robot_ids != trained_ids or not remaining:
            why = "no victim left" if not remaining else f"the robots changed ({trained_ids} -> {robot_ids})"
            self.candidates.append({**record, "taken": False, "why": why})
            return
        t0 = time.monotonic()
        in_force = self._remaining_orders(robot_ids)
        committed = {r: order[0] for r, order in in_force.items() if order}
        problem = commit_problem(job.problem, {r: (self.status[r].x, self.status[r].y) for r in robot_ids},
                                 {r: float(self.status[r].battery) for r in robot_ids}, remaining, committed)
        allocation = self.allocator.replan(problem)  # type: ignore[attr-defined]
        open_ = set(remaining)
        orders = learned_orders(allocation, robot_ids, len(self.poi.victims), open_, committed)
        current, learned = self._fleets(robot_ids, remaining, in_force, orders)
        take, why = switch_decision(current.total_travel, len(current.unplaced), learned.total_travel,
                                    len(learned.unplaced), self.cfg.allocation.switch_margin)
        record.update({"estimate": round(learned.total_travel, 3), "in_force_estimate": round(current.total_travel, 3),
                       "victims": len(remaining), "taken": take, "why": why})
        self.candidates.append(record)
        log.info("AP %d: learned %s plan %s: %s", self.pid, self.allocator.name, "taken" if take else "not taken", why)
        if take:
            self._publish_plan(learned, self.allocator.name, f"learned plan replaces v{self.plan.allocation_version}: "
                               f"{why}", robot_ids, allocation, time.monotonic() - t0, len(remaining))

    def _publish_plan(self, fleet: FleetPlan, algorithm: str, reason: str, robot_ids: list[int],
                      allocation: Allocation | None, took: float, n_remaining: int) -> None:
        assert self.poi is not None
        n_v = len(self.poi.victims)
        positions = np.array([[self.status[r].x, self.status[r].y] for r in robot_ids], dtype=np.float64)
        groups = group_robots(positions, len(self.alive_aps))
        ap_ids = sorted(self.alive_aps)
        version = self._next_version()
        if version is None:
            log.error("AP %d: allocation versions exhausted: no new plan", self.pid)
            return
        group_of = {r: ap_ids[g] for r, g in zip(robot_ids, groups, strict=True)}
        self.planned_for.update(robot_ids)
        plan = self._plan_message(version, algorithm, fleet.sequences, group_of)
        record: dict[str, Any] = {
            "version": version, "algorithm": algorithm, "reason": reason,
            "made_at_s": round(time.monotonic() - self.started_at, 2), "seconds": round(took, 3),
            # The estimate of what the robots will walk: every leg on the AP's knowledge map, charging stops included.
            "total_travel": round(fleet.total_travel, 3), "charges_planned": fleet.charges,
            # The longest route from here: when the last of this plan's victims is reached (cells of travel).
            "makespan": round(fleet.makespan, 3),
            "robots": robot_ids, "tasks_per_robot": [fleet.tasks_per_robot(n_v).get(r, 0) for r in robot_ids],
            "sequences": {str(r): fleet.sequences.get(r, []) for r in robot_ids},
            "victims": n_remaining, "unplaced": sorted(fleet.unplaced),
            "given_up": sorted({*fleet.beyond_reach, *fleet.beyond_tether}),
            "offered_unproven": sorted(fleet.offered_unproven),
            "seeded": {str(r): s for r, s in sorted(fleet.seeded.items())},
            "groups": {str(r): int(g) for r, g in group_of.items()},
        }
        if allocation is not None:
            record["allocator_travel"] = round(allocation.total_cost, 3)
            training = allocation.info.get("training")
            if training is not None:
                record["training"] = training
        self.plans.append(record)
        log.info("AP %d: allocation v%d by %s in %.2fs (%s): %s, estimate %.1f with %d charging stops%s", self.pid,
                 version, algorithm, took, reason, record["tasks_per_robot"], fleet.total_travel, fleet.charges,
                 f", unplaced {sorted(fleet.unplaced)}" if fleet.unplaced else "")
        self._send_plan(plan)

    def _take_back(self, now: float) -> None:
        """Victims of robots that are lost, dry, or make no progress go back to be re-planned (lead only)."""
        if self.plan is None or self.poi is None:
            return
        for r in self._plan_robots(self.plan):
            if r in self.taken_back:
                continue
            victims = self._remaining_orders([r])[r]
            st = self.status.get(r)
            if not victims or st is None:
                self.progress.pop(r, None)
                continue
            if r not in self.alive_robots:
                if not self._robot_lost(r, now):
                    continue  # gone only for a moment so far (a router restart is not a loss)
                why: str | None = "lost"
            elif st.state.name == "out_of_energy":
                why = "out of energy"
            elif st.state.name == "stuck":
                why = "stranded"
            else:
                why = self._watchdog(r, st, now)
            if why is None:
                continue
            if why.startswith("watchdog"):
                for v in victims:  # never offered again to this robot in this mission
                    self.state.refused.setdefault(v, {})[r] = None
            else:
                self.taken_back.add(r)
            for v in victims:
                self.returned[v] = f"taken back from robot {r} ({why})"
            self.progress.pop(r, None)
            self.watchdog_events.append({"robot": r, "why": why, "victims": victims,
                                         "t": round(now - self.started_at, 2)})
            log.warning("AP %d: robot %d %s: re-planning its victims %s", self.pid, r, why, victims)

    def _watchdog(self, r: int, st: wire.StatusMessage, now: float) -> str | None:
        """No rescue and no approach to its current target for `watchdog_s`: the robot's tasks go back."""
        assert self.plan is not None and self.poi is not None
        seq = self.plan.sequence(r)
        if st.allocation_version != self.plan.allocation_version or st.task_index >= len(seq):
            return None  # the robot has not taken this plan yet: dispatch re-sends it
        target = int(seq[st.task_index])
        xy = (self.poi.victims if target < len(self.poi.victims) else self.poi.stations)[
            target if target < len(self.poi.victims) else target - len(self.poi.victims)]
        d = octile((int(st.x), int(st.y)), (int(xy[0]), int(xy[1])))
        key = (st.allocation_version, st.task_index, len(st.rescued))
        since, old_key, best = self.progress.get(r, (now, key, float("inf")))
        if old_key != key or d < best - 0.5:
            self.progress[r] = (now, key, d if old_key != key else min(d, best))
            return None
        if now - since > self.cfg.watchdog_s:
            return f"watchdog: no rescue and no approach to target {target} for {now - since:.0f} s"
        return None

    def _regroup_after_ap_loss(self) -> None:
        """Hand a lost AP's robots to the APs still alive: same sequences minus what is done."""
        assert self.plan is not None and self.poi is not None
        sequences: dict[int, list[int]] = {}
        for rid in self._plan_robots(self.plan):
            sequences[rid] = [t for t in self._ahead(rid) if t >= len(self.poi.victims) or t not in self.state.rescued]
        robot_ids = sorted(sequences)
        positions = np.array([[self.status[r].x, self.status[r].y] if r in self.status else [0, 0]
                              for r in robot_ids], dtype=np.float64)
        groups = group_robots(positions, len(self.alive_aps))
        ap_ids = sorted(self.alive_aps)
        version = self._next_version()
        if version is None:
            log.error("AP %d: allocation versions exhausted: cannot regroup", self.pid)
            return
        plan = self._plan_message(version, self.plan.algorithm, sequences,
                                  {r: ap_ids[g] for r, g in zip(robot_ids, groups, strict=True)})
        log.warning("AP %d: regrouped %d robots over APs %s", self.pid, len(robot_ids), ap_ids)
        self._send_plan(plan)
        self.plans.append({"version": plan.allocation_version, "algorithm": "regroup", "seconds": 0.0,
                           "total_travel": None, "robots": robot_ids, "groups": {str(r): int(plan.groups[r])
                                                                                 for r in robot_ids}})

    def _next_version(self) -> int | None:
        """The version of a new plan: after the plan in force, and after every version a robot reports holding. A
        lead that took over may not have heard the last plans of the lead before it, and a version number both made
        would split the fleet (a robot takes only a newer version). A version a robot reports beyond a plausible
        step ahead is not followed (a forged status must not use the versions up)."""
        known = self.plan.allocation_version if self.plan is not None else 0
        held = [int(st.allocation_version) for st in self.status.values()
                if known < st.allocation_version <= known + MAX_VERSION_STEP]
        if self.plan is None and not held:
            return next_version(None)
        return next_version(max([known, *held]))

    def _prune_rescued_elsewhere(self) -> None:
        """A victim still ahead in one robot's sequence that another robot has rescued (a robot that came back
        after it was given up for lost, or a rescue made before a re-plan reached it): a plan version without it,
        so that the robot does not walk there for nothing (and the victim is not rescued twice)."""
        assert self.plan is not None
        ahead = {rid: self._ahead(rid) for rid in self._plan_robots(self.plan)}
        pruned = {rid: gone for rid, seq in ahead.items()
                  if (gone := [t for t in seq if self.state.rescued.get(t, rid) != rid])}
        if not pruned:
            return
        sequences = {rid: [t for t in seq if t not in pruned.get(rid, ())] for rid, seq in ahead.items()}
        version = self._next_version()
        if version is None:
            return
        groups = {r: int(g) for r, g in enumerate(self.plan.groups)}
        plan = self._plan_message(version, "prune", sequences, groups)
        log.info("AP %d: allocation v%d drops victims rescued by another robot: %s", self.pid, version,
                 {r: v for r, v in sorted(pruned.items())})
        self._send_plan(plan)
        self.plans.append({"version": version, "algorithm": "prune", "seconds": 0.0, "total_travel": None,
                           "reason": "rescued by another robot", "pruned": {str(r): v for r, v in pruned.items()},
                           "robots": sorted(sequences)})

    def _plan_message(self, version: int, algorithm: str, sequences: dict[int, list[int]],
                      groups: dict[int, int]) -> wire.PlanMessage:
        """A plan indexed by robot id; robots outside it get no targets."""
        n = self.cfg.robots
        return wire.PlanMessage.from_sequences(
            self.pid, version, algorithm[:32],
            np.array([groups.get(r, min(self.alive_aps)) for r in range(n)], dtype=np.uint8),
            [np.array(sequences.get(r, []), dtype=np.int64) for r in range(n)])

    def _adopt_plan(self, plan: wire.PlanMessage) -> None:
        self.plan = plan
        n_v = len(self.poi.victims) if self.poi is not None else 65_535
        for r in range(len(plan.groups)):  # the victims each robot may claim (edge/claims.py: no plan, no rescue)
            self.assigned_ever.setdefault(r, set()).update(int(t) for t in plan.sequence(r) if int(t) < n_v)
        self.task_resends = {}
        self.planned_for.update(self._plan_robots(plan))

    def _dispatch_robots(self, plan: wire.PlanMessage) -> list[int]:
        """Robots to send this plan's tasks to: those with targets in it, and those that hold an older plan's
        targets and have none in this one (an empty task list stops them: left alone, a robot whose victims
        went to others would walk on to them, and rescue them twice)."""
        with_targets = set(self._plan_robots(plan))
        emptied = {r for r, st in self.status.items()
                   if r not in with_targets and 0 < st.allocation_version < plan.allocation_version}
        return sorted(with_targets | emptied)

    @staticmethod
    def _plan_robots(plan: wire.PlanMessage) -> list[int]:
        """Robots with targets in the plan."""
        return [r for r in range(len(plan.groups)) if len(plan.sequence(r))]

    # ----------------------------------------------------------------- dispatch

    def _dispatch(self, now: float) -> None:
        plan = self.plan
        if plan is None or self.poi is None:
            return
        for rid in self._dispatch_robots(plan):
            if int(plan.groups[rid]) != self.pid:
                continue
            st = self.status.get(rid)
            version, resend = self.task_resends.get(rid, (-1, None))
            if resend is None or version != plan.allocation_version:
                resend = Resend(TASKS_BACKOFF)
                self.task_resends[rid] = (plan.allocation_version, resend)
            if st is not None and st.allocation_version >= plan.allocation_version:
                resend.acked()  # its status is the acknowledgement
                continue
            if resend.done == "acked":
                resend.rearm()  # the robot went back (restarted fresh): its tasks again
            if not resend.is_due(now):
                continue
            targets = [int(t) for t in plan.sequence(rid)
                       if t >= len(self.poi.victims) or int(t) not in self.state.rescued]
            msg = wire.TasksMessage(robot_id=rid, ap_id=self.pid, allocation_version=plan.allocation_version,
                                    targets=np.array(targets, dtype=np.uint16))
            self.bus.publish(self.keys.tasks(rid), msg, receiver="robot")
            self.small_sends["tasks"] += 1
            self.small_sends["tasks_repeats"] += resend.sends > 0
            resend.sent(now)
            self.first_dispatch_mono.setdefault(rid, time.monotonic())

    # ----------------------------------------------------------------- report

    def counters(self) -> dict[str, Any]:
        # the model path's refusals (edge/model_checks.py), counted by the receiver, in the report's `refused` too
        for reason in MODEL_REFUSALS:
            if self.models.counts.get(reason):
                self.refusals.counts[("model", reason)] = self.models.counts[reason]
        quarantined = sum(1 for f in self.models.failures if str(f.get("error", "")).startswith("quarantined"))
        if quarantined:
            self.refusals.counts[("model", "quarantined")] = quarantined
        return {
            "lead": self.is_lead,
            "first_dispatch_mono": {str(r): round(t, 4) for r, t in sorted(self.first_dispatch_mono.items())},
            "victims_total": self.state.n_victims,
            "victims_rescued": len(self.state.rescued),
            "rescued_by": {str(v): int(r) for v, r in sorted(self.state.rescued.items())},
            "duplicate_rescues": self.state.duplicate_rescues,
            "given_up": {str(v): r for v, r in sorted(self.state.given_up.items())},
            "given_up_proofs": {str(v): p for v, p in sorted(self.state.proofs.items())},
            "refusals": self.state.refusals,
            "taken_back": self.watchdog_events,
            "plans": self.plans,
            "learned_candidates": self.candidates,
            "poi_received_s": self.poi_at,
            "adopted_plans": self.adopted,
            "completed": self.completed_at is not None,
            "robots_seen": sorted(self.status),
            "robots_out_of_energy": sorted(r for r, s in self.status.items() if s.state.name == "out_of_energy"),
            "models": self.models.report_entries() if self.is_lead else [],
            "model_rx": self.models.counters(),
            "model_poll_stalls": self.model_poll.stalls,  # ticks that went on while a model was still finishing
            "model_failures": self.models.failures,
            "joint": self.joint,
            "refused_claims": [{"robot": r, "victim": v} for r, v in sorted(self.refused_claims)],
            "unverified_claims": self.unverified_claims,
            "refuted_proofs": self.refuted_proofs,
            # what this AP sent of tasks, plans and mission_complete (docs/wire.md §2a), repeats among them
            "small_sends": dict(self.small_sends),
        }
