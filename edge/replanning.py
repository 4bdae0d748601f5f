"""The lead's plans: the first plan (the allocator, or in anytime mode a fast heuristic while the learned allocator
trains in the background), re-plans of victims that came back (cheapest insertion), regrouping after an AP is lost,
plan versions without victims rescued elsewhere, late joiners folded in, the learned plan weighed against the plan
in force, and the record of every plan for the report.

Pure apart from the allocators it runs (and their background thread): plans go out through `Dispatch`, the time
is an argument or the injected clock (for how long a plan took).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from common import wire
from common.config import MissionConfig
from common.trust import MAX_VERSION, MAX_VERSION_STEP, next_version
from edge.allocation import Allocation, AllocationProblem, CostModel, allocator_options, make_allocator
from edge.anytime import BackgroundTraining, commit_problem, learned_orders, switch_decision, training_summary
from edge.dispatch import Dispatch
from edge.grouping import group_robots
from edge.mission import OUT_OF_SERVICE
from edge.planning import FleetPlan, out_of_service_proofs
from edge.view import APView

log = logging.getLogger("bjot.ap")

#: Robots that report after the plan they could have been in (a fleet still starting, a robot restarted fresh):
#: the lead re-plans the open victims over every robot once no new one has reported for `JOINER_SETTLE_S`, or
#: `JOINER_MAX_WAIT_S` after the first of them, and takes that plan if it ends the mission sooner.
JOINER_SETTLE_S = 3.0
JOINER_MAX_WAIT_S = 15.0
#: Anytime mode: a safety cap on the first plan's local search (the search ends by itself, so the plan does not
#: depend on speed unless the cap acts).
FAST_PLAN_SECONDS = 20.0


class Planner:
    """Every plan this AP makes, and the allocators that make them."""

    def __init__(self, cfg: MissionConfig, pid: int, view: APView, dispatch: Dispatch,
                 clock: Callable[[], float], started_at: float, take_in: Callable[[], None]) -> None:
        """`take_in`: take in what arrived meanwhile (a re-plan that took long weighs the robots' news)."""
        self.cfg, self.pid, self.view, self.dispatch = cfg, pid, view, dispatch
        self.clock, self.started_at, self.take_in = clock, started_at, take_in
        self.allocator = make_allocator(cfg.allocation.algorithm, **allocator_options(cfg.allocation, cfg.seed))
        # Anytime mode (the default) with a learned allocator: the first plan comes from a fast heuristic, and the
        # learned one trains in the background (`background`) and replaces it only where it is better.
        self.anytime = cfg.allocation.mode == "anytime" and hasattr(self.allocator, "replan")
        self.fast_allocator = make_allocator("nn2opt", time_limit_s=FAST_PLAN_SECONDS)
        self.background: BackgroundTraining | None = None
        self.background_done = False
        self.candidates: list[dict[str, Any]] = []  # learned plans weighed against the plan in force
        self.first_problem: AllocationProblem | None = None
        self.first_allocation: Allocation | None = None
        self.cost_model: CostModel | None = None
        self.plans: list[dict[str, Any]] = []
        self.returned: dict[int, str] = {}  # victims to re-plan now -> why
        self.adopted: list[dict[str, Any]] = []  # plans other APs made, as this AP received them
        self.to_estimate: list[tuple[dict[str, Any], wire.PlanMessage]] = []  # adopted plans not costed yet
        self.own_versions: set[int] = set()  # plan versions this AP made (its own plans come back to it)
        self.next_no_robot_log = 0.0
        self.exhaust_key: tuple | None = None  # what `give_up_exhausted` last looked at (it looks again on a change)

    @property
    def training(self) -> bool:
        """The learned allocator trains in the background."""
        return self.background is not None and not self.background_done

    def send(self, plan: wire.PlanMessage, now: float) -> None:
        """Adopt and publish one of this AP's own plans."""
        self.own_versions.add(plan.allocation_version)
        self.dispatch.send_plan(plan, now)

    def next_version(self) -> int | None:
        """The version of a new plan: after the plan in force, and after every version a robot reports holding. A
        lead that took over may not have heard the last plans of the lead before it, and a version number both made
        would split the fleet (a robot takes only a newer version). A version a robot reports beyond a plausible
        step ahead is not followed (a forged status must not use the versions up)."""
        plan = self.view.plan
        known = plan.allocation_version if plan is not None else 0
        held = [int(st.allocation_version) for st in self.view.status.values()
                if known < st.allocation_version <= known + MAX_VERSION_STEP]
        if plan is None and not held:
            return next_version(None)
        return next_version(max([known, *held]))

    def plan_message(self, version: int, algorithm: str, sequences: dict[int, list[int]],
                     groups: dict[int, int]) -> wire.PlanMessage:
        """A plan indexed by robot id; robots outside it get no targets."""
        n = self.cfg.robots
        alive_aps = self.view.members.alive_aps
        return wire.PlanMessage.from_sequences(
            self.pid, version, algorithm[:32],
            np.array([groups.get(r, min(alive_aps)) for r in range(n)], dtype=np.uint8),
            [np.array(sequences.get(r, []), dtype=np.int64) for r in range(n)])

    def make(self, reason: str, now: float, quick: bool = False) -> None:
        """A new plan version: the allocator's (first plan, or every robot done), or, for victims that came back
        (refused, a robot lost or stalled), the plan in force with those victims inserted where they cost least."""
        view = self.view
        assert view.poi is not None and view.knowledge is not None
        robot_ids = view.planning_robots()
        if not robot_ids and self.give_up_out_of_service(now):
            return
        if not robot_ids:
            if now >= self.next_no_robot_log:  # asked again every tick: say it now and then
                self.next_no_robot_log = now + 5.0
                log.error("AP %d: no robot can take tasks (none alive and able among %s)", self.pid,
                          sorted(view.status))
            return
        remaining = view.state.remaining()
        open_ = set(remaining)
        returned = [v for v in self.returned if v in open_]
        self.returned = {}
        t0 = self.clock()
        allocation: Allocation | None = None
        learn_from: AllocationProblem | None = None
        # Anytime: after the first plan every re-plan is an insertion into the plan in force (milliseconds);
        # the learned allocator's plan arrives through `consider_learned`.
        if (quick or self.anytime) and view.plan is not None:
            orders = view.remaining_orders(robot_ids)
            algorithm = "insertion"
        else:
            problem = view.current_problem(robot_ids, remaining, self.cost_model)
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
        fleet = view.route_planner(robot_ids)(orders, extra)
        for v, proof in fleet.beyond_reach.items():
            view.state.give_up(v, "beyond reach: no full battery gets there and home from its nearest station", proof)
        if fleet.seeded:
            log.info("AP %d: robots sent first to a station group no robot would be in: %s", self.pid,
                     {r: [t - len(view.poi.victims) for t in st] for r, st in sorted(fleet.seeded.items())})
        for v, proof in fleet.beyond_tether.items():
            view.state.give_up(v, "beyond the tether: every robot refused it, and no chain of station hops a robot "
                                  "may walk reaches a station it fits from", proof)
        took = self.clock() - t0
        self.publish(fleet, algorithm, reason, robot_ids, allocation, took, len(remaining), now)
        if learn_from is not None and self.background is None:  # after the plan is out: the thread takes CPU
            self.background = BackgroundTraining(self.allocator, learn_from, self.cfg.seed, self.clock)
            log.info("AP %d: %s training in the background on %d victims", self.pid, self.allocator.name,
                     len(remaining))

    def give_up_out_of_service(self, now: float) -> bool:
        """Every robot that has reported is out of service (dry, or stranded: it never moves again) or lost (gone for
        `robot_lost_s`, its victims taken back): the victims left are given up with a proof that no robot can stand on
        a station any more (`out_of_service_proofs`). True when that happened. A robot alive in any other state, or
        gone for less than `robot_lost_s`, keeps them open."""
        view = self.view
        if view.plan is None or view.poi is None or view.knowledge is None or not view.status:
            return False
        if any(st.state.name not in OUT_OF_SERVICE and not view.members.robot_lost(r, now)
               for r, st in view.status.items()):
            return False
        remaining = [v for v in view.state.remaining() if v not in view.state.given_up]
        if not remaining:
            return False
        targets = np.concatenate([view.poi.victims, view.poi.stations]).astype(np.int64)
        proofs = out_of_service_proofs(remaining, view.knowledge.grid, targets, len(view.poi.victims),
                                       corner_cutting=self.cfg.world.corner_cutting)
        for v, proof in proofs.items():
            view.state.give_up(v, "no robot in service: every robot is out of energy or stranded", proof)
        log.warning("AP %d: every robot is out of service: victims %s given up", self.pid, remaining)
        return True

    def give_up_exhausted(self, now: float) -> bool:
        """The stuck state: every robot of the mission in service is done (or idle), none is on a move, and no plan
        asks one or gives a robot work, while victims are left that every robot in service refused where it stands
        (or has no chain of station hops to) and no proof covers. Nothing would ever change a robot's answer, so,
        rather than wait for the mission's timeout, they are given up with an `exhausted` proof (`plan_routes`): the
        fleet, on what it knows, has no way left. That is no claim that no robot can reach them: the report judges
        such a give-up by the joint optimum. True when a victim was given up so. Looks again only when what a plan
        depends on changed."""
        view = self.view
        if view.plan is None or view.poi is None or view.knowledge is None or not view.state.remaining():
            return False
        robot_ids = view.planning_robots()
        settled = view.fleet_settled(robot_ids, now)
        key = (view.replan_key(), tuple(robot_ids), settled)
        if not settled or key == self.exhaust_key:
            return False
        self.exhaust_key = key
        remaining = view.state.remaining()
        orders = view.remaining_orders(robot_ids)
        in_orders = {v for order in orders.values() for v in order}
        fleet = view.route_planner(robot_ids, exhaust=True)(orders, [v for v in remaining if v not in in_orders])
        for v, proof in fleet.exhausted.items():
            view.state.give_up(v, "exhausted: every robot in service refused it where it stands (or has no chain of "
                                  "station hops to it) and is done, and no relocation the AP may ask reaches it",
                               proof)
        if fleet.exhausted:
            log.warning("AP %d: no robot left to ask: victims %s given up (exhausted)", self.pid,
                        sorted(fleet.exhausted))
        return bool(fleet.exhausted)

    def publish(self, fleet: FleetPlan, algorithm: str, reason: str, robot_ids: list[int],
                allocation: Allocation | None, took: float, n_remaining: int, now: float) -> None:
        """A plan version of `fleet` over these robots, grouped over the APs alive, recorded and sent."""
        view = self.view
        assert view.poi is not None
        n_v = len(view.poi.victims)
        positions = np.array([[view.status[r].x, view.status[r].y] for r in robot_ids], dtype=np.float64)
        groups = group_robots(positions, len(view.members.alive_aps))
        ap_ids = sorted(view.members.alive_aps)
        version = self.next_version()
        if version is None:
            log.error("AP %d: allocation versions exhausted: no new plan", self.pid)
            return
        group_of = {r: ap_ids[g] for r, g in zip(robot_ids, groups, strict=True)}
        view.planned_for.update(robot_ids)
        view.record_moves(fleet)
        if fleet.moves:
            log.info("AP %d: relocations: %s", self.pid, "; ".join(
                f"robot {m.robot_id} from station {m.start} via {[h.to for h in m.hops]} "
                f"({'known' if m.safe else f'{m.unknown_hops} unknown'} hops, {m.length:.1f}) for victims "
                f"{list(m.victims)}" for m in fleet.moves))
        plan = self.plan_message(version, algorithm, fleet.sequences, group_of)
        record: dict[str, Any] = {
            "version": version, "algorithm": algorithm, "reason": reason,
            "made_at_s": round(self.clock() - self.started_at, 2), "seconds": round(took, 3),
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
            "moves": [{"robot": m.robot_id, "from": m.start, "stations": [h.to for h in m.hops],
                       "known": [h.known for h in m.hops], "length": round(m.length, 3), "victims": list(m.victims)}
                      for m in fleet.moves],
            "kept_for_moves": sorted(fleet.kept_for_moves),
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
        self.send(plan, now)

    def follow_moves(self, now: float) -> None:
        """A robot on a relocation charged at one of its stations, or is out of the mission: re-plan at once (the
        victims of the component it reached are its own now; an unknown hop that failed is not asked again)."""
        view = self.view
        if view.plan is None or not view.moves or not view.state.remaining():
            return
        able = set(view.planning_robots())
        if any(view.last_charge.get(r) in chain[1:] or r not in able for r, (chain, _) in view.moves.items()):
            self.make("a relocation reached a station or ended", now, quick=True)
            view.moves_in_progress(view.planning_robots())  # ends what made no plan (no robot able)

    def regroup_lost_aps(self, now: float) -> None:
        """Hand the robots of an AP gone past its grace time to the APs still alive: same sequences minus what is
        done."""
        view = self.view
        if view.plan is None:
            return
        owners = {int(view.plan.groups[r]) for r in view.plan_robots(view.plan)}
        lost = view.members.lost_aps(owners, now)
        if not lost:
            return
        log.warning("AP %d: APs %s lost: taking over their robots", self.pid, sorted(lost))
        assert view.poi is not None
        sequences: dict[int, list[int]] = {}
        for rid in view.plan_robots(view.plan):
            sequences[rid] = [t for t in view.ahead(rid) if t >= len(view.poi.victims) or t not in view.state.rescued]
        robot_ids = sorted(sequences)
        positions = np.array([[view.status[r].x, view.status[r].y] if r in view.status else [0, 0]
                              for r in robot_ids], dtype=np.float64)
        groups = group_robots(positions, len(view.members.alive_aps))
        ap_ids = sorted(view.members.alive_aps)
        version = self.next_version()
        if version is None:
            log.error("AP %d: allocation versions exhausted: cannot regroup", self.pid)
            return
        plan = self.plan_message(version, view.plan.algorithm, sequences,
                                 {r: ap_ids[g] for r, g in zip(robot_ids, groups, strict=True)})
        log.warning("AP %d: regrouped %d robots over APs %s", self.pid, len(robot_ids), ap_ids)
        self.send(plan, now)
        self.plans.append({"version": plan.allocation_version, "algorithm": "regroup", "seconds": 0.0,
                           "total_travel": None, "robots": robot_ids, "groups": {str(r): int(plan.groups[r])
                                                                                 for r in robot_ids}})

    def prune_rescued_elsewhere(self, now: float) -> None:
        """A victim still ahead in one robot's sequence that another robot has rescued (a robot that came back
        after it was given up for lost, or a rescue made before a re-plan reached it): a plan version without it,
        so that the robot does not walk there for nothing (and the victim is not rescued twice)."""
        view = self.view
        assert view.plan is not None
        ahead = {rid: view.ahead(rid) for rid in view.plan_robots(view.plan)}
        pruned = {rid: gone for rid, seq in ahead.items()
                  if (gone := [t for t in seq if view.state.rescued.get(t, rid) != rid])}
        if not pruned:
            return
        sequences = {rid: [t for t in seq if t not in pruned.get(rid, ())] for rid, seq in ahead.items()}
        version = self.next_version()
        if version is None:
            return
        groups = {r: int(g) for r, g in enumerate(view.plan.groups)}
        plan = self.plan_message(version, "prune", sequences, groups)
        log.info("AP %d: allocation v%d drops victims rescued by another robot: %s", self.pid, version,
                 {r: v for r, v in sorted(pruned.items())})
        self.send(plan, now)
        self.plans.append({"version": version, "algorithm": "prune", "seconds": 0.0, "total_travel": None,
                           "reason": "rescued by another robot", "pruned": {str(r): v for r, v in pruned.items()},
                           "robots": sorted(sequences)})

    def overtake(self, forged_version: int, now: float, is_lead: bool) -> None:
        """Someone published a plan in this AP's name: as lead, publish the plan in force again under a version
        above it (if plausible), so that robots and APs that took the forgery come back."""
        plan = self.view.plan
        known = plan.allocation_version if plan is not None else 0
        if not is_lead or plan is None or plan.ap_id != self.pid or forged_version <= known:
            return
        if forged_version > min(known + MAX_VERSION_STEP, MAX_VERSION - 1):
            return  # an implausible version: no robot or AP takes it
        again = wire.PlanMessage(self.pid, forged_version + 1, plan.algorithm, plan.groups, plan.targets, plan.offsets)
        log.warning("AP %d: a plan v%d in this AP's name: the plan in force again as v%d", self.pid, forged_version,
                    again.allocation_version)
        self.plans.append({"version": again.allocation_version, "algorithm": "overtake", "seconds": 0.0,
                           "total_travel": None, "reason": f"a forged plan v{forged_version} in this AP's name"})
        self.send(again, now)

    def keep_others_plan(self, msg: wire.PlanMessage) -> None:
        """Another AP's plan, just adopted: what this AP needs if it takes over, and the plan for the report."""
        view = self.view
        if self.anytime and self.first_problem is None and view.poi is not None:
            # What the lead pre-trains on, as this AP sees it: if it takes over, Algorithm 1 goes on here.
            self.first_problem = view.current_problem(
                [r for r in view.plan_robots(msg) if r in view.status], view.state.remaining(), self.cost_model)
        if not any(p["version"] == msg.allocation_version for p in self.plans):
            # Kept here too, so the report has it whichever AP leads at the end.
            self.adopted.append({"version": msg.allocation_version, "algorithm": msg.algorithm,
                                 "by_ap": msg.ap_id, "adopted": True,
                                 "sequences": {str(r): [int(t) for t in msg.sequence(r)]
                                               for r in range(len(msg.groups)) if len(msg.sequence(r))}})
            self.to_estimate.append((self.adopted[-1], msg))  # after its tasks are out: see `estimate_next`

    def estimate_next(self) -> None:
        """One adopted plan a tick costed here, once its tasks are out (the estimate costs a routing step): its
        maker's own estimate dies with it if it is killed, and the report then still has the walked travel
        against a plan."""
        if not self.to_estimate:
            return
        record, plan = self.to_estimate.pop(0)
        view = self.view
        try:
            if view.poi is None or view.knowledge is None:
                return
            n_v = len(view.poi.victims)
            robot_ids = [r for r in view.plan_robots(plan) if r in view.status]
            if not robot_ids:
                return
            fleet = view.route_planner(robot_ids)({r: [int(t) for t in plan.sequence(r) if int(t) < n_v]
                                                  for r in robot_ids}, [])
            record.update({"total_travel": round(fleet.total_travel, 3), "makespan": round(fleet.makespan, 3),
                           "estimated_by_ap": self.pid})
        except Exception:  # for the report alone: a bug here must not stop the AP's work
            log.exception("AP %d: could not cost the adopted plan v%d", self.pid, plan.allocation_version)

    def fold_in_joiners(self, now: float) -> None:
        """Robots that reported after every plan so far was made get work: once they have settled, one re-plan of
        the open victims over every robot (`rebalance`)."""
        view = self.view
        joiners = [r for r in view.planning_robots() if r not in view.planned_for]
        if not joiners:
            return
        heard = [view.heard_at.get(r, now) for r in joiners]
        if now - max(heard) < JOINER_SETTLE_S and now - min(heard) < JOINER_MAX_WAIT_S:
            return
        self.rebalance(joiners, now)

    def rebalance(self, joiners: list[int], now: float) -> None:
        """The fast allocator's plan of the open victims over every robot able now, each robot's leg in progress
        kept; taken when it ends the mission sooner (estimated makespan) without leaving more victims unplaced."""
        view = self.view
        assert view.plan is not None and view.poi is not None
        robot_ids = view.planning_robots()
        view.planned_for.update(robot_ids)
        remaining = view.state.remaining()
        if not remaining:
            return
        t0 = self.clock()
        committed = {r: order[0] for r, order in view.remaining_orders(robot_ids).items() if order}
        problem = commit_problem(view.current_problem(robot_ids, remaining, self.cost_model),
                                 {r: (view.status[r].x, view.status[r].y) for r in robot_ids},
                                 {r: float(view.status[r].battery) for r in robot_ids}, remaining, committed)
        allocation = self.fast_allocator.allocate(problem, seed=self.cfg.seed)
        # The robots walked on while it planned: take in what they reported meanwhile, then weigh both plans from
        # where they are now (victims rescued meanwhile dropped, each leg in progress first).
        self.take_in()
        robot_ids = [r for r in view.planning_robots() if r in robot_ids]
        remaining = view.state.remaining()
        if not remaining:
            log.info("AP %d: robots %s joined after v%d; no victim was left when their re-plan was ready (%.1f s)",
                     self.pid, joiners, view.plan.allocation_version, self.clock() - t0)
            return
        in_force = view.remaining_orders(robot_ids)
        committed = {r: order[0] for r, order in in_force.items() if order}
        orders = learned_orders(allocation, list(problem.robot_ids or []), len(view.poi.victims),
                                set(remaining), committed)
        orders = {r: orders.get(r, [committed[r]] if r in committed else []) for r in robot_ids}
        current, candidate = view.fleets(robot_ids, remaining, in_force, orders)
        take, why = switch_decision(current.makespan, len(current.unplaced), candidate.makespan,
                                    len(candidate.unplaced), self.cfg.allocation.switch_margin)
        log.info("AP %d: robots %s joined after v%d; a re-plan over %d robots %s: makespan %s", self.pid, joiners,
                 view.plan.allocation_version, len(robot_ids), "taken" if take else "not taken", why)
        if take:
            self.publish(candidate, allocation.algorithm, f"robots {joiners} joined: makespan {why}"[:200],
                         robot_ids, allocation, self.clock() - t0, len(remaining), now)

    def train_after_takeover(self) -> None:
        """This AP took over from a lead that died with its background training: train here, from the first
        problem as this AP saw it, so that the learned plan and joint training still come (Algorithm 1)."""
        if self.anytime and self.background is None and self.first_problem is not None:
            self.background = BackgroundTraining(self.allocator, self.first_problem, self.cfg.seed,
                                                 self.clock)
            log.info("AP %d: took over as lead: %s training in the background on the first problem (%d victims)",
                     self.pid, self.allocator.name, int((~self.first_problem.visited).sum()))

    def consider_learned(self, now: float) -> None:
        """The background training is done: re-plan with the trained net from the robots' current states and take
        its plan if it beats the plan in force there (each robot's leg in progress kept)."""
        job, self.background_done = self.background, True
        view = self.view
        assert job is not None and view.plan is not None and view.poi is not None and view.knowledge is not None
        made_at = round(self.clock() - self.started_at, 2)
        record: dict[str, Any] = {"algorithm": self.allocator.name, "made_at_s": made_at,
                                  "training": training_summary(job), "in_force": view.plan.allocation_version}
        if job.error is not None or job.result is None:
            log.error("AP %d: background %s training failed: %s", self.pid, self.allocator.name, job.error)
            self.candidates.append({**record, "taken": False, "why": f"training failed: {job.error}"})
            return
        if job.result.info.get("training") is not None:
            record["training"]["record"] = job.result.info["training"]
        if job.problem is self.first_problem:  # joint training compares against the pre-trained allocator's plan
            self.first_allocation = job.result
        robot_ids = view.planning_robots()
        trained_ids = list(job.problem.robot_ids or [])
        remaining = view.state.remaining()
        if robot_ids != trained_ids or not remaining:
            why = "no victim left" if not remaining else f"the robots changed ({trained_ids} -> {robot_ids})"
            self.candidates.append({**record, "taken": False, "why": why})
            return
        t0 = self.clock()
        in_force = view.remaining_orders(robot_ids)
        committed = {r: order[0] for r, order in in_force.items() if order}
        problem = commit_problem(job.problem, {r: (view.status[r].x, view.status[r].y) for r in robot_ids},
                                 {r: float(view.status[r].battery) for r in robot_ids}, remaining, committed)
        allocation = self.allocator.replan(problem)  # type: ignore[attr-defined]
        open_ = set(remaining)
        orders = learned_orders(allocation, robot_ids, len(view.poi.victims), open_, committed)
        current, learned = view.fleets(robot_ids, remaining, in_force, orders)
        take, why = switch_decision(current.total_travel, len(current.unplaced), learned.total_travel,
                                    len(learned.unplaced), self.cfg.allocation.switch_margin)
        record.update({"estimate": round(learned.total_travel, 3), "in_force_estimate": round(current.total_travel, 3),
                       "victims": len(remaining), "taken": take, "why": why})
        self.candidates.append(record)
        log.info("AP %d: learned %s plan %s: %s", self.pid, self.allocator.name, "taken" if take else "not taken", why)
        if take:
            self.publish(learned, self.allocator.name, f"learned plan replaces v{view.plan.allocation_version}: "
                         f"{why}", robot_ids, allocation, self.clock() - t0, len(remaining), now)
