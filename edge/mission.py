"""What an AP knows of the mission's victims: rescued, given up (with a proof), refused by whom and where.

Pure bookkeeping, no I/O; the lead (edge/lead.py) and its parts read and write it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: A robot that refused one victim this many times (from wherever it stood) is not offered it again while it is based
#: at the same station: only a first charge at a station new to it asks it again there (`reoffer`), once per station.
MAX_REFUSALS_PER_VICTIM = 3
#: The refusal records an AP keeps for its report (each refusal still counts: `refusal_count`, `times_refused`).
MAX_REFUSAL_RECORDS = 1024
#: Refusal codes that carry a proof that no robot can do the victim (the robot's known map is a lower bound).
PROOF_CODES = ("beyond_reach",)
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
    #: the refusals' records for the report: the first MAX_REFUSAL_RECORDS (a robot's own key may send any number)
    refusals: list[dict[str, Any]] = field(default_factory=list)
    refusal_count: int = 0  # every refusal recorded (what a re-plan keys on)
    times_refused: dict[tuple[int, int], int] = field(default_factory=dict)  # (robot, victim) -> refusals
    #: (robot, victim, station target id): asked again there after refusing it elsewhere (`reoffer`): once each
    reoffered: set[tuple[int, int, int]] = field(default_factory=set)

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
        # counted per (robot, victim), both ids of the mission: constant time and memory per refusal (before, a
        # scan of every refusal so far: a robot's key sending 10^5 of them made the AP's loop quadratic)
        times = self.times_refused[(robot, victim)] = self.times_refused.get((robot, victim), 0) + 1
        # Refused from where it stands, it may be offered again elsewhere; refused this often, not in this mission.
        by[robot] = None if times >= MAX_REFUSALS_PER_VICTIM or by.get(robot, ()) is None else where
        self.refusal_count += 1
        if len(self.refusals) < MAX_REFUSAL_RECORDS:
            self.refusals.append(record)
        return True

    def reoffer(self, robot: int, station: int) -> list[int]:
        """`robot` charged for the first time at `station` (target id): every open victim it refused from elsewhere,
        however often (those refused `MAX_REFUSALS_PER_VICTIM` times included), may be offered to it again from here,
        with its count starting again. Its answers were given where it stood then; from a station new to it they may
        differ (warehouse-10-20-10-2-1 seed 2, robot 0 killed: two robots refused victim 2 three times at station 0,
        were moved to station 3 that it fits from, and were never offered it again: the mission stalled). Once per
        (robot, victim, station): a robot has finitely many stations to be new to, so no ping-pong. A victim taken
        back by the watchdog (no progress for `watchdog_s`, not a refusal) stays so. Returns the victims re-offered."""
        again = []
        for v, by in self.refused.items():
            if robot not in by or v in self.rescued or v in self.given_up or (robot, v, station) in self.reoffered:
                continue
            times = self.times_refused.get((robot, v), 0)
            if by[robot] is None and times < MAX_REFUSALS_PER_VICTIM:
                continue  # for good without that many refusals: the watchdog took it back
            self.reoffered.add((robot, v, station))
            del by[robot]
            self.times_refused.pop((robot, v), None)
            again.append(v)
        return sorted(again)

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
        prove a route for is offered first to a robot that has not tried it (one asked again at a new station has)."""
        tried = {v: set(by) for v, by in self.refused.items()}
        for r, v, _ in self.reoffered:
            tried.setdefault(v, set()).add(r)
        return tried

    def remaining(self) -> list[int]:
        return [v for v in range(self.n_victims) if v not in self.rescued and v not in self.given_up]
