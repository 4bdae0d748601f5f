"""What the launcher (`bjot up`, `bjot collect`) refuses of the well-formed messages it hears: a message whose ids
do not match the key it came on or fall outside the mission, and a metrics message whose counters are missing
fields, of the wrong type or absurd. Pure logic, no I/O: the launcher counts each refusal (report.json `refused`,
`launcher/0`) and never lets one reach its counters, the timeline or the report.

Why here and not in the decoder: the decoder (common/wire.py) accepts every message docs/wire.md allows, whatever
the mission; only the collector knows the mission's size, and a client on a plain router (or a role's own
credentials on a secured one) can send any value the wire allows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from common import wire
from common.config import MissionConfig
from common.keys import Keys
from common.meter import merge
from common.trust import id_in_key
from common.world import FULL_ENERGY, RESCUE_COST_MAX

__all__ = ["MAX_COUNT", "MAX_QUANTITY", "RescueClaims", "check_inbound", "check_metrics"]

#: The largest count (steps, messages, charges) a counter may hold: the wire's uint32 steps field.
MAX_COUNT = 2**32 - 1
#: The largest physical quantity (distance walked, energy, seconds) a counter may hold.
MAX_QUANTITY = 1e12

# the message types whose key names a robot (`robot/<rid>/...`) and the field that must match it
_ROBOT_KEYED = (wire.StatusMessage, wire.EventMessage, wire.KnowledgeMessage, wire.TasksMessage,
                wire.ModelManifest, wire.ModelChunk)


def _metrics_key(key: str) -> tuple[str, int] | None:
    parts = key.split("/")
    if len(parts) < 3 or parts[-3] != "metrics":
        return None
    try:
        return parts[-2], int(parts[-1])
    except ValueError:
        return None


def check_inbound(cfg: MissionConfig, key: str, msg: Any, roles: set[tuple[str, int]]) -> str | None:
    """Why the launcher refuses `msg` heard on `key` (a short fixed phrase, the counter's name), or None to take it.
    `roles`: every (role, id) whose metrics this mission may hold."""
    if isinstance(msg, _ROBOT_KEYED):
        rid = int(msg.robot_id)
        if not 0 <= rid < cfg.robots:
            return "robot id outside the mission"
        if id_in_key(key, "robot") != rid:
            return "robot id differs from its key"
    elif isinstance(msg, wire.PlanMessage):
        if not 0 <= int(msg.ap_id) < cfg.aps:
            return "ap id outside the mission"
        if id_in_key(key, "ap") != int(msg.ap_id):
            return "ap id differs from its key"
        if len(msg.groups) != cfg.robots:
            return "groups do not fit the mission"
    elif isinstance(msg, wire.ControlMessage) and (aid := Keys(cfg.mission).control_ap(key)) is not None:
        # an AP's own control key (common/keys.py): its mission_complete and phase speak for that AP alone
        if not 0 <= aid < cfg.aps:
            return "ap id outside the mission"
        if (msg.sender_role, int(msg.sender_id)) != ("ap", aid):
            return "sender differs from its key"
    elif isinstance(msg, wire.MetricsMessage):
        at = _metrics_key(key)
        if at is None or at != (msg.role, int(msg.role_id)):
            return "role or id differs from its key"
        if at not in roles:
            return "no such process in the mission"
        return check_metrics(cfg, msg.role, int(msg.role_id), msg.counters)
    return None


def _num(v: Any, hi: float = MAX_QUANTITY) -> bool:
    """A finite number in [0, hi] (bool is not a number here)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= hi


def _count(v: Any, hi: int = MAX_COUNT) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= hi


def _cell(v: Any, cfg: MissionConfig) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_count(c, 65535) for c in v)


def _optional(c: Mapping[str, Any], name: str, ok: Any) -> bool:
    return name not in c or c[name] is None or ok(c[name])


