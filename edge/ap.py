"""The AP (edge access point) process: a shell over the pure lead (edge/lead.py).

Every AP hears every robot's status and events. The lead AP (the lowest AP id alive) groups the
robots, runs the allocator and publishes the plan to the other APs over the cable link; each AP
dispatches its own group's task sequences over the wireless link and re-sends them until the
robot's status shows it has them. When every robot is done and victims remain, the lead
re-allocates the remaining victims. The lead declares the mission complete.

This module turns what the bus brings into `edge.events` events for `Lead.step`, and the actions it returns into
puts; it also owns the model receiver (Zenoh's callback threads file the chunks) and polls it off the loop.
docs/architecture.md, "The AP", has the parts, the phases, the events and the actions.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from common.config import MissionConfig
from common.errors import ConfigError
from common.role import RoleProcess
from common.signing import MissionSigning
from common.transport import Bus, Inbound, Presence
from edge.events import Action, ForgetModelVersions, ModelIn, Publish, QueryPoi, Tick
from edge.lead import Lead
from edge.model_checks import SIGNATURE_REFUSALS, OffLoop
from edge.model_receiver import ModelReceiver

log = logging.getLogger("bjot.ap")

#: The model receiver's counts that are refusals of edge/model_checks.py (report.json `refused.by_type.model`).
MODEL_REFUSALS = ("tensors_mismatch", "shape_mismatch", "too_large", "version_ahead", *SIGNATURE_REFUSALS)


def initial_model(cfg: MissionConfig) -> dict[str, np.ndarray] | None:
    """The shared pre-trained CCQ model every robot starts from: the last-resort fallback for lost chunks."""
    if not cfg.robot.pathfinder.startswith("ccq"):
        return None
    # torch-only (CCQ robots): an AP of an A* mission never loads torch
    from policy.ccq import load_checkpoint
    from policy.ccq_pathfinder import DEFAULT_CHECKPOINTS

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

    def __init__(self, cfg: MissionConfig, pid: int, bus: Bus, clock: Callable[[], float] | None = None) -> None:
        """`clock`: the time the AP runs on (default the real monotonic clock; a fake one in tests)."""
        super().__init__(cfg, pid, bus, clock=clock)
        self.lead = Lead(cfg, pid, self.keys, self.refusals, self.clock, self.started, take_in=self._take_in)
        # Every AP hears every robot's uploads and keeps every model, so any AP can take over as lead;
        # peer-mean recovery uses the robots of the same group.
        self.models = ModelReceiver(self.bus, cfg.model, robots=None, initial=initial_model(cfg),
                                    output_dir=cfg.output_dir, clock=self.clock)
        self.model_poll = OffLoop(f"ap-{pid}-models")

    @property
    def is_lead(self) -> bool:
        """The lowest AP id alive, or gone for less than its grace time (a router restart is not a loss)."""
        return self.lead.is_lead(self.clock())

    def use_signing(self, signing: MissionSigning | None) -> None:
        """As a role; the model receiver takes a robot's model, the vetting its statuses and events, only with that
        robot's signature."""
        super().use_signing(signing)
        self.lead.vetting.signing = signing  # and a robot's status or event only with that robot's signature
        if signing is not None:
            self.models.require_signatures(signing)

    def setup(self) -> None:
        self.bus.subscribe(self.keys.poi())
        self.bus.subscribe(self.keys.status())
        self.bus.subscribe(self.keys.event())
        self.bus.subscribe(self.keys.knowledge())
        self.bus.subscribe(self.keys.plan())
        self.bus.watch_presence("*")
        self.models.subscribe()

    def handle(self, item: Inbound | Presence) -> None:
        if isinstance(item, Presence) and not self.presence_in_range(item):
            return
        if not isinstance(item, Presence) and self.models.handle(item):
            return
        self._act(self.lead.step(self.clock(), [item]))

    def tick(self, now: float | None = None) -> bool:
        """One round of periodic work at `now` (default: the AP's clock)."""
        now = self.clock() if now is None else now
        models = self._poll_models(now) if self.lead.view.poi is not None else []
        self._act(self.lead.step(now, [*models, Tick()]))
        return False

    def _act(self, actions: Iterable[Action]) -> None:
        for action in actions:
            if isinstance(action, Publish):
                self.bus.publish(action.key, action.message, receiver=action.receiver)
            elif isinstance(action, QueryPoi):
                for reply in self.bus.query(self.keys.poi(), timeout=action.timeout_s):
                    self.handle(reply)
            elif isinstance(action, ForgetModelVersions):
                self.models.forget_versions(action.robot)

    def send_pending(self) -> None:
        """What the lead's parts have put in its outbox outside a step (a test or benchmark driving a part), out."""
        self._act(self.lead.out.take())

    def _take_in(self) -> None:
        """Mid-step (a re-plan that took long): the lead's sends so far go out, then what arrived meanwhile comes
        in."""
        self.send_pending()
        self._drain(0.0)

    def _poll_models(self, now: float) -> list[ModelIn]:
        # Off the loop (edge/model_checks.py OffLoop): a model whose finishing blocks on a query the robot never
        # answers holds the loop up for at most POLL_WAIT_S a tick, not the retransmission budget.
        view = self.lead.view
        done = self.model_poll.take(lambda: self.models.poll(now, peers_of=lambda r: self.models.peers(
            r, view.group_of(r))))
        for model in done or []:
            rep = model.report
            log.info("AP %d: model of robot %d v%d: %d chunks, %d lost, filled %s", self.pid, model.robot_id,
                     model.version, rep.get("chunks", 0), rep.get("lost", 0), rep.get("filled"))
        return [ModelIn(m) for m in done or []]

    def counters(self) -> dict[str, Any]:
        # the model path's refusals (edge/model_checks.py), counted by the receiver, in the report's `refused` too
        for reason in MODEL_REFUSALS:
            if self.models.counts.get(reason):
                self.refusals.counts[("model", reason)] = self.models.counts[reason]
        quarantined = sum(1 for f in self.models.failures if str(f.get("error", "")).startswith("quarantined"))
        if quarantined:
            self.refusals.counts[("model", "quarantined")] = quarantined
        model_rx = self.models.counters()
        forged_chunks = model_rx["chunks"].get("digest_mismatch", 0)  # not what the robot's signed manifest lists
        if forged_chunks:
            self.refusals.counts[("model", "chunk digest mismatch")] = forged_chunks
        report = self.lead.report(self.clock())
        return {
            **report,
            "models": self.models.report_entries() if report["lead"] else [],
            "model_rx": model_rx,
            "model_poll_stalls": self.model_poll.stalls,  # ticks that went on while a model was still finishing
            "model_failures": self.models.failures,
        }
