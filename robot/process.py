"""The robot process: announces itself, receives its task sequence, walks it with its pathfinder
over the world it simulates (sensing only the 8 cells around it), and reports status, events and
the obstacles it sensed."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from common import wire
from common.config import MissionConfig
from common.errors import ConfigError
from common.role import RoleProcess
from common.run_folder import robot_state_path, save_original
from common.signing import MissionSigning
from common.state import LegRecord, RobotState
from common.transport import Bus, Inbound, Presence
from common.trust import MAX_VERSION, MAX_VERSION_STEP, id_in_key
from common.world import build_world
from policy.pathfinding import AStarReplanPathfinder, Pathfinder
from robot.body import RobotBody
from robot.executor import RobotEvent, TaskExecutor
from robot.model_upload import ModelUploader

log = logging.getLogger("bjot.robot")

#: Plans kept (by version) to check the tasks that name them; tasks kept while their plan is on its way.
PLANS_KEPT = 8

EVENT_KINDS = ("arrived", "rescued", "charged", "stuck", "unreachable", "sequence_done", "model_sent")


def make_robot_pathfinder(name: str, width: int, height: int, seed: int, *, corner_cutting: bool = False
                          ) -> Pathfinder:
    """The pathfinder a robot drives: 'astar-replan' or a CCQ variant, under the world's move rule."""
    if name == "astar-replan":
        return AStarReplanPathfinder(width, height, corner_cutting=corner_cutting)
    from policy.ccq_pathfinder import make_pathfinder  # torch is only loaded for CCQ robots

    return make_pathfinder(name, width, height, seed, corner_cutting=corner_cutting)


