"""The mission's phase: what the lead AP says it is doing (control kind 2, docs/wire.md) and how the launcher
shows it with progress and an ETA."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.launcher import Phase
from common import wire
from common.config import load_config
from edge.allocation import Allocation, AllocationProblem
from edge.testing import lead_on_fake_bus


class _SlowLearned:
    """A learned allocator whose training takes a while and counts its robot decisions, as MHDQN's trainer does."""

    name = "mhdqn"

    class _Trainer:
        decisions = 0

    def __init__(self) -> None:
        self.trainer = self._Trainer()

    def pretrain_config(self):  # noqa: ANN201
        class _C:
            total_steps = 1000
        return _C()

    def allocate(self, problem: AllocationProblem, seed: int = 0) -> Allocation:
        for _ in range(10):
            self.trainer.decisions += 100
            time.sleep(0.05)
        return self.replan(problem)

    def replan(self, problem: AllocationProblem) -> Allocation:
        open_ = [int(v) for v in np.flatnonzero(~problem.visited)]
        return Allocation(self.name, [open_] + [[] for _ in range(problem.n_robots - 1)], [0.0] * problem.n_robots,
                          [], {})


def _phases(bus) -> list[wire.ControlMessage]:  # noqa: ANN001
    return [m for key, m in bus.published if isinstance(m, wire.ControlMessage) and m.kind.name == "phase"
            and key == bus.keys.control(0)]


def test_the_lead_ap_publishes_its_phase_with_the_trainings_progress() -> None:
    cfg = load_config(overrides=["robots=2", "aps=1", "victims=6", "world.size=16", "seed=2", "mission=t1",
                                 'robot.pathfinder="astar-replan"', "model.upload=false",
                                 "allocation.further_training=false"])
    ap, bus = lead_on_fake_bus(cfg)
    assert ap.lead.phase_report(time.monotonic()) == ("joining", 2, 2)
    ap.lead.planner.allocator = _SlowLearned()
    ap.tick()  # the first plan (nn2opt), the learned allocator trains in the background
    name, done, total = ap.lead.phase_report(time.monotonic())
    assert name == "walking; mhdqn pre-training" and total == 1000 and 0 <= done <= total
    sent = _phases(bus)
    assert sent and sent[-1].reason == "walking; mhdqn pre-training" and sent[-1].victims_total == 1000
    assert ap.lead.planner.background is not None and ap.lead.planner.background.wait(10.0)
    ap.tick()
    assert ap.lead.phase_report(time.monotonic())[0] == "walking"
    assert _phases(bus)[-1].reason == "walking", "a change of phase is sent at once"
    # a phase is a valid wire message, and round-trips
    assert wire.decode(wire.encode(_phases(bus)[-1])).reason == "walking"


def test_phase_shows_progress_and_an_eta_from_its_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    phase = Phase()
    phase.set("walking; mhdqn pre-training", 0, 120_000, from_ap=True)
    assert str(phase) == "walking; mhdqn pre-training 0/120,000 (0 %)"  # no rate yet: no ETA
    clock[0] += 10.0
    phase.set("walking; mhdqn pre-training", 30_000, 120_000, from_ap=True)
    assert phase.eta_s() == pytest.approx(30.0)
    assert str(phase) == "walking; mhdqn pre-training 30,000/120,000 (25 %, ETA 30 s)"
    phase.set("joining")
    assert str(phase) == "joining" and phase.eta_s() is None
    phase.closing = True
    phase.set("collecting the reports")
    phase.set("complete", 6, 6, from_ap=True)  # a late repeat of the AP's does not undo the launcher's own step
    assert phase.name == "collecting the reports"
