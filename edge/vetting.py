"""The AP's checks on what robots and other APs say (docs/security.md): a status, an event or a plan is taken
in only if it is plausible; rescue claims are credited only near the robot's reported trail, for victims a plan
gave it. Every refusal is counted (`common.trust.Refusals`).

Pure: the time a check runs at is an argument.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common import wire
from common.config import MissionConfig
from common.signing import MissionSigning
from common.trust import (
    FRESH,
    LATE,
    MAX_SEQ_STEP,
    MAX_VERSION,
    MAX_VERSION_STEP,
    RESTART,
    Refusals,
    ReplayGuard,
    id_in_key,
)
from common.world import FULL_ENERGY, RESCUE_COST_MAX
from edge.claims import RESCUE_REACH, RobotTrail, SpeedBound, beyond_reach_refuted, chebyshev, top_speed
from edge.view import APView

#: The most statuses a robot sends per status period (`Vetting.seq_bound`): one per period, one per new plan,
#: one per end of a walk, with room to spare.
SEQ_PER_PERIOD = 4.0
#: The refuted beyond_reach proofs an AP keeps for its report (each is counted in `refused.event` regardless).
REFUTED_KEPT = 256


@dataclass
class StatusVerdict:
    """A status that passed the checks; `restarted`: its robot process started afresh."""

    restarted: bool
    first_heard: bool  # no status of this robot before (nothing to check its claims against)


@dataclass
class Vetting:
    cfg: MissionConfig
    pid: int
    view: APView
    refusals: Refusals
    trails: dict[int, RobotTrail] = field(default_factory=dict)  # robot -> its reported (steps, position) points
    speed_bounds: dict[int, SpeedBound] = field(default_factory=dict)  # steps bounded by time at top speed
    seq_bounds: dict[int, SpeedBound] = field(default_factory=dict)  # status numbers bounded by time the same way
    refused_claims: set[tuple[int, int]] = field(default_factory=set)  # (robot, victim) rescue claims refused
    unverified_claims: list[dict[str, int]] = field(default_factory=list)  # claims in the first status heard
    deferred_claims: set[tuple[int, int]] = field(default_factory=set)  # claims no known plan gave the robot (yet)
    #: beyond_reach proofs the AP's map refutes, for the report: the first REFUTED_KEPT (the refusals count all)
    refuted_proofs: list[dict[str, Any]] = field(default_factory=list)
    #: a secured mission's keys: a status or event counts only with its robot's signature for its key (None: plain)
    signing: MissionSigning | None = None
    #: secured: each robot's signed report numbers and signing times heard (replays refused; bounded per robot)
    status_replays: ReplayGuard = field(default_factory=lambda: ReplayGuard(window=0))  # an old status: overtaken
    event_replays: ReplayGuard = field(default_factory=ReplayGuard)  # events out of order are taken, once each
    wall_clock: Callable[[], float] = time.time  # the signing-time window is on the wall clock (the robots' too)

    def __post_init__(self) -> None:
        self.speed = top_speed(self.cfg.robot.step_delay_s)

    def robot_sender_ok(self, msg_type: str, rid: int, key: str) -> bool:
        """A robot id of this mission, the one its key names."""
        if not 0 <= rid < self.cfg.robots:
            self.refusals.refuse(msg_type, "robot id outside the mission", f"robot {rid}")
            return False
        if id_in_key(key, "robot") != rid:
            self.refusals.refuse(msg_type, "robot id differs from its key", f"robot {rid} on {key}")
            return False
        return True

    def signed_by_robot(self, msg_type: str, msg: wire.StatusMessage | wire.EventMessage, key: str) -> bool:
        """A plain mission: always. A secured one: only with the robot's own signature for this key (an AP's
        credentials may put on any robot's key in the edge's mesh, and the ACL sees only the link); refused and
        counted otherwise (`status: unsigned`, `event: signature invalid`, ...)."""
        if self.signing is None:
            return True
        refused = self.signing.report_refusal(msg, key)
        if refused is None:
            return True
        self.refusals.refuse(msg_type, refused, f"robot {msg.robot_id} seq {msg.seq} on {key}")
        return False

    def poi_signed(self, msg: wire.PoiMessage, key: str) -> bool:
        """A plain mission: always. A secured one: only the scanner's signed set for this key (else the first
        forged set an AP's credentials put on the PoI key would be the one in force); refused and counted."""
        refused = None if self.signing is None else self.signing.poi_refusal(msg, key)
        if refused is not None:
            self.refusals.refuse("poi", refused, f"v{msg.version} on {key}")
        return refused is None

    def replay_verdict(self, msg_type: str, msg: wire.StatusMessage | wire.EventMessage) -> str | None:
        """A secured mission, once the signature is the robot's: None if the report is a replay or signed outside
        the time window (refused and counted: `status: signed too long ago (a replay)`, `event: replayed`, ...),
        else the verdict of common/trust.py `ReplayGuard` (FRESH, LATE, RESTART). A plain mission: FRESH."""
        if self.signing is None:
            return FRESH
        refused = self.signing.report_time_refusal(msg, self.wall_clock())
        guard = self.status_replays if msg_type == "status" else self.event_replays
        verdict = guard.check(msg.robot_id, msg_type, int(msg.seq), msg.signed_at) if refused is None else refused
        if verdict in (FRESH, LATE, RESTART):
            return verdict
        self.refusals.refuse(msg_type, verdict, f"robot {msg.robot_id} seq {msg.seq} signed at {msg.signed_at:.3f}")
        return None

    def event_replayed(self, msg: wire.EventMessage) -> bool:
        """Whether a (signed, secured) event is refused as a replay or for its signing time (counted)."""
        return self.replay_verdict("event", msg) is None

    def plan(self, msg: wire.PlanMessage, key: str, own_versions: set[int]) -> str:
        """"adopt": a plan from another AP of this mission, on that AP's own key, for this fleet, a plausible
        version step ahead; "forged": one in this AP's own name that it never made (refused: the lead overtakes
        it); "no": refused, or one of this AP's own plans come back to it."""
        v = msg.allocation_version
        if msg.ap_id >= self.cfg.aps or id_in_key(key, "ap") != msg.ap_id:
            self.refusals.refuse("plan", "ap id outside the mission or differs from its key", f"AP {msg.ap_id}")
            return "no"
        if len(msg.groups) != self.cfg.robots or (len(msg.groups) and int(msg.groups.max()) >= self.cfg.aps):
            self.refusals.refuse("plan", "groups do not fit the mission", f"{len(msg.groups)} robots")
            return "no"
        poi = self.view.poi
        if poi is not None and len(msg.targets) and int(msg.targets.max()) >= len(poi.targets):
            self.refusals.refuse("plan", "target id outside the PoI set")
            return "no"
        if msg.ap_id == self.pid:
            if v not in own_versions:
                self.refusals.refuse("plan", "in this AP's name, never made by it", f"v{v}")
                return "forged"
            return "no"  # its own plans come back to it: nothing to adopt
        known = self.view.plan.allocation_version if self.view.plan is not None else 0
        if v > min(known + MAX_VERSION_STEP, MAX_VERSION):
            self.refusals.refuse("plan", "version jump", f"v{v} after v{known}")
            return "no"
        return "adopt"

    def status(self, msg: wire.StatusMessage, key: str, now: float) -> StatusVerdict | None:
        """The checks on one status; None if it is refused (or old). Passed, its trail point and number are noted."""
        rid = msg.robot_id
        if not self.robot_sender_ok("status", rid, key) or not self.signed_by_robot("status", msg, key):
            return None
        verdict = self.replay_verdict("status", msg)
        if verdict is None:
            return None
        prev = self.view.status.get(rid)
        restarted = False
        if prev is not None:
            # A robot process that restarted numbers its statuses afresh (lower) and holds no allocation yet; in a
            # secured mission it also signs later than every status heard (a replay of its first ones does not)
            restarted = msg.allocation_version < 0 and msg.seq <= prev.seq and verdict in (FRESH, RESTART)
            if msg.seq <= prev.seq and not restarted:
                return None  # an old one, overtaken on the way
            if msg.seq > prev.seq + MAX_SEQ_STEP:
                self.refusals.refuse("status", "sequence jump", f"robot {rid} seq {msg.seq} after {prev.seq}")
                return None
            if not restarted and not self.seq_bound(rid).allows(int(msg.seq), now):
                # a status far ahead of the robot's pace would make its genuine ones look old, for minutes
                self.refusals.refuse("status", "sequence ahead of the robot's pace",
                                     f"robot {rid} seq {msg.seq} after {prev.seq}")
                return None
        if not self.view.on_map(msg.x, msg.y):  # a route planned from there would index outside the map
            self.refusals.refuse("status", "position off the map", f"robot {rid} at ({msg.x},{msg.y})")
            return None
        # a move costs at most sqrt(2), a rescue at most RESCUE_COST_MAX, a charge fills to FULL_ENERGY: no more
        if msg.battery > FULL_ENERGY + 1e-3 or \
                msg.energy_used > msg.steps * math.sqrt(2.0) + len(msg.rescued) * RESCUE_COST_MAX + 1e-3:
            self.refusals.refuse("status", "energy beyond what its steps and rescues cost",
                                 f"robot {rid} battery {msg.battery:.1f}, used {msg.energy_used:.1f} in "
                                 f"{msg.steps} steps")
            return None
        trail = self.trails.setdefault(rid, RobotTrail())
        xy = (int(msg.x), int(msg.y))
        if prev is not None and msg.steps < prev.steps:
            if msg.allocation_version >= 0 or len(msg.rescued):
                self.refusals.refuse("status", "steps went back", f"robot {rid} {msg.steps} after {prev.steps}")
                return None
            trail.reset()  # a robot whose body started afresh (no state file): nothing done yet, a new trail
            self.speed_bound(rid).reset()
        elif not trail.consistent(int(msg.steps), xy):
            self.refusals.refuse("status", "position unreachable from its last reports",
                                 f"robot {rid} at {xy} after {msg.steps} steps")
            return None
        if not self.steps_in_time("status", rid, int(msg.steps), now):
            return None
        trail.add(int(msg.steps), xy)
        if restarted:
            self.seq_bound(rid).reset()  # a restarted process numbers afresh (its events' guard sees it itself)
        self.seq_bound(rid).note(int(msg.seq), now)
        return StatusVerdict(restarted=restarted, first_heard=prev is None)

    def credited(self, msg: wire.StatusMessage, first_heard: bool) -> list[int]:
        """The victims of an accepted status's rescue list to credit to its robot now (not yet rescued, the claim
        plausible)."""
        rid, out = msg.robot_id, []
        trail = self.trails[rid]
        rescued = self.view.state.rescued
        ids, poi = msg.rescued, self.view.poi
        if poi is not None and len(ids) and int(ids[-1]) >= len(poi.victims):  # sorted: the last is the largest
            # counted once per status, not per id (a status may list 65,535 of them), and never remembered
            bad = int((ids >= len(poi.victims)).sum())
            self.refusals.refuse("status", "victim id outside the PoI set", f"robot {rid}: {bad} ids")
            ids = ids[ids < len(poi.victims)]
        for v in ids.tolist():
            v = int(v)
            if v in rescued or v in out:
                continue
            if (rid, v) in self.refused_claims:
                # refused before (counted once): possible after all if the trail has come near the victim since
                # (a rescue whose event was lost, claimed ahead of the robot by a forger on its key)
                if self.claim_now_near(rid, v, trail, int(msg.steps)):
                    self.refused_claims.discard((rid, v))
                    out.append(v)
                continue
            if self.claim_possible("status", rid, v, trail, first_heard):
                out.append(v)
        return out

    def claim_now_near(self, rid: int, v: int, trail: RobotTrail, steps: int) -> bool:
        poi, assigned = self.view.poi, self.view.assigned_ever
        if poi is None or not 0 <= v < len(poi.victims) or (assigned and v not in assigned.get(rid, set())):
            return False
        return trail.passed_near_around(steps, (int(poi.victims[v][0]), int(poi.victims[v][1])))

    def claim_possible(self, msg_type: str, rid: int, v: int, trail: RobotTrail, first_heard: bool) -> bool:
        """A rescue claim whose victim the robot's reported trail came near; refused (once per robot and victim,
        counted, logged) if it never did. Claims in the first status heard of a robot cannot be checked."""
        poi = self.view.poi
        if poi is None:
            return False  # the status repeats every rescue: checked once the PoIs are known
        if not 0 <= v < len(poi.victims):
            # counted, not remembered per id: a status may list 65,535 of them, and the memory is per victim
            self.refusals.refuse(msg_type, "victim id outside the PoI set", f"robot {rid} victim {v}")
            return False
        if first_heard:
            self.unverified_claims.append({"robot": rid, "victim": v})
            return True
        if not self.claim_assigned(msg_type, rid, v):
            return False
        xy = (int(poi.victims[v][0]), int(poi.victims[v][1]))
        if trail.passed_near(xy):
            return True
        self.refused_claims.add((rid, v))
        self.refusals.refuse(msg_type, "rescue claim off the robot's reported path",
                             f"robot {rid} victim {v} at {xy}")
        return False

    def speed_bound(self, rid: int) -> SpeedBound:
        if rid not in self.speed_bounds:
            limit = self.speed * (self.cfg.timeout_s + 60.0)  # no mission runs longer: no report passes it
            self.speed_bounds[rid] = SpeedBound(self.speed, limit)
        return self.speed_bounds[rid]

    def seq_bound(self, rid: int) -> SpeedBound:
        """Status numbers bounded by time like steps: a robot sends at most a few statuses per status period (the
        period, plus one on each new plan and each end of a walk)."""
        if rid not in self.seq_bounds:
            period = min(self.cfg.robot.status_period_s, self.cfg.robot.idle_status_period_s)
            self.seq_bounds[rid] = SpeedBound(SEQ_PER_PERIOD / period, float("inf"))
        return self.seq_bounds[rid]

    def steps_in_time(self, msg_type: str, rid: int, steps: int, now: float) -> bool:
        """Steps a robot can have made in the time since this AP first heard it, at its top speed; refused (and
        counted) otherwise. Noted as accepted when they are."""
        bound = self.speed_bound(rid)
        if not bound.allows(steps, now):
            self.refusals.refuse(msg_type, "steps beyond the robot's top speed",
                                 f"robot {rid} {steps} steps, anchor {bound.anchor}")
            return False
        bound.note(steps, now)
        return True

    def claim_assigned(self, msg_type: str, rid: int, v: int) -> bool:
        """A robot rescues only targets a plan gave it: a claim of a victim that no plan this AP knows gave that
        robot is not credited (counted once per robot and victim, kept open: a plan that came late credits it
        with the next status, which repeats every rescue). An AP that knows no plan at all cannot check it."""
        assigned = self.view.assigned_ever
        if not assigned or v in assigned.get(rid, set()):
            return True
        if (rid, v) not in self.deferred_claims:
            self.deferred_claims.add((rid, v))
            self.refusals.refuse(msg_type, "rescue claim of a victim no plan gave the robot", f"robot {rid} victim {v}")
        return False

    def event(self, msg: wire.EventMessage, key: str, now: float) -> bool:
        """The checks on one event; passed, its trail point is noted."""
        rid = msg.robot_id
        if not self.robot_sender_ok("event", rid, key) or not self.signed_by_robot("event", msg, key):
            return False
        if self.event_replayed(msg):
            return False
        if not self.view.on_map(msg.x, msg.y):  # a route planned from there would index outside the map
            self.refusals.refuse("status", "position off the map", f"robot {rid} at ({msg.x},{msg.y})")
            return False
        trail = self.trails.setdefault(rid, RobotTrail())
        xy = (int(msg.x), int(msg.y))
        if not trail.consistent(int(msg.steps), xy):
            self.refusals.refuse("event", "position unreachable from its last reports",
                                 f"robot {rid} {msg.kind.name} at {xy} after {msg.steps} steps")
            return False
        if not self.steps_in_time("event", rid, int(msg.steps), now):
            return False
        if msg.kind.name == "rescued":
            v, poi = msg.target_id, self.view.poi
            if poi is None or not 0 <= v < len(poi.victims):
                return False  # the status repeats it once the PoIs are known
            if not self.claim_assigned("event", rid, v):
                return False  # the status repeats it: credited once a plan this AP knows gave it to the robot
            if chebyshev(xy, (int(poi.victims[v][0]), int(poi.victims[v][1]))) > RESCUE_REACH:
                self.refused_claims.add((rid, v))
                self.refusals.refuse("event", "rescue away from the victim", f"robot {rid} victim {v} at {xy}")
                return False
        trail.add(int(msg.steps), xy)
        return True

    def proof_refuted(self, msg: wire.EventMessage) -> bool:
        """One robot's `beyond_reach` is not a proof: this AP checks it on its own knowledge map (every robot's
        sensed obstacles, unknown cells free) with its own distances. Refuted, the victim is re-planned to another
        robot (the refuser stays forbidden it where it stands); if the AP's map agrees, it is given up."""
        poi, knowledge = self.view.poi, self.view.knowledge
        if poi is None or knowledge is None:
            return False
        v = msg.target_id
        xy = (int(poi.victims[v][0]), int(poi.victims[v][1]))
        stations = [(int(x), int(y)) for x, y in poi.stations]
        refuted, home = beyond_reach_refuted(knowledge.grid, xy, stations, corner_cutting=self.cfg.world.corner_cutting)
        if refuted:
            if len(self.refuted_proofs) < REFUTED_KEPT:  # a robot's own key may send any number of them
                self.refuted_proofs.append({"robot": msg.robot_id, "victim": v,
                                            "ap_distance_to_station": round(home, 3),
                                            "robot_distance_to_station": round(msg.home, 3)})
            self.refusals.refuse("event", "beyond_reach the AP's own map refutes",
                                 f"robot {msg.robot_id} victim {v}: {home:.1f} to a station on the AP's map")
        return refuted
