"""Where a victim attempt starts (docs/energy.md, "Guaranteed progress"): *room at the start* (a full robot at a
station its victim fits from only at the bare estimate first hops to one it fits from with `START_ROOM`) and *no
repeat* (a station an A* attempt failed from with nothing learnt is not set out from again for that victim). Both
are optional hops, at most one per task; one that fails is not counted against the station."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.energy import HOP_SLACK, RESERVE, fits_from_full, hop_fits, station_hops
from common.world import FULL_ENERGY

if TYPE_CHECKING:
    from robot.executor import TaskExecutor

#: A victim attempt sets out full from a station the victim fits from with this factor on the estimate, when hops
#: (that fit with `HOP_SLACK`) reach one (`AttemptStarts.start_with_room`).
START_ROOM = 1.35


class AttemptStarts:
    """The two optional hops before a victim attempt, and what they remember for the task under way."""

    def __init__(self, ex: TaskExecutor) -> None:
        self.ex = ex
        #: The victim attempt under way: the station it set out from (None: not from a station), its optimistic way
        #: to the victim then, and whether A* walked it (`drop_if_repeat`).
        self.attempt: tuple[int | None, float, bool] | None = None
        self._retry_skip: set[int] = set()  # stations a victim attempt failed from twice alike (`retry_from`)
        #: A hop the ordinary rule did not need (`_hop_towards`): where it heads, and the stations such hops failed to
        #: reach for this task (not counted as failures at the station: the ordinary rule then decides, as without).
        self.optional_via: int | None = None
        self.optional_failed: set[int] = set()
        self._optional_used = False

    def reset(self) -> None:
        """A new task: nothing remembered from the last one."""
        self.attempt = None
        self._retry_skip = set()
        self.optional_via = None
        self.optional_failed = set()
        self._optional_used = False

    def retry_from(self, st_to_v: np.ndarray) -> None:
        """After failed attempts at a victim, full at a station that an A* attempt failed it from with nothing learnt
        (`drop_if_repeat`: the same walk would fail the same way, since the rescue check counts the way home
        it has seen, the way it came): start the next attempt from the victim's nearest other station it fits from,
        hopping there first (`via`) when the hops fit with `HOP_SLACK` or over cells seen free. A city seed walked
        three attempts of 80 cells from a station 36 away before trying the one 22 away. Otherwise (or with no such
        hop) the ordinary rule decides."""
        here = self.ex.distances.at_station()
        if here is None or self.ex.body.battery < FULL_ENERGY - 1e-9:
            return None
        candidates = self.ex.distances.without_bad(st_to_v)
        for s in self._retry_skip | self.optional_failed:
            candidates[s - self.ex.n_victims] = np.inf
        fits = fits_from_full(candidates)
        if not fits.any():
            return None
        best = int(np.argmin(np.where(fits, candidates, np.inf)))
        k = here - self.ex.n_victims
        if here not in self._retry_skip or best == k:
            return None  # the attempt from here may still learn something: the ordinary rule decides
        only = np.full_like(candidates, np.inf)
        only[best] = candidates[best]
        self._hop_towards(k, only)  # not counted as a charging trip: each failed attempt already counted one

    def start_with_room(self, st_to_v: np.ndarray) -> None:
        """Full at a station from which the victim fits only at its bare estimate (not with `START_ROOM` on it): hop
        first to a station it fits from with that room, when the hops there fit with `HOP_SLACK` (or over cells seen
        free). The rescue check counts the way it came as the way home, so a way out a little longer than its estimate
        fails the attempt at the victim, after walking all of it: 19 of 48 failed attempts on the blind plan
        (`benchmarks/energy_stress.py --robots 6 --victims 48 --seeds 3 --first-seed 50`) set out full from a station
        31-40 cells from the victim, while its nearest station was 4-22 away (the tether had taken the robot back to
        the station it knew)."""
        here = self.ex.distances.at_station()
        if here is None or self.ex.body.battery < FULL_ENERGY - 1e-9:
            return
        k = here - self.ex.n_victims
        if fits_from_full(START_ROOM * st_to_v[k:k + 1])[0]:
            return
        roomy = self.ex.distances.without_bad(st_to_v)
        roomy[~fits_from_full(START_ROOM * roomy)] = np.inf
        for s in self._retry_skip | self.optional_failed:
            roomy[s - self.ex.n_victims] = np.inf
        if not np.isfinite(roomy).any():
            return
        self._hop_towards(k, roomy)

    def _hop_towards(self, k: int, station_to_victim: np.ndarray) -> None:
        """`via` a station where `station_to_victim` is finite, one hop from station `k` that fits with `HOP_SLACK`
        or over cells seen free (a hop that fails costs a walk out and back: more than it saves); else nothing. Once
        per task, and one hop only: on a longer chain the ordinary rule, at the station between, would take the robot
        back (a city seed walked 8 such round trips)."""
        if self._optional_used:
            return
        matrix, known = self.ex.distances.station_matrix(), self.ex.distances.known_station_matrix()
        hops = station_hops(matrix, station_to_victim, k, known_dist=known)
        if hops and len(hops) == 1 and (hop_fits(float(matrix[k, hops[0]]), HOP_SLACK)
                                        or known[k, hops[0]] + RESERVE <= FULL_ENERGY + 1e-9):
            self.ex.via = self.optional_via = self.ex.n_victims + hops[0]
            self._optional_used = True

    def drop_if_repeat(self, victim: int) -> None:
        """A failed attempt at a victim that A* walked from a station, after which the optimistic way from that
        station is no longer than before: another attempt from there would walk the same way and fail the same way
        (the rescue check counts the way home it has seen). The next attempt starts from another station the victim
        fits from, if any (`retry_from`); the station stays open to hops."""
        attempt, self.attempt = self.attempt, None
        if attempt is None or attempt[0] is None or not attempt[2]:
            return
        station, estimate, _ = attempt
        dist = self.ex.distances
        x, y = dist.xy(station)
        if self.ex.body.position == dist.xy(victim) and float(dist.target_field(victim)[y, x]) <= estimate + 1e-9:
            self._retry_skip.add(station)
