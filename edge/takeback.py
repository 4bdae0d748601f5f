"""The lead's watchdog: the victims of robots that are lost, run dry, stranded, or make no progress for
`watchdog_s` go back to be re-planned (docs/architecture.md "A mission", step 6).

Pure: the time is an argument.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from common import wire
from common.config import MissionConfig
from common.world import octile
from edge.view import APView

log = logging.getLogger("bjot.ap")


@dataclass
class TakeBack:
    cfg: MissionConfig
    pid: int
    view: APView
    started_at: float
    progress: dict[int, tuple[float, tuple[int, int, int], float]] = field(default_factory=dict)  # (since, key, best)
    events: list[dict[str, Any]] = field(default_factory=list)  # report.json mission.taken_back

    def sweep(self, now: float, returned: dict[int, str]) -> None:
        """Victims of robots that are lost, dry, or make no progress go into `returned` (victim -> why)."""
        view = self.view
        if view.plan is None or view.poi is None:
            return
        for r in view.plan_robots(view.plan):
            if r in view.taken_back:
                continue
            victims = view.remaining_orders([r])[r]
            st = view.status.get(r)
            if not victims or st is None:
                self.progress.pop(r, None)
                continue
            if r not in view.members.alive_robots:
                if not view.members.robot_lost(r, now):
                    continue  # gone only for a moment so far (a router restart is not a loss)
                why: str | None = "lost"
            elif st.state.name == "out_of_energy":
                why = "out of energy"
            elif st.state.name == "stuck":
                why = "stranded"
            else:
                why = self.stalled(r, st, now)
            if why is None:
                continue
            if why.startswith("watchdog"):
                for v in victims:  # never offered again to this robot in this mission
                    view.state.refused.setdefault(v, {})[r] = None
            else:
                view.taken_back.add(r)
            for v in victims:
                returned[v] = f"taken back from robot {r} ({why})"
            self.progress.pop(r, None)
            self.events.append({"robot": r, "why": why, "victims": victims, "t": round(now - self.started_at, 2)})
            log.warning("AP %d: robot %d %s: re-planning its victims %s", self.pid, r, why, victims)

    def stalled(self, r: int, st: wire.StatusMessage, now: float) -> str | None:
        """No rescue and no approach to its current target for `watchdog_s`: the robot's tasks go back."""
        plan, poi = self.view.plan, self.view.poi
        assert plan is not None and poi is not None
        seq = plan.sequence(r)
        if st.allocation_version != plan.allocation_version or st.task_index >= len(seq):
            return None  # the robot has not taken this plan yet: dispatch re-sends it
        target = int(seq[st.task_index])
        xy = (poi.victims if target < len(poi.victims) else poi.stations)[
            target if target < len(poi.victims) else target - len(poi.victims)]
        d = octile((int(st.x), int(st.y)), (int(xy[0]), int(xy[1])))
        key = (st.allocation_version, st.task_index, len(st.rescued))
        since, old_key, best = self.progress.get(r, (now, key, float("inf")))
        if old_key != key or d < best - 0.5:
            self.progress[r] = (now, key, d if old_key != key else min(d, best))
            return None
        if now - since > self.cfg.watchdog_s:
            return f"watchdog: no rescue and no approach to target {target} for {now - since:.0f} s"
        return None