def _robot_counters(cfg: MissionConfig, c: Mapping[str, Any]) -> str | None:
    rescued = c.get("rescued", [])
    if not isinstance(rescued, list) or len(rescued) > cfg.victims or \
            not all(_count(v, cfg.victims - 1) for v in rescued) or len(set(rescued)) != len(rescued):
        return "rescued list does not fit the mission"
    for name in ("steps", "charges", "expedition_waits", "expedition_wait_steps", "expedition_deferrals"):
        if not _optional(c, name, _count):
            return f"{name} out of range"
    if not _optional(c, "expedition_claims_disbelieved", lambda v: isinstance(v, list) and len(v) <= cfg.robots
                     and all(_count(r, cfg.robots - 1) for r in v)):
        return "expedition_claims_disbelieved out of range"
    for name in ("distance", "energy_used", "battery", "first_move_mono", "expedition_claims_believed_s"):
        if not _optional(c, name, _num):
            return f"{name} out of range"
    if not _optional(c, "rescue_mono", lambda v: isinstance(v, list) and len(v) <= cfg.victims
                     and all(_num(t) for t in v)):
        return "rescue_mono out of range"
    legs = c.get("legs", [])
    if not isinstance(legs, list) or len(legs) > 1_000_000:
        return "legs malformed"
    for leg in legs:
        if not (isinstance(leg, dict) and _cell(leg.get("start"), cfg) and _cell(leg.get("goal"), cfg)
                and _count(leg.get("steps")) and _num(leg.get("length")) and isinstance(leg.get("reached"), bool)
                and isinstance(leg.get("target"), int) and isinstance(leg.get("detour", False), bool)):
            return "legs malformed"
    return None


def _ap_counters(cfg: MissionConfig, c: Mapping[str, Any]) -> str | None:
    by = c.get("rescued_by") or {}
    if not isinstance(by, dict):
        return "rescued_by malformed"
    for v, r in by.items():
        try:
            victim = int(v)
        except (TypeError, ValueError):
            return "rescued_by malformed"
        if not 0 <= victim < cfg.victims or not _count(r, cfg.robots - 1):
            return "rescued_by does not fit the mission"
    for name in ("victims_rescued", "duplicate_rescues"):
        if not _optional(c, name, lambda v: _count(v, max(cfg.victims, 1) * max(cfg.robots, 1))):
            return f"{name} out of range"
    for name in ("given_up", "joint"):
        if not _optional(c, name, lambda v: isinstance(v, dict)):
            return f"{name} malformed"
    for name in ("models", "plans", "learned_candidates", "unverified_claims", "refused_claims"):
        if not _optional(c, name, lambda v: isinstance(v, list) and all(isinstance(e, dict) for e in v)):
            return f"{name} malformed"
    return None


def _loop_timing(v: Any) -> bool:
    """A role's `loop` (common/loop_timing.py snapshot): numbers, a flag, and `worst`, a mapping of numbers."""
    if not isinstance(v, dict) or len(v) > 16:
        return False
    worst = v.get("worst", {})
    return isinstance(worst, dict) and len(worst) <= 8 and all(_num(x) for x in worst.values()) and \
        all(_num(x) or isinstance(x, bool) for k, x in v.items() if k != "worst")


def check_metrics(cfg: MissionConfig, role: str, role_id: int, report: Any) -> str | None:
    """Why a process's final report (the metrics message's `counters`, common/role.py `finish`) is refused, or
    None: it must name the process it came from and carry every field the report reads, with values in range."""
    if not isinstance(report, dict):
        return "report malformed"
    if report.get("role", role) != role or report.get("id", role_id) != role_id:
        return "role or id differs from its message"
    if not isinstance(report.get("bytes"), dict) or not isinstance(report.get("counters"), dict) or \
            not _count(report.get("pid")) or not isinstance(report.get("host"), str):
        return "missing fields"
    try:  # the byte meter's own merge is the check of its shape (cheap: one process's snapshot)
        merge([report["bytes"]])
    except (ValueError, TypeError, KeyError, AttributeError, IndexError, OverflowError):
        return "bytes malformed"
    for name in ("cpu_s", "max_rss_mb", "private_mb", "wall_s", "started_mono"):
        if not _optional(report, name, _num):
            return f"{name} out of range"
    if not _optional(report, "loop", _loop_timing):
        return "loop malformed"
    refused = report.get("refused") or {}
    if not isinstance(refused, dict) or not all(
            isinstance(r, dict) and all(_count(n) for n in r.values()) for r in refused.values()):
        return "refused malformed"
    if role == "robot":
        return _robot_counters(cfg, report["counters"])
    if role == "ap":
        return _ap_counters(cfg, report["counters"])
    return None


# --------------------------------------------------------------------------- rescue claims (issue 24)

#: The reasons a robot's report or rescue claim is refused at the launcher (the same phrases as the APs'
#: edge/vetting.py, so report.json `refused` reads alike at every role).
OFF_MAP = "position off the map"
UNREACHABLE = "position unreachable from its last reports"
TOO_FAST = "steps beyond the robot's top speed"
ENERGY = "energy beyond what its steps and rescues cost"
STEPS_BACK = "steps went back"
OFF_PATH = "rescue claim off the robot's reported path"
AWAY = "rescue away from the victim"
NO_VICTIM = "victim id outside the PoI set"
SEQ_AHEAD = "sequence ahead of the robot's pace"


