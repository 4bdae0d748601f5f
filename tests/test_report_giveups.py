"""The report's judging of give-ups (app/report.py `mission_outcome`): a reach or tether proof is re-checked on the
true map (refuted: the victim is lost); an `exhausted` give-up (the fleet, on what it knew, had no way left) makes no
claim about the map, so the joint optimum judges it: the mission fails when the fleet rescued fewer than the robots
could together, never because the victim "was reachable"."""

from __future__ import annotations

import numpy as np

from app.report import mission_outcome
from common.world import World


def _world() -> World:
    """A 260-cell corridor: stations at x = 2, 110, 250 (one tether component each: the hops are 108 and 140 long),
    a victim by each. Robot 0 starts by station 0, robot 1 by station 1: together they can rescue victims 0 and 1."""
    return World(np.zeros((10, 260), dtype=np.uint8), victims=np.array([[4, 5], [112, 5], [252, 5]]),
                 stations=np.array([[2, 5], [110, 5], [250, 5]]), robot_starts=np.array([[3, 5], [130, 5]]), seed=0)


EXHAUSTED = {"kind": "exhausted", "reach_claim": False, "refused_by": [0, 1], "no_chain": [], "fits_from": [1],
             "stations_reachable": [0, 1]}
ROBOTS = [{"id": 0, "counters": {"rescued": [0]}}, {"id": 1, "counters": {"rescued": []}}]


def test_an_exhausted_give_up_is_judged_by_the_joint_optimum_not_counted_lost() -> None:
    world = _world()
    lead = {"given_up": {"1": "exhausted: ..."}, "given_up_proofs": {"1": EXHAUSTED}}
    out = mission_outcome(world, lead, ROBOTS, [0], {})
    entry = out["given_up"]["1"]
    # Within a full battery of station 1 on the true map (the reach re-check, as information), yet not refuted.
    assert entry["true_map"]["reachable"] is True and entry["refuted"] is False
    assert entry["judged_by"] == "joint optimum" and out["victims_given_up_exhausted"] == [1]
    assert out["victims_lost"] == [2]  # victim 2: neither rescued nor given up
    # Robot 1 alone could have reached it from its start: per victim, given up though reachable at the start; and
    # the fleet rescued 1 of the 2 the robots could together: the mission fails by the joint optimum.
    assert entry["reachable_at_start"] and out["victims_given_up_reachable"] == [1]
    assert out["victims_achievable_at_start"] == 2 and out["victims_lost_by_fleet"] == 1


def test_an_exhausted_give_up_beside_the_joint_optimum_keeps_the_promise() -> None:
    """Both victims the fleet could rescue together were rescued; the one given up as exhausted fits only from
    station 2, which no robot could reach from its start: not lost, not below the optimum."""
    world = _world()
    lead = {"given_up": {"2": "exhausted: ..."}, "given_up_proofs": {"2": {**EXHAUSTED, "fits_from": [2]}}}
    out = mission_outcome(world, lead, ROBOTS, [0, 1], {})
    assert out["victims_lost"] == [] and out["victims_lost_by_fleet"] == 0
    assert out["victims_given_up_exhausted"] == [2] and out["victims_given_up_reachable"] == []
    assert out["given_up"]["2"]["true_map"]["reachable"] is True  # it fits a battery from station 2: no matter


def test_a_reach_or_tether_proof_the_true_map_refutes_still_makes_the_victim_lost() -> None:
    """The same victim given up with a claim about the map: a reach proof (it fits a full battery from station 1 on
    the true map) or a tether proof whose closure included station 1 is refuted, and the victim is lost."""
    world = _world()
    reach = {"victim": 1, "distance_to_station": 60.0, "need_from_full": 140.0, "reachable": False}
    tether = {"kind": "tether", "stations_reachable": [0, 1], "reachable": False}
    for proof in (reach, tether):
        out = mission_outcome(world, {"given_up": {"1": "x"}, "given_up_proofs": {"1": proof}}, ROBOTS, [0], {})
        assert out["given_up"]["1"]["refuted"] is True and 1 in out["victims_lost"]
        assert out["victims_given_up_exhausted"] == [] and "judged_by" not in out["given_up"]["1"]