class RobotProcess(RoleProcess):
    role = "robot"

    @classmethod
    def check_id(cls, cfg: MissionConfig, pid: int) -> None:
        if not 0 <= pid < cfg.robots:
            raise ConfigError(f"robot id {pid} outside 0..{cfg.robots - 1}")

    def __init__(self, cfg: MissionConfig, pid: int, bus: Bus, clock: Callable[[], float] | None = None) -> None:
        super().__init__(cfg, pid, bus, clock=clock)
        world = build_world(cfg)
        self.body = RobotBody(world, pid)
        self.pathfinder = make_robot_pathfinder(cfg.robot.pathfinder, world.width, world.height, cfg.seed + pid,
                                                corner_cutting=cfg.world.corner_cutting)
        self.executor: TaskExecutor | None = None
        # the role clock (time.monotonic: one per host) of the first task sequence taken and the first move made:
        # with the AP's first dispatch, the dispatch-to-first-move time of benchmarks/scale.py
        self.first_tasks_mono: float | None = None
        self.first_move_mono: float | None = None
        self.pending_tasks: wire.TasksMessage | None = None
        self.status_seq = 0
        self.rescue_mono: list[float] = []
        self.event_seq = 0
        self.knowledge_seq = 0
        self._claim_sent: tuple[int, int] | None = None  # the expedition its last knowledge message carried
        self._next_status = 0.0
        self._next_poi_query = 0.0
        self.assigned_from: int = -1
        self.plans: dict[int, wire.PlanMessage] = {}  # version -> the lead AP's plan of that version
        self.waiting_tasks: dict[int, wire.TasksMessage] = {}  # version -> tasks whose plan has not come yet
        self.alive_aps: set[int] = set()
        self.ap_gone_since: dict[int, float] = {}
        # The simulated hardware outlives the software: a restarted robot process resumes where its body is.
        self.state_path = robot_state_path(cfg.output_dir, pid) if cfg.output_dir else None
        self._restored = self._load_body_state()
        # Only a learning pathfinder has a model to send back to the APs (the joint training loop).
        learns = callable(getattr(self.pathfinder, "model_weights", None))
        self.uploader = ModelUploader(self.bus, pid, cfg.model) if cfg.model.upload and learns else None
        self.model_version = 0
        self.uploads: list[dict[str, Any]] = []

    def use_signing(self, signing: MissionSigning | None) -> None:
        """As a role, and the uploader signs this robot's manifests with its own key."""
        if signing is not None and (signing.private is None or not 0 <= self.pid < len(signing.robot_public)):
            raise ConfigError(f"robot {self.pid}: its config holds no signing key of its own (a secured mission's "
                              "APs and launcher take only its signed statuses and events)")
        super().use_signing(signing)
        if signing is not None and self.uploader is not None:
            self.uploader.sign_manifests(signing)

    def _poi_signed(self, reply: Inbound) -> bool:
        """A secured mission: only the scanner's signed PoI set for its key (refused and counted otherwise)."""
        refused = None if self.signing is None else self.signing.poi_refusal(reply.message, reply.key)
        if refused is not None:
            self.refusals.refuse("poi", refused, f"on {reply.key}")
        return refused is None

    def _signed(self, key: str, msg: wire.StatusMessage | wire.EventMessage) -> wire.StatusMessage | wire.EventMessage:
        """A secured mission: `msg` signed with this robot's key for `key` (common/signing.py); plain: as it is."""
        return msg if self.signing is None else self.signing.sign_report(msg, key)

    def setup(self) -> None:
        self.bus.subscribe(self.keys.tasks(self.pid))
        # Tasks count only from the AP that the lead AP's plan names for this robot.
        self.bus.subscribe(self.keys.plan())
        self.bus.watch_presence("ap")
        # The fleet's map: every robot's sensed cells (obstacles and free), so a way another robot walked is a
        # known way home here too.
        self.bus.subscribe(self.keys.knowledge())
        if self.uploader is not None:
            self.uploader.serve_repairs()
        # While the PoIs and the first plan are on their way, and without delaying this robot's first status.
        threading.Thread(target=self.pathfinder.warm_up, name="warm-up", daemon=True).start()

    # ----------------------------------------------------------------- inbound

    def handle(self, item: Inbound | Presence) -> None:
        if isinstance(item, Presence):
            if item.role == "ap" and self.presence_in_range(item):
                if item.alive:
                    self.alive_aps.add(item.pid)
                    self.ap_gone_since.pop(item.pid, None)
                elif item.pid in self.alive_aps:
                    self.alive_aps.discard(item.pid)
                    self.ap_gone_since[item.pid] = self.clock()
            return
        msg = item.message
        if isinstance(msg, wire.KnowledgeMessage):
            if not 0 <= msg.robot_id < self.cfg.robots or id_in_key(item.key, "robot") != msg.robot_id:
                self.refusals.refuse("knowledge", "robot id outside the mission or differs from its key")
            elif (self.executor is not None and msg.robot_id != self.pid
                    and (msg.width, msg.height) == (self.body.width, self.body.height)):
                free = msg.free if msg.free is not None else np.zeros((0, 2), dtype=np.uint16)
                self.executor.merge_knowledge(msg.obstacles, free)
                # Its expedition: one committed expedition per station at a time (robot/expedition.py).
                claim = (int(msg.expedition[0]), int(msg.expedition[1])) if len(msg.expedition) else None
                self.executor.expedition_rules.fleet.note(msg.robot_id, claim, self.clock())
            return
        if isinstance(msg, wire.PlanMessage):
            self._on_plan(msg, item.key)
        elif isinstance(msg, wire.TasksMessage):
            self._on_tasks(msg, item.key)

    # ----------------------------------------------------------------- what to believe

    def lead_ap(self) -> int | None:
        """The lowest AP id alive, or gone for less than its grace time (as the APs reckon it); None if no AP's
        liveliness was seen yet."""
        now = self.clock()
        recent = {a for a, t in self.ap_gone_since.items() if now - t <= self.cfg.ap_lost_s}
        candidates = self.alive_aps | recent
        return min(candidates) if candidates else None

    def known_version(self) -> int:
        """The highest allocation version this robot holds: its tasks' or a plan's (0: none yet)."""
        held = self.executor.allocation_version if self.executor is not None else -1
        return max([held, 0, *self.plans])

    def _version_plausible(self, msg_type: str, version: int) -> bool:
        known = self.known_version()
        if version > min(known + MAX_VERSION_STEP, MAX_VERSION):
            self.refusals.refuse(msg_type, "version jump", f"v{version} after v{known}")
            return False
        return True

    def _on_plan(self, msg: wire.PlanMessage, key: str) -> None:
        v = msg.allocation_version
        if msg.ap_id >= self.cfg.aps or id_in_key(key, "ap") != msg.ap_id:
            self.refusals.refuse("plan", "ap id outside the mission or differs from its key", f"AP {msg.ap_id}")
            return
        if len(msg.groups) != self.cfg.robots or int(msg.groups[self.pid]) >= self.cfg.aps:
            self.refusals.refuse("plan", "groups do not fit the mission", f"{len(msg.groups)} robots")
            return
        if v in self.plans and self.plans[v].ap_id <= msg.ap_id:
            return  # a repeat (or the loser of a tie, which goes to the lower AP id as at the APs)
        lead = self.lead_ap()
        if lead is not None and msg.ap_id != lead:
            self.refusals.refuse("plan", "not from the lead AP", f"AP {msg.ap_id}, lead {lead}")
            return
        if not self._version_plausible("plan", v):
            return
        self.plans[v] = msg
        for old in sorted(self.plans)[:-PLANS_KEPT]:
            del self.plans[old]
        for old in [w for w in self.waiting_tasks if w < v]:  # their plan will not come now
            self.waiting_tasks.pop(old)
            self.refusals.refuse("tasks", "no plan of its version", f"v{old}")
        waiting = self.waiting_tasks.pop(v, None)
        if waiting is not None:
            self._on_tasks(waiting, self.keys.tasks(self.pid))

    def _on_tasks(self, msg: wire.TasksMessage, key: str) -> None:
        """Tasks count only for this robot, from the AP its group has in the plan of the same version, and only
        targets that plan gives it; tasks whose plan has not arrived yet wait for it."""
        v = msg.allocation_version
        if msg.robot_id != self.pid or id_in_key(key, "robot") != self.pid:
            self.refusals.refuse("tasks", "for another robot", f"robot {msg.robot_id} on {key}")
            return
        if msg.ap_id >= self.cfg.aps:
            self.refusals.refuse("tasks", "ap id outside the mission", f"AP {msg.ap_id}")
            return
        if self.executor is not None and v <= self.executor.allocation_version:
            return  # a repeat of tasks already taken (or older)
        if not self._version_plausible("tasks", v):
            return
        plan = self.plans.get(v)
        if plan is None:
            self.waiting_tasks[v] = msg
            for old in sorted(self.waiting_tasks)[:-PLANS_KEPT]:
                del self.waiting_tasks[old]
                self.refusals.refuse("tasks", "no plan of its version", f"v{old}")
            return
        if int(plan.groups[self.pid]) != msg.ap_id:
            self.refusals.refuse("tasks", "not from the robot's group AP",
                                 f"v{v} from AP {msg.ap_id}, plan says AP {int(plan.groups[self.pid])}")
            return
        if not set(msg.targets.tolist()) <= set(plan.sequence(self.pid).tolist()):
            self.refusals.refuse("tasks", "targets not in the plan", f"v{v} from AP {msg.ap_id}")
            return
        if self.executor is None:
            self.pending_tasks = msg
        else:
            self._assign(msg)

    def _assign(self, msg: wire.TasksMessage) -> None:
        assert self.executor is not None
        if self.executor.assign([int(t) for t in msg.targets], msg.allocation_version):
            self.assigned_from = msg.ap_id
            if self.first_tasks_mono is None:
                self.first_tasks_mono = self.clock()
            log.info("robot %d: allocation v%d from AP %d: %d targets", self.pid, msg.allocation_version,
                     msg.ap_id, len(msg.targets))
            self._publish_status()

    # ----------------------------------------------------------------- periodic work

    def tick(self) -> bool:
        now = self.clock()
        if self.executor is None:
            if now >= self._next_poi_query:
                self._next_poi_query = now + 1.0
                self._fetch_pois()
            if now >= self._next_status:
                self._publish_status()
            return False
        busy = self.executor.busy
        if busy:
            self.executor.expedition_rules.fleet.expire(now)
            events = self.executor.step()
            if self.first_move_mono is None and self.body.steps > 0:
                self.first_move_mono = self.clock()
            self.rescue_mono.extend(self.clock() for e in events if e.kind == "rescued")
            if events:
                self._save_body_state()  # before telling anyone: a crash must not forget a rescue it reported
            for event in events:
                self._publish_event(event)
                if event.kind == "sequence_done":
                    self._upload_model()
            if self.executor.expedition_rules.claim() != self._claim_sent:
                self._publish_knowledge()  # the other robots wait on a commitment and learn of a stranding: at once
            if self.cfg.robot.step_delay_s:
                time.sleep(self.cfg.robot.step_delay_s)
        if now >= self._next_status or not self.executor.busy and busy:
            self._publish_status()
            self._publish_knowledge()
        return self.executor.busy

    def _load_body_state(self) -> RobotState | None:
        if self.state_path is None or not self.state_path.exists():
            return None
        try:
            state = RobotState.load(self.state_path)
        except (OSError, ValueError) as e:
            log.warning("robot %d: ignoring unreadable state file %s: %s", self.pid, self.state_path, e)
            return None
        self.body.position, self.body.battery = state.position, state.battery
        self.body.steps, self.body.distance, self.body.energy_used = state.steps, state.distance, state.energy_used
        log.info("robot %d: resumed at %s with battery %.1f", self.pid, self.body.position, self.body.battery)
        return state

    def _save_body_state(self) -> None:
        if self.state_path is None:
            return
        ex, body = self.executor, self.body
        # before the PoIs arrive there is no executor yet: what an earlier incarnation saved still stands
        done = (list(ex.rescued), [LegRecord(**vars(leg)) for leg in ex.legs]) if ex else (
            (self._restored.rescued, self._restored.legs) if self._restored else ([], []))
        state = RobotState(position=body.position, battery=body.battery, steps=body.steps, distance=body.distance,
                           energy_used=body.energy_used, rescued=done[0], charges=ex.charges if ex else 0,
                           legs=done[1])
        state.save(self.state_path)

    def _fetch_pois(self) -> None:
        for reply in self.bus.query(self.keys.poi(), timeout=1.0):
            if isinstance(reply.message, wire.PoiMessage) and self._poi_signed(reply):
                poi = reply.message
                targets = np.concatenate([poi.victims, poi.stations]).astype(np.int64)
                self.executor = TaskExecutor(self.body, self.pathfinder, targets, len(poi.victims), self.cfg.robot,
                                             corner_cutting=self.cfg.world.corner_cutting)
                if self._restored:
                    self.executor.restore(self._restored)
                log.info("robot %d: got %d PoIs", self.pid, len(targets))
                if self.pending_tasks is not None:
                    self._assign(self.pending_tasks)
                    self.pending_tasks = None
                return

    def _publish_status(self) -> None:
        busy = self.executor is not None and self.executor.busy
        self._next_status = self.clock() + (self.cfg.robot.status_period_s if busy
                                                else self.cfg.robot.idle_status_period_s)
        self._save_body_state()
        ex = self.executor
        x, y = self.body.position
        msg = wire.StatusMessage(
            robot_id=self.pid, seq=self.status_seq, x=x, y=y, battery=self.body.battery,
            state=ex.state if ex else "idle", task_index=ex.task_index if ex else 0,
            allocation_version=ex.allocation_version if ex else -1, steps=self.body.steps,
            energy_used=self.body.energy_used,
            rescued=np.array(ex.rescued if ex else [], dtype=np.uint16),
        )
        self.status_seq += 1
        key = self.keys.status(self.pid)
        self.bus.publish(key, self._signed(key, msg))

    def _publish_event(self, event: RobotEvent) -> None:
        msg = wire.EventMessage(
            robot_id=self.pid, seq=self.event_seq, kind=event.kind, target_id=event.target_id,
            x=event.position[0], y=event.position[1], battery=event.battery, steps=event.steps,
            path_length=event.path_length, time_s=self.clock() - self.started,
            reason=event.code, need=event.need, home=event.home,
        )
        self.event_seq += 1
        if event.reason:
            log.info("robot %d: %s target %d: %s", self.pid, event.kind, event.target_id, event.reason)
        key = self.keys.event(self.pid)
        self.bus.publish(key, self._signed(key, msg))

    def _upload_model(self) -> None:
        """Send the CCQ evaluation network to the APs, chunked, over the emulated radio link."""
        if self.uploader is None:
            return
        weights = self.pathfinder.model_weights()  # type: ignore[attr-defined]
        # Time-based versions keep rising across a restart of this process.
        self.model_version = max(self.model_version + 1, int(time.time()))
        if self.cfg.output_dir:
            save_original(self.cfg.output_dir, self.pid, self.model_version, weights)  # simulation only: RMSE
        self._publish_status()
        self._publish_knowledge()  # the AP rolls the model out on what robots sensed: send that first
        summary = self.uploader.upload(weights, self.model_version)
        self.uploads.append(summary)  # on a paced link its "dropped" fills in as the pacer sends: counted at the end
        self._publish_event(RobotEvent("model_sent", -1, self.body.position, self.body.battery, self.body.steps))
        log.info("robot %d: model v%d sent: %d bytes in %d chunks", self.pid, self.model_version,
                 summary.get("wire_bytes", 0), summary.get("chunks", 0))

    def finish(self) -> None:
        if self.uploader is not None:
            self.uploader.wait_drained(timeout=5.0)
            self.uploader.close()
        super().finish()

    def _publish_knowledge(self) -> None:
        if self.executor is None:
            return
        cells = self.executor.take_new_obstacles()
        free = self.executor.take_new_free()
        # Its expedition goes with every knowledge message while it lasts (and once more, empty, when it ends): the
        # others forget a commitment they stop hearing.
        claim = self.executor.expedition_rules.claim()
        if not cells and not free and claim is None and self._claim_sent is None:
            return
        msg = wire.KnowledgeMessage(robot_id=self.pid, seq=self.knowledge_seq, width=self.body.width,
                                    height=self.body.height, obstacles=np.array(cells, dtype=np.uint16).reshape(-1, 2),
                                    free=np.array(free, dtype=np.uint16).reshape(-1, 2),
                                    expedition=np.array(claim if claim is not None else (), dtype=np.uint16))
        self.knowledge_seq += 1
        if not self.bus.publish(self.keys.knowledge(self.pid), msg):
            self.executor.new_obstacles[:0] = cells  # lost on the link: send again with the next batch
            self.executor.known.new_free[:0] = free
            self._claim_sent = (-1, -1)  # and the expedition with it (a value no claim has)
        else:
            self._claim_sent = claim

    # ----------------------------------------------------------------- report

    def counters(self) -> dict[str, Any]:
        for v in sorted(self.waiting_tasks):  # tasks whose plan never came: refused in the end
            self.refusals.refuse("tasks", "no plan of its version", f"v{v}")
        self.waiting_tasks.clear()
        ex = self.executor
        legs = [
            {"target": leg.target_id, "start": list(leg.start), "goal": list(leg.goal), "steps": leg.steps,
             "length": round(leg.length, 4), "reached": leg.reached, "detour": leg.detour}
            for leg in (ex.legs if ex else [])
        ]
        return {
            "pathfinder": self.pathfinder.name,
            "steps": self.body.steps,
            "distance": round(self.body.distance, 4),
            "energy_used": round(self.body.energy_used, 4),
            "battery": round(self.body.battery, 4),
            "rescued": list(ex.rescued) if ex else [],
            "rescue_mono": [round(t, 3) for t in self.rescue_mono],
            "charges": ex.charges if ex else 0,
            "out_of_energy": bool(ex.out_of_energy) if ex else False,
            "stranded": bool(ex.stranded) if ex else False,
            "first_station_changes": ex.first_station_changes if ex else 0,
            "last_ditches": ex.last_ditches if ex else 0,
            "expeditions": ex.expeditions if ex else 0,
            "expedition_turns": ex.expedition_turns if ex else 0,
            "expedition_waits": ex.expedition_rules.waits if ex else 0,
            "expedition_deferrals": ex.expedition_rules.deferrals if ex else 0,
            # steps it waited on other robots' commitments, and the robots whose claims it stopped believing
            "expedition_wait_steps": ex.expedition_rules.waited() if ex else 0,
            "expedition_claims_disbelieved": sorted(ex.expedition_rules.fleet.disbelieved) if ex else [],
            "expedition_claims_believed_s": round(sum(ex.expedition_rules.fleet.held.values()), 3) if ex else 0.0,
            "planned_stops_changed": ex.planned_stops_changed if ex else 0,
            "allocation_version": ex.allocation_version if ex else -1,
            "expanded_cells": self.pathfinder.expanded_cells(),
            "model_uploads": [{k: v for k, v in u.items() if k != "dropped"} | {"dropped": len(u.get("dropped", []))}
                              for u in self.uploads],
            # per message type, first copies and repair replies handed to the radio, and those it dropped at once
            # (robot.model_upload.ModelUploader._count_sent)
            "model_radio": dict(sorted(self.uploader.counters.items())) if self.uploader is not None else {},
            "ccq_updates": int(getattr(self.pathfinder, "updates", 0) or 0),
            "legs": legs,
            "first_tasks_mono": self.first_tasks_mono,
            "first_move_mono": self.first_move_mono,
        }
