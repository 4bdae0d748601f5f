"""Route helpers shared by the classical allocators: station insertion under the energy rules.

A route is a robot's ordered victims; `with_stations` turns it into a target sequence that the
energy rules accept by inserting, before a victim the battery cannot take, the station ``s``
(reachable now, from which the victim is allowed with a full battery) that minimises
``travel(here, s) + travel(s, victim)``. Pure logic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge.allocation.base import ENERGY_EPS, AllocationProblem


@dataclass
class Leg:
    """The cheapest way for a robot at (row, energy) to take one victim: direct or via one station."""

    cost: float
    path: tuple[int, ...]  # (victim,) or (station, victim)
    energy: float  # battery after the rescue


class RouteContext:
    """Cached matrices of one problem for fast leg evaluation."""

    def __init__(self, problem: AllocationProblem) -> None:
        self.p = problem
        self.dist = problem.distances()
        self.sdist = problem.station_distance()
        self.rescue = problem.rescue_vector()
        self.v = problem.n_victims
        self.stations = np.arange(self.v, problem.n_targets)
        self.reserve = problem.reserve
        self.full = problem.full_energy
        # For each victim: stations from which a full battery allows it, and their cost to the victim.
        left = self.full - self.dist[self.stations][:, : self.v] - self.rescue[: self.v] - self.reserve
        self.full_ok = (left >= self.sdist[: self.v] - ENERGY_EPS) & np.isfinite(left)  # (S, V)

    def direct_ok(self, energy: float, row: int, victim: int) -> bool:
        left = energy - self.dist[row, victim] - self.rescue[victim] - self.reserve
        return bool(np.isfinite(left) and left >= self.sdist[victim] - ENERGY_EPS)

    def leg(self, energy: float, row: int, victim: int) -> Leg | None:
        """Cheapest feasible way to reach and rescue `victim`, or None."""
        d = self.dist[row, victim]
        if self.direct_ok(energy, row, victim):
            return Leg(float(d), (victim,), energy - float(d) - float(self.rescue[victim]))
        if self.stations.size == 0:
            return None
        to_s = self.dist[row, self.stations]
        ok = self.full_ok[:, victim] & np.isfinite(to_s) & (energy - to_s >= self.reserve - ENERGY_EPS)
        if not ok.any():
            return None
        total = np.where(ok, to_s + self.dist[self.stations, victim], np.inf)
        k = int(np.argmin(total))
        s = int(self.stations[k])
        return Leg(float(total[k]), (s, victim), self.full - float(self.dist[s, victim]) - float(self.rescue[victim]))

    def with_stations(self, robot: int, order: Sequence[int], energy: float | None = None,
                      row: int | None = None) -> tuple[list[int], float] | None:
        """Target sequence and travel cost for `order` from the robot's state; None if some victim cannot be taken."""
        e = float(self.p.robot_energy[robot]) if energy is None else energy
        r = self.p.robot_row(robot) if row is None else row
        seq: list[int] = []
        total = 0.0
        for victim in order:
            leg = self.leg(e, r, int(victim))
            if leg is None:
                return None
            seq.extend(leg.path)
            total += leg.cost
            e, r = leg.energy, int(victim)
        return seq, total

    def route_cost(self, robot: int, order: Sequence[int]) -> float:
        out = self.with_stations(robot, order)
        return math.inf if out is None else out[1]