class RescueClaims:
    """The launcher's own physical checks on what a robot says (issue 24): the APs' checks (edge/vetting.py,
    edge/claims.py) run here too, so that a robot's own key, signing lies about that robot, cannot put them in the
    launcher's record, on which the completion decision rests without state files (`bjot collect`).

    Per robot, a trail of its reported (steps, position) points, seeded with (0, its start cell): a report must
    be on the map, reachable from the points around it at one cell a step, its steps within the robot's top speed
    times the time since the launcher first heard it (its own monotonic clock, never the robot's word), its energy
    within what its steps and rescues can cost, its battery at most full. A rescue counts (`confirmed`) only where
    the trail came within reach of the victim's cell (a status) or the robot was at it (a `rescued` event); any
    other is `refused`, and re-weighed when later reports bring the trail near. Every victim a robot claimed is in
    `claimed`. Pure: the time a check runs at is an argument."""

    def __init__(self, cfg: MissionConfig, world: Any, refuse: Any = None) -> None:
        """`refuse(msg_type, reason, detail)`: counts a rescue claim refused (once per robot and victim)."""
        from edge.claims import SpeedBound, top_speed  # app may use edge (the layers); kept lazy for import time

        self.cfg = cfg
        self.refuse = refuse or (lambda msg_type, reason, detail: None)
        self.victims = [(int(x), int(y)) for x, y in np.asarray(world.victims)]
        self.starts = [(int(x), int(y)) for x, y in np.asarray(world.robot_starts)]
        self.width, self.height = int(world.width), int(world.height)
        self.speed = top_speed(cfg.robot.step_delay_s)
        self._bound = lambda: SpeedBound(self.speed, self.speed * (cfg.timeout_s + 60.0))
        self.trails: dict[int, Any] = {}
        self.bounds: dict[int, Any] = {}
        self.last: dict[int, tuple[int, bool]] = {}  # robot -> (steps, held a plan or a rescue) of its last report
        self.last_seq: dict[int, int] = {}
        self.seq_bounds: dict[int, Any] = {}
        self.claimed: dict[int, set[int]] = {}
        self.confirmed: dict[int, set[int]] = {}
        self.refused: dict[tuple[int, int], str] = {}  # (robot, victim) -> why (in range: bounded)

    def _seq_bound(self, rid: int) -> Any:
        """Status numbers bounded by time like steps (edge/vetting.py `seq_bound`)."""
        from edge.claims import SpeedBound
        from edge.vetting import SEQ_PER_PERIOD

        if rid not in self.seq_bounds:
            period = min(self.cfg.robot.status_period_s, self.cfg.robot.idle_status_period_s)
            self.seq_bounds[rid] = SpeedBound(SEQ_PER_PERIOD / period, float("inf"))
        return self.seq_bounds[rid]

    def _trail(self, rid: int) -> Any:
        from edge.claims import RobotTrail

        if rid not in self.trails:
            self.trails[rid] = RobotTrail()
            if rid < len(self.starts):
                self.trails[rid].add(0, self.starts[rid])
            self.bounds[rid] = self._bound()
        return self.trails[rid]

    def _point(self, rid: int, steps: int, xy: tuple[int, int], now: float, resets: bool | None) -> str | None:
        """Why a report at `xy` after `steps` steps is refused, or None (its point then added to the trail).
        `resets`: a status that may start the trail afresh (a robot body that restarted without a state file: its
        steps back at 0, no plan, no rescue); None: an event, which may come after a later status (another key),
        so its steps are not compared with the last status's."""
        if not (0 <= xy[0] < self.width and 0 <= xy[1] < self.height):
            return OFF_MAP
        trail, bound = self._trail(rid), self.bounds[rid]
        last = self.last.get(rid)
        if resets is not None and last is not None and steps < last[0]:
            if not resets:
                return STEPS_BACK
            trail.reset()
            if rid < len(self.starts):
                trail.add(0, self.starts[rid])
            bound.reset()
        if not trail.consistent(steps, xy):
            return UNREACHABLE
        if not bound.allows(steps, now):
            return TOO_FAST
        bound.note(steps, now)
        trail.add(steps, xy)
        return None

    def status(self, msg: wire.StatusMessage, now: float) -> str | None:
        """Why a robot's status is refused (its counter's name), or None: then its rescue list is weighed."""
        rid, steps = int(msg.robot_id), int(msg.steps)
        if msg.battery > FULL_ENERGY + 1e-3 or \
                msg.energy_used > steps * math.sqrt(2.0) + len(msg.rescued) * RESCUE_COST_MAX + 1e-3:
            return ENERGY
        fresh = msg.allocation_version < 0 and not len(msg.rescued)
        seqs = self._seq_bound(rid)
        if not fresh and not seqs.allows(int(msg.seq), now):
            # far ahead of the robot's pace (a lie at seq +400): taken, its steps would lock its genuine ones out
            return SEQ_AHEAD
        xy = (int(msg.x), int(msg.y))
        had = rid in self.trails and steps in self.trails[rid].steps  # a point of these steps kept already
        why = self._point(rid, steps, xy, now, resets=fresh)
        if why is not None:
            return why
        ids = msg.rescued
        if len(ids) and int(ids[-1]) >= len(self.victims):  # sorted: counted once per status, never kept per id
            self.refuse("status", NO_VICTIM, f"robot {rid}: {int((ids >= len(self.victims)).sum())} ids")
            ids = ids[ids < len(self.victims)]
        lied = False
        for v in ids.tolist():
            lied |= self._weigh(rid, int(v), steps, None, "status")
        if lied:
            # a status with a claim its trail rules out is a lie (a forger's "one step on"): its claims stay
            # refused, and its point and steps are not kept, or a genuine report next to them would look impossible
            trail = self.trails[rid]
            if not had and steps in trail.steps:
                i = trail.steps.index(steps)
                del trail.steps[i], trail.points[i]
            return None
        if fresh and rid in self.last and int(msg.seq) <= self.last_seq.get(rid, -1):
            seqs.reset()  # a restarted process numbers afresh
        seqs.note(int(msg.seq), now)
        self.last_seq[rid] = int(msg.seq)
        self.last[rid] = (steps, not fresh)
        return None

    def event(self, msg: wire.EventMessage, now: float) -> str | None:
        """Why a robot's event is refused, or None: a `rescued` event then claims its victim at its position."""
        rid, steps = int(msg.robot_id), int(msg.steps)
        xy = (int(msg.x), int(msg.y))
        why = self._point(rid, steps, xy, now, resets=None)
        if why is not None:
            return why
        if msg.kind.name == "rescued":
            self._weigh(rid, int(msg.target_id), steps, xy, "event")
        return None

    def _weigh(self, rid: int, v: int, steps: int, at: tuple[int, int] | None, msg_type: str) -> bool:
        """Weigh one rescue claim; True if it is refused now for the first time."""
        from edge.claims import RESCUE_REACH, chebyshev

        if not 0 <= v < len(self.victims):
            return False  # counted by the caller's id check, never remembered per id
        claimed = self.claimed.setdefault(rid, set())
        confirmed = self.confirmed.setdefault(rid, set())
        claimed.add(v)
        if v in confirmed:
            return False
        trail, xy = self.trails[rid], self.victims[v]
        if at is not None:  # a rescued event: at the victim's cell
            ok = chebyshev(at, xy) <= RESCUE_REACH
            why = AWAY
        elif (rid, v) in self.refused:  # refused before: only the newest point's segments can change that
            ok = trail.passed_near_around(steps, xy)
            why = OFF_PATH
        else:
            ok = trail.passed_near(xy)
            why = OFF_PATH
        if ok:
            confirmed.add(v)
            self.refused.pop((rid, v), None)
        elif (rid, v) not in self.refused:  # counted once per robot and victim; re-weighed as the trail grows
            self.refused[(rid, v)] = why
            self.refuse(msg_type, why, f"robot {rid} victim {v} at {xy}")
            return True
        return False

    def summary(self) -> dict[str, Any]:
        """report.json `rescue_claims`: per robot the victims claimed, confirmed and refused (with why)."""
        robots = sorted(set(self.claimed) | set(self.confirmed))
        return {
            "claimed": sum(len(self.claimed.get(r, ())) for r in robots),
            "confirmed": len({v for r in robots for v in self.confirmed.get(r, ())}),
            "refused": [{"robot": r, "victim": v, "why": why} for (r, v), why in sorted(self.refused.items())],
            "by_robot": {str(r): {"claimed": sorted(self.claimed.get(r, ())),
                                  "confirmed": sorted(self.confirmed.get(r, ()))} for r in robots},
        }
