"""The AP's logic, pure: `Lead.step(now, events) -> actions` (docs/architecture.md, "The AP").

Every AP runs one: it hears every robot, vets what it hears (edge/vetting.py), adopts the newest plan and sends its
own group's tasks (edge/dispatch.py). The one that leads (the lowest AP id alive, edge/membership.py) also walks
the phases of `LeadPhase`: it makes the plans (edge/replanning.py), takes victims back from robots that cannot do
them (edge/takeback.py), trains the allocator further once the models are back (edge/further.py), and declares
the mission complete. `edge.ap.APProcess` is the shell that turns messages into events and actions into puts.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from enum import Enum
from typing import Any

from common import wire
from common.config import MissionConfig
from common.keys import Keys
from common.transport import Inbound, Presence
from common.trust import Refusals
from common.world import FULL_ENERGY
from edge.dispatch import Dispatch
from edge.events import Action, Event, ForgetModelVersions, ModelIn, Outbox, QueryPoi, Tick
from edge.further import JointTraining
from edge.joint import KnowledgeMap
from edge.membership import Membership
from edge.mission import PROOF_CODES
from edge.replanning import Planner
from edge.takeback import TakeBack
from edge.vetting import Vetting
from edge.view import APView

log = logging.getLogger("bjot.ap")

#: Once every robot alive has reported, the first plan waits until no new robot has reported for this long
#: (robots still starting; at most `join_timeout_s` from the first report).
JOIN_GRACE_S = 10.0
#: Every victim is rescued and the background pre-training still runs: the lead waits for it, so that joint
#: training (Algorithm 1) follows. Its training stops at `allocation.pretrain_seconds`, and set-up and the learned
#: plan's rollout come on top, so the wait is twice that cap plus this slack (docs/scale.md has the times
#: measured); past it the mission completes without joint training, and says so.
PRETRAIN_WAIT_SLACK_S = 30.0
#: Every robot is done and victims remain: late events may still arrive, so the lead re-plans this long after.
ALL_DONE_SETTLE_S = 1.0


class LeadPhase(Enum):
    """Where the lead is in the mission. JOINING until the first plan; then WALKING (victims open, robots at
    work) and ALL_DONE (every robot done, victims open: a re-plan after `ALL_DONE_SETTLE_S`) alternate; once the
    first round is done (every robot done, or every victim rescued) with joint training wanted, PRETRAINING (every
    victim rescued, the background pre-training still runs), WAITING_FOR_MODELS and JOINT_TRAINING (announced in
    one step, trained on a thread from the next on) come before WALKING again or COMPLETE (no victim open)."""

    JOINING = "joining"
    WALKING = "walking"
    ALL_DONE = "all done"
    PRETRAINING = "waiting for the pre-training"
    WAITING_FOR_MODELS = "waiting for models"
    JOINT_TRAINING = "joint training"
    COMPLETE = "complete"


class Lead:
    """One AP's state and decisions; no I/O, no clock of its own (`clock` only times the work it does)."""

    def __init__(self, cfg: MissionConfig, pid: int, keys: Keys, refusals: Refusals, clock: Callable[[], float],
                 started_at: float, take_in: Callable[[], None] = lambda: None) -> None:
        """`take_in`: what the shell does to take in the messages that arrived while a long re-plan ran."""
        self.cfg, self.pid, self.keys, self.refusals = cfg, pid, keys, refusals
        self.started_at = started_at
        self.members = Membership(cfg, pid, started_at)
        self.view = APView(cfg, pid, self.members)
        self.out = Outbox()
        self.vetting = Vetting(cfg, pid, self.view, refusals)
        self.dispatch = Dispatch(cfg, pid, keys, self.view, self.out, clock)
        self.planner = Planner(cfg, pid, self.view, self.dispatch, clock, started_at, take_in)
        self.takeback = TakeBack(cfg, pid, self.view, started_at)
        self.joint = JointTraining(cfg, pid, self.view, self.planner, clock)
        self.phase = LeadPhase.JOINING
        self.poi_at: float | None = None
        self.next_poi_query = 0.0
        self.completed_at: float | None = None
        self.all_done_since: float | None = None
        self.all_rescued_at: float | None = None
        self.futile_key: tuple | None = None  # the state in which a re-plan placed none of the open victims

    def is_lead(self, now: float) -> bool:
        return self.members.is_lead(now)

    def step(self, now: float, events: Iterable[Event]) -> list[Action]:
        """Take in `events` at time `now`; the actions they call for, in order."""
        for event in events:
            if isinstance(event, Tick):
                self._tick(now)
            elif isinstance(event, Presence):
                self._on_presence(event, now)
            elif isinstance(event, ModelIn):
                self.joint.received[event.model.robot_id] = event.model
            elif isinstance(event, Inbound):
                self._on_message(event, now)
        return self.out.take()

    # ----------------------------------------------------------------- inbound

    def _on_message(self, item: Inbound, now: float) -> None:
        msg, view = item.message, self.view
        if isinstance(msg, wire.PoiMessage):
            if self.vetting.poi_signed(msg, item.key):
                self._on_poi(msg, now)
        elif isinstance(msg, wire.KnowledgeMessage):
            if view.knowledge is not None and self.vetting.robot_sender_ok("knowledge", msg.robot_id, item.key):
                view.knowledge.add(msg.obstacles)
                view.knowledge.add_free(msg.free)  # known ways between stations (relocations)
        elif isinstance(msg, wire.StatusMessage):
            verdict = self.vetting.status(msg, item.key, now)
            if verdict is None:
                return
            rid = msg.robot_id
            view.status[rid] = msg
            self.dispatch.heard_robot(rid, msg.allocation_version)
            view.heard_at.setdefault(rid, now)
            for v in self.vetting.credited(msg, verdict.first_heard):
                view.state.record_rescue(v, rid)
        elif isinstance(msg, wire.EventMessage):
            if self.vetting.event(msg, item.key, now):
                self._on_event(msg, now)
        elif isinstance(msg, wire.PlanMessage):
            self._on_plan(msg, item.key, now)

    def _on_poi(self, msg: wire.PoiMessage, now: float) -> None:
        view = self.view
        if (len(msg.victims), len(msg.stations)) != (self.cfg.victims, self.cfg.n_stations):
            self.refusals.refuse("poi", "not this mission's victims and stations",
                                 f"{len(msg.victims)} victims, {len(msg.stations)} stations")
        elif view.poi is not None and msg != view.poi:
            # Plans and rescues index the PoI set in force: one that changes under them is refused.
            self.refusals.refuse("poi", "differs from the PoI set in force", f"v{msg.version}")
        elif view.poi is None:
            view.poi = msg
            if self.poi_at is None:
                self.poi_at = round(now - self.started_at, 3)
            view.state.n_victims = len(msg.victims)
            view.knowledge = KnowledgeMap(msg.width, msg.height)
            for rid in [r for r, st in view.status.items() if not view.on_map(st.x, st.y)]:
                self.refusals.refuse("status", "position off the map", f"robot {rid}")
                del view.status[rid]  # heard before the map was known

    def _on_plan(self, msg: wire.PlanMessage, key: str, now: float) -> None:
        verdict = self.vetting.plan(msg, key, self.planner.own_versions)
        if verdict == "forged":
            self.planner.overtake(msg.allocation_version, now, self.is_lead(now))
            return
        if verdict != "adopt":
            return
        plan = self.view.plan
        # Ties (two APs both believed they led, e.g. across a router restart) go to the lower AP id.
        if plan is None or (msg.allocation_version, -msg.ap_id) > (plan.allocation_version, -plan.ap_id):
            self.dispatch.adopt(msg)
            self.planner.keep_others_plan(msg)

    def _on_event(self, msg: wire.EventMessage, now: float) -> None:
        view = self.view
        if msg.kind.name == "rescued":
            if view.state.record_rescue(msg.target_id, msg.robot_id):
                log.info("AP %d: victim %d rescued by robot %d (%d/%d)", self.pid, msg.target_id, msg.robot_id,
                         len(view.state.rescued), view.state.n_victims)
        elif msg.kind.name == "charged" and view.poi is not None and msg.target_id >= len(view.poi.victims):
            again = view.record_charge(msg.robot_id, msg.target_id)  # refused elsewhere: asked again from here
            if again:
                log.info("AP %d: robot %d charged at station %d, new to it: victims %s asked of it again", self.pid,
                         msg.robot_id, msg.target_id - len(view.poi.victims), again)
            for v in again:
                self.planner.returned[v] = f"re-offered to robot {msg.robot_id} at a station new to it"
        elif msg.kind.name == "unreachable" and view.poi is not None and 0 <= msg.target_id < len(view.poi.victims):
            self._on_refusal(msg, now)

    def _on_refusal(self, msg: wire.EventMessage, now: float) -> None:
        v, code = msg.target_id, msg.reason.name
        record = {"robot": msg.robot_id, "victim": v, "code": code, "position": [msg.x, msg.y],
                  "battery": round(msg.battery, 3), "need": round(msg.need, 3), "home": round(msg.home, 3),
                  "t": round(now - self.started_at, 2)}
        if not self.view.state.record_refusal(v, msg.robot_id, (msg.x, msg.y), record):
            return
        log.info("AP %d: robot %d refused victim %d (%s: battery %.1f at (%d,%d), needs %.1f, way home %.1f)",
                 self.pid, msg.robot_id, v, code, msg.battery, msg.x, msg.y, msg.need, msg.home)
        if code in PROOF_CODES and self.vetting.proof_refuted(msg):
            self.planner.returned[v] = f"refused by robot {msg.robot_id} ({code}, refuted by AP {self.pid}'s map)"
        elif code in PROOF_CODES:
            home = msg.home if msg.home < 65_535 else float("inf")
            proof = {"victim": v, "distance_to_station": None if home == float("inf") else round(home, 3),
                     "need_from_full": round(msg.need, 3), "full_energy": FULL_ENERGY, "reachable": False,
                     "on": f"robot {msg.robot_id}'s sensed map (unknown cells free: a lower bound)"}
            self.view.state.give_up(v, f"beyond reach: {code} reported by robot {msg.robot_id}", proof)
        else:
            self.planner.returned[v] = f"refused by robot {msg.robot_id} ({code})"

    def _on_presence(self, p: Presence, now: float) -> None:
        change = self.members.presence(p, now)
        if change is None:
            return
        if change.came:
            self.dispatch.rearm(p.role, p.pid)  # a process (re)started: what it had may be lost
        if change.returned and p.role == "robot":
            self.out.add(ForgetModelVersions(p.pid))  # a restarted robot numbers its models afresh
            self.view.taken_back.discard(p.pid)
        if change.left:
            log.warning("AP %d: %s %d left", self.pid, p.role, p.pid)

    # ----------------------------------------------------------------- periodic work

    def _tick(self, now: float) -> None:
        if self.view.poi is None:
            if now >= self.next_poi_query:
                self.next_poi_query = now + 1.0
                self.out.add(QueryPoi(timeout_s=1.0))
            return
        if self.is_lead(now):
            self._lead(now)
            self.dispatch.phase(now, self.phase_report(now))
        self.dispatch.tasks(now)
        self.planner.estimate_next()

    def _lead(self, now: float) -> None:
        planner = self.planner
        if self.view.plan is None:
            self.phase = LeadPhase.JOINING
            if self._joined(now):
                planner.make("first plan", now)
            if self.view.plan is not None:
                self.phase = LeadPhase.WALKING
            return
        if self.phase is LeadPhase.JOINT_TRAINING and self._training_further(now):
            return
        planner.train_after_takeover()
        planner.regroup_lost_aps(now)
        planner.follow_moves(now)  # relocations (edge/relocation.py): a re-plan when one reached a station
        self.takeback.sweep(now, planner.returned)
        planner.prune_rescued_elsewhere(now)
        planner.fold_in_joiners(now)
        if planner.training and planner.background is not None and planner.background.done():
            planner.consider_learned(now)
        if planner.returned and self.view.state.remaining():
            planner.make("; ".join(sorted(set(planner.returned.values())))[:200], now, quick=True)
        self.dispatch.repeat_plan(now)
        self.phase = self._next_phase(now)
        if self.phase is LeadPhase.JOINT_TRAINING:
            self.dispatch.phase(now, self.joint.announcement())
        elif self.phase is LeadPhase.COMPLETE:
            self._complete(now)
        elif self.phase is LeadPhase.ALL_DONE:
            self._all_done(now)
        elif self.phase is LeadPhase.WALKING:
            self.all_done_since = None

    def _training_further(self, now: float) -> bool:
        """Joint training (announced in the step before) runs on a thread of its own while the loop keeps turning;
        nothing is planned meanwhile (it trains the planner's allocator), the plan in force is repeated. True while
        it runs."""
        self.joint.start()
        if not self.joint.running():
            return False
        self.dispatch.repeat_plan(now)
        return True

    def _joined(self, now: float) -> bool:
        """Time for the first plan: every robot has reported, or the join timeout has passed since the first
        report, or every robot alive has reported and none has joined for a short grace."""
        heard = self.view.heard_at
        joined = len(self.view.status) >= self.cfg.robots
        waited = bool(heard) and now - min(heard.values()) >= self.cfg.join_timeout_s
        # A robot that died before reporting need not cost the whole join timeout: once every robot alive has
        # reported and none has joined for a short grace, the robots still starting are folded in later.
        alive = self.members.alive_robots
        alive_reported = bool(alive) and alive <= set(self.view.status)
        last_join = max(heard.values(), default=now)
        return joined or waited or (alive_reported and now - last_join >= min(self.cfg.join_timeout_s, JOIN_GRACE_S))

    def _next_phase(self, now: float) -> LeadPhase:
        """The phase the facts put the lead in, once it has a plan."""
        remaining = self.view.state.remaining()
        all_done = self.view.all_robots_done(now)
        if (all_done or not remaining) and not self.joint.done and self.joint.wanted():
            if self.planner.training and not remaining:
                # Algorithm 1 trains the pre-trained allocator further once the models are back: wait for the
                # background pre-training, but not for ever (every victim is rescued already).
                self.all_rescued_at = self.all_rescued_at or now
                wait = 2.0 * self.cfg.allocation.pretrain_seconds + PRETRAIN_WAIT_SLACK_S
                if now - self.all_rescued_at < wait:
                    return LeadPhase.PRETRAINING
                self.joint.result = {"skipped": f"the background pre-training had not finished {wait:.0f} s after "
                                                "the last rescue"}
            elif not self.planner.training:  # (still training with victims open: walk on, train further later)
                if not self.joint.models_in(now):
                    return LeadPhase.WAITING_FOR_MODELS  # Algorithm 1: the models come back first
                return LeadPhase.JOINT_TRAINING
        if not remaining:
            return LeadPhase.COMPLETE
        return LeadPhase.ALL_DONE if all_done else LeadPhase.WALKING

    def _complete(self, now: float) -> None:
        if self.completed_at is None:
            self.completed_at = now
            state = self.view.state
            log.info("AP %d: mission complete: %d/%d rescued, %d given up", self.pid,
                     len(state.rescued), state.n_victims, len(state.given_up))
        self.dispatch.complete(now)

    def _all_done(self, now: float) -> None:
        """Every robot is done and victims remain: once late events have had time to arrive, the allocator again
        (not again and again in a state where it placed none of them)."""
        view = self.view
        if self.all_done_since is None:
            self.all_done_since = now
            return
        if now - self.all_done_since <= ALL_DONE_SETTLE_S:
            return
        if self.planner.give_up_exhausted(now):  # nothing left could change a robot's answer (docs/energy.md)
            return
        if view.replan_key() == self.futile_key:
            return
        assert view.plan is not None
        remaining = view.state.remaining()
        self.all_done_since = None
        log.info("AP %d: %d victims remain after allocation v%d: re-dispatching", self.pid, len(remaining),
                 view.plan.allocation_version)
        self.planner.make(f"{len(remaining)} victims left when every robot was done", now)
        plans = self.planner.plans
        last = plans[-1].get("sequences") or {} if plans else {}
        placed = {t for seq in last.values() for t in seq}
        self.futile_key = view.replan_key() if not placed & set(remaining) else None

    # ----------------------------------------------------------------- phase and report

    def phase_report(self, now: float) -> tuple[str, int, int]:
        """The lead's phase as it tells the launcher (docs/wire.md, control kind 2): its name, and its progress as
        done, total."""
        view, planner = self.view, self.planner
        rescued, victims = len(view.state.rescued), view.state.n_victims
        if view.plan is None:
            return "joining", min(len(view.status), self.cfg.robots), self.cfg.robots
        if self.completed_at is not None:
            return "complete", rescued, victims
        if self.phase is LeadPhase.JOINT_TRAINING:
            return self.joint.announcement()
        if planner.training:
            assert planner.background is not None
            alloc = planner.background.allocator
            trainer = getattr(alloc, "trainer", None)  # MHDQN's, created when its training starts
            total = int(alloc.pretrain_config().total_steps) if hasattr(alloc, "pretrain_config") else 0
            done = min(int(trainer.decisions), total) if trainer is not None and total else 0
            head = "walking; " if view.state.remaining() else "all rescued; waiting for the "
            return f"{head}{alloc.name} pre-training", done, total
        if self.phase is LeadPhase.WAITING_FOR_MODELS:
            expected = len(self.joint.expected(now))
            return "waiting for models", min(len(self.joint.received), expected), expected
        return "walking", rescued, victims

    def report(self, now: float) -> dict[str, Any]:
        """The AP's part of report.json (its process counters)."""
        view, planner, vetting = self.view, self.planner, self.vetting
        state = view.state
        return {
            "lead": self.is_lead(now),
            "first_dispatch_mono": {str(r): round(t, 4) for r, t in sorted(self.dispatch.first_dispatch_mono.items())},
            "victims_total": state.n_victims,
            "victims_rescued": len(state.rescued),
            "rescued_by": {str(v): int(r) for v, r in sorted(state.rescued.items())},
            "duplicate_rescues": state.duplicate_rescues,
            "given_up": {str(v): r for v, r in sorted(state.given_up.items())},
            "given_up_proofs": {str(v): p for v, p in sorted(state.proofs.items())},
            "refusals": state.refusals,
            "taken_back": self.takeback.events,
            "plans": planner.plans,
            "learned_candidates": planner.candidates,
            "poi_received_s": self.poi_at,
            "adopted_plans": planner.adopted,
            "completed": self.completed_at is not None,
            "robots_seen": sorted(view.status),
            "robots_out_of_energy": sorted(r for r, s in view.status.items() if s.state.name == "out_of_energy"),
            "joint": self.joint.result,
            "refused_claims": [{"robot": r, "victim": v} for r, v in sorted(vetting.refused_claims)],
            "unverified_claims": vetting.unverified_claims,
            "refuted_proofs": vetting.refuted_proofs,
            # what this AP sent of tasks, plans and mission_complete (docs/wire.md §2a), repeats among them
            "small_sends": dict(self.dispatch.small_sends),
        }
