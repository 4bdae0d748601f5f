"""What one AP knows of the mission: the PoIs, every robot's last accepted status, the plan in force, the
knowledge map; and the questions every part of the AP asks of it (whose targets are ahead, who can be planned).

Pure (no I/O, no clock): the lead (edge/lead.py) writes it, its parts read it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common import wire
from common.config import MissionConfig
from common.world import FULL_ENERGY, distance_fields
from edge.allocation import AllocationProblem, CostModel
from edge.joint import KnowledgeMap
from edge.membership import Membership
from edge.mission import OUT_OF_SERVICE, MissionState
from edge.planning import FleetPlan, RobotPlanState, knowledge_distances, plan_routes

RoutePlanner = Callable[[dict[int, list[int]], list[int]], FleetPlan]


@dataclass
class APView:
    """The facts; `members` says who is alive."""

    cfg: MissionConfig
    pid: int
    members: Membership
    poi: wire.PoiMessage | None = None
    status: dict[int, wire.StatusMessage] = field(default_factory=dict)
    state: MissionState = field(default_factory=MissionState)
    plan: wire.PlanMessage | None = None
    knowledge: KnowledgeMap | None = None
    last_charge: dict[int, int] = field(default_factory=dict)  # robot -> target id of the station it last charged at
    # robot -> target ids of every station it has charged at: a tether proof enters from the stations of robots
    # not out of service (a stranded robot's stations are no way in for anyone else).
    stations_charged: dict[int, set[int]] = field(default_factory=dict)
    planned_for: set[int] = field(default_factory=set)  # robots some plan (made, adopted, or weighed) was made with
    heard_at: dict[int, float] = field(default_factory=dict)  # robot -> when its first status was accepted
    assigned_ever: dict[int, set[int]] = field(default_factory=dict)  # robot -> every victim a known plan gave it
    taken_back: set[int] = field(default_factory=set)  # robots whose tasks were taken back (lost, dry, watchdog)
    #: relocations asked (edge/relocation.py): robot -> (target ids of its start and of the move's stations, the last
    #: its new home; whether a hop is over unknown cells)
    moves: dict[int, tuple[list[int], bool]] = field(default_factory=dict)
    banned_moves: set[tuple[int, int]] = field(default_factory=set)  # (robot, station index): tried, not got there
    banned_hops: set[tuple[int, int]] = field(default_factory=set)  # (station, station): a robot did not get across

    def adopt(self, plan: wire.PlanMessage) -> None:
        """`plan` is the plan in force now."""
        self.plan = plan
        n_v = len(self.poi.victims) if self.poi is not None else 65_535
        for r in range(len(plan.groups)):  # the victims each robot may claim (edge/claims.py: no plan, no rescue)
            self.assigned_ever.setdefault(r, set()).update(int(t) for t in plan.sequence(r) if int(t) < n_v)
        self.planned_for.update(self.plan_robots(plan))

    @staticmethod
    def plan_robots(plan: wire.PlanMessage) -> list[int]:
        """Robots with targets in the plan."""
        return [r for r in range(len(plan.groups)) if len(plan.sequence(r))]

    def dispatch_robots(self, plan: wire.PlanMessage) -> list[int]:
        """Robots to send this plan's tasks to: those with targets in it, and those that hold an older plan's
        targets and have none in this one (an empty task list stops them: left alone, a robot whose victims
        went to others would walk on to them, and rescue them twice)."""
        with_targets = set(self.plan_robots(plan))
        emptied = {r for r, st in self.status.items()
                   if r not in with_targets and 0 < st.allocation_version < plan.allocation_version}
        return sorted(with_targets | emptied)

    def on_map(self, x: int, y: int) -> bool:
        """Whether (x, y) is a cell of the mission's map (unknown before the PoIs: then every cell is)."""
        k = self.knowledge
        return k is None or (0 <= int(x) < k.width and 0 <= int(y) < k.height)

    def group_of(self, rid: int) -> list[int]:
        """The other robots of `rid`'s group in the current plan (the peers for peer-mean recovery)."""
        if self.plan is None:
            return [r for r in range(self.cfg.robots) if r != rid]
        g = int(self.plan.groups[rid])
        return [r for r in range(len(self.plan.groups)) if r != rid and int(self.plan.groups[r]) == g]

    def ahead(self, rid: int) -> list[int]:
        """Robot `rid`'s targets in the plan in force that its status does not show done yet (all of them while
        its status is of another version)."""
        assert self.plan is not None
        st = self.status.get(rid)
        done = st.task_index if st is not None and st.allocation_version == self.plan.allocation_version else 0
        return [int(t) for t in self.plan.sequence(rid)[done:]]

    def remaining_orders(self, robot_ids: list[int]) -> dict[int, list[int]]:
        """Per robot, the victims it still has to do in the plan in force, in order."""
        open_ = set(self.state.remaining())
        return {r: [t for t in self.ahead(r) if t in open_] for r in robot_ids}

    def planning_robots(self) -> list[int]:
        """Robots a plan may use: alive now (liveliness token present), reporting, not dry, not taken back."""
        return [r for r in sorted(self.status) if r in self.members.alive_robots and r not in self.taken_back
                and self.status[r].state.name not in OUT_OF_SERVICE]

    def out_of_service(self, rid: int) -> bool:
        """The robot's last status says it will never move again (dry, or stranded)."""
        st = self.status.get(rid)
        return st is not None and st.state.name in OUT_OF_SERVICE

    def all_robots_done(self, now: float) -> bool:
        """Every robot of the plan in force that is still in service holds it and is done with it."""
        assert self.plan is not None
        for rid in self.plan_robots(self.plan):
            st = self.status.get(rid)
            if self.members.robot_lost(rid, now) or (st is not None and st.state.name in OUT_OF_SERVICE):
                continue  # its victims go to the others at the next allocation
            if st is None:
                return False
            if st.allocation_version < self.plan.allocation_version or st.state.name != "done":
                return False
        return True

    def replan_key(self) -> tuple:
        """What a re-plan depends on: the victims left, and where every robot is and what it refused."""
        return (tuple(self.state.remaining()), tuple(sorted((r, s.x, s.y) for r, s in self.status.items())),
                self.state.refusal_count, tuple(sorted(self.members.alive_robots)))

    def robot_states(self, robot_ids: list[int]) -> list[RobotPlanState]:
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

    def record_charge(self, rid: int, target: int) -> list[int]:
        """Robot `rid` charged at station target `target`. At a station it never charged at before (a relocation's,
        or any first charge there), the victims it refused from elsewhere are asked of it again
        (`MissionState.reoffer`: once per robot, victim and station). Returns those of them no robot has ahead in the
        plan in force (to re-plan now; one another robot is doing stays with it)."""
        self.last_charge[rid] = target
        charged = self.stations_charged.setdefault(rid, set())
        new = target not in charged
        charged.add(target)
        again = self.state.reoffer(rid, target) if new else []
        if not again or self.plan is None:
            return again
        ahead = {t for r in self.plan_robots(self.plan) for t in self.ahead(r)}
        return [v for v in again if v not in ahead]

    def record_moves(self, fleet: FleetPlan) -> None:
        """The relocations of a plan just published: followed until the robot charges at the move's last station."""
        assert self.poi is not None
        n_v = len(self.poi.victims)
        for m in fleet.moves:
            self.moves[m.robot_id] = ([n_v + m.start] + [n_v + h.to for h in m.hops], not m.safe)

    def moves_in_progress(self, robot_ids: list[int]) -> dict[int, list[int]]:
        """Robot -> the targets ahead of its move in progress (its stations and the open victims it was moved for). A
        move ends when the robot charges at one of its stations (the next plan decides again from there: the victims
        of that station's component first), or when its last station is no longer ahead of it in the plan in force
        without it having charged there (it refused it) or it is out of service (it stranded): then that robot is not
        asked that move again (`banned_moves`), and no robot the hop it was on (`banned_hops`)."""
        if self.plan is None or self.poi is None:
            return {}
        n_v = len(self.poi.victims)
        open_ = set(self.state.remaining())
        out: dict[int, list[int]] = {}
        for rid, (chain, _) in list(self.moves.items()):
            final, charged = chain[-1], self.last_charge.get(rid)
            if charged in chain[1:]:
                del self.moves[rid]
                continue
            if rid not in robot_ids:
                if rid not in self.planning_robots():  # out of the mission: the move ends
                    del self.moves[rid]
                    if self.out_of_service(rid):  # stranded on it: no robot is asked that hop again
                        self._ban_hop(chain, charged)
                continue
            ahead = self.ahead(rid)
            if final not in ahead:
                self.banned_moves.add((rid, final - n_v))
                self._ban_hop(chain, charged)
                del self.moves[rid]
                continue
            out[rid] = [t for t in ahead if t >= n_v or t in open_]
        return out

    def unknown_move_in_flight(self) -> bool:
        """A move with a hop over unknown cells is under way (the AP asks one at a time)."""
        return any(unknown for _, unknown in self.moves.values())

    def _ban_hop(self, chain: list[int], charged: int | None) -> None:
        """The hop of a move the robot did not get across: from the last station of the chain it charged at."""
        assert self.poi is not None
        n_v = len(self.poi.victims)
        i = chain.index(charged) if charged in chain else 0
        if i + 1 < len(chain):
            self.banned_hops.add((chain[i] - n_v, chain[i + 1] - n_v))

    def station_known(self) -> np.ndarray:
        """Station-to-station ways over cells robots reported seen free (inf where none is known)."""
        assert self.poi is not None and self.knowledge is not None
        stations = [(int(x), int(y)) for x, y in np.asarray(self.poi.stations, dtype=np.int64).reshape(-1, 2)]
        fields = distance_fields(self.knowledge.known_blocked(), stations,
                                 corner_cutting=self.cfg.world.corner_cutting)
        return np.array([[float(f[y, x]) for x, y in stations] for f in fields], dtype=np.float64).reshape(
            len(stations), len(stations))

    def current_problem(self, robot_ids: list[int], remaining: list[int],
                        cost_model: CostModel | None = None) -> AllocationProblem:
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
            b_re=0.0 if cost_model is not None else self.cfg.allocation.b_re,
            **({"cost": cost_model} if cost_model is not None else {}),
        )

    def fleet_settled(self, robot_ids: list[int], now: float) -> bool:
        """Nothing left could change a robot's answer: these robots (the planning ones) are all done with the plan in
        force (or idle), none is on a relocation, and every other robot of the mission is out of service or lost
        (gone for `robot_lost_s`). A robot killed a moment ago, perhaps restarting, keeps the fleet unsettled."""
        if self.plan is None or not robot_ids or not self.all_robots_done(now):
            return False
        if any(self.status[r].state.name not in ("done", "idle") for r in robot_ids):
            return False
        self.moves_in_progress(robot_ids)  # ends the moves that are over
        if self.moves:
            return False
        return all(r in robot_ids or self.out_of_service(r) or self.members.robot_lost(r, now)
                   for r in range(self.cfg.robots))

    def route_planner(self, robot_ids: list[int], exhaust: bool = False) -> RoutePlanner:
        """`plan_routes` from these robots' current states on the knowledge map (distances computed once), as a
        function of the victim orders and the victims still to insert. `exhaust`: the fleet has settled
        (`fleet_settled`), so a victim nobody may be offered is given up as `exhausted` (`plan_routes`)."""
        assert self.poi is not None and self.knowledge is not None
        states = self.robot_states(robot_ids)
        targets = np.concatenate([self.poi.victims, self.poi.stations]).astype(np.int64)
        dist = knowledge_distances(self.knowledge.grid, targets, states, corner_cutting=self.cfg.world.corner_cutting)
        positions = {r: (int(self.status[r].x), int(self.status[r].y)) for r in robot_ids}
        forbidden, refused = self.state.forbidden(positions), self.state.refusers(positions)
        n_v = len(self.poi.victims)
        reached = {s for r, charged in self.stations_charged.items() if not self.out_of_service(r) for s in charged}
        tried = self.state.tried()
        moving = self.moves_in_progress(robot_ids)
        banned, banned_hops, in_flight = set(self.banned_moves), set(self.banned_hops), self.unknown_move_in_flight()
        # With every robot done, a victim kept for a later move would wait for ever (the mission stalls): no wait.
        wait = not all(self.status[r].state.name in ("done", "idle") for r in robot_ids)
        known: list[np.ndarray] = []

        def station_known() -> np.ndarray:  # computed once, and only when a victim has no proven route
            if not known:
                known.append(self.station_known())
            return known[0]

        return lambda orders, extra: plan_routes(orders, extra, states, dist, n_v, forbidden,
                                                 reached_stations=reached, refused=refused, tried=tried,
                                                 station_known=station_known, moving=moving, banned_moves=banned,
                                                 banned_hops=banned_hops, unknown_in_flight=in_flight,
                                                 wait_for_moves=wait and not exhaust, exhaust=exhaust)

    def fleets(self, robot_ids: list[int], remaining: list[int], *plans: dict[int, list[int]]) -> list[FleetPlan]:
        """Each plan's victim orders as routes from these robots' current states, the open victims it leaves out
        inserted where they cost least: plans weighed against each other on the same footing."""
        route = self.route_planner(robot_ids)
        fleets = []
        for orders in plans:
            placed = {v for order in orders.values() for v in order}
            fleets.append(route(orders, [v for v in remaining if v not in placed]))
        return fleets
