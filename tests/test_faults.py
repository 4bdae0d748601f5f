"""Faults with real processes: kill -9 a robot or an AP (with the router it hosts), restart the star's
router, a 10 s radio outage.

Each test runs a small mission through `Launcher` (the edge topology unless it says otherwise), injects
the fault mid-mission, and checks that the mission still completes with every victim rescued exactly
once and no robot out of energy.
"""

import shutil

import pytest

from app.launcher import prepare_launcher
from common.config import load_config

pytestmark = [pytest.mark.integration, pytest.mark.slow]

VICTIMS = 16


def launcher_for(tmp_path, *extra, topology="edge", secure=False):
    cfg = load_config(overrides=["robots=3", "aps=2", f"victims={VICTIMS}", "world.size=32", "seed=5",
                                 "robot.step_delay_s=0.03", "timeout_s=150",
                                 "allocation.algorithm=greedy", "robot.pathfinder=astar-replan", "robot_lost_s=8",
                                 "ap_lost_s=6",
                                 *extra])
    return prepare_launcher(cfg, tmp_path / "run", topology=topology, secure=secure)


def assert_complete_once(report):
    ms = report["mission"]
    print(f"\n[fault result] {report.get('faults')} completed={ms['completed']} rescued={ms['victims_rescued']}/"
          f"{ms['victims_total']} duplicates={ms['duplicate_rescues']} out_of_energy={ms['robots_out_of_energy']} "
          f"plans={len(report['allocation']['plans'])} wall={ms['wall_s']}s")
    assert ms["completed"], (ms["victims_rescued"], ms["victims_missed"], report["stop_reason"])
    assert ms["robots_out_of_energy"] == 0
    rescued = [v for r in report["robots"] for v in r["rescued"]]
    assert sorted(rescued) == list(range(VICTIMS)), "a victim was rescued twice or not at all"
    for link, c in report["bytes"]["by_link"].items():
        assert c["offered"] == c["delivered"] + c["dropped"], link


def test_killed_robot_restarts_and_rejoins(tmp_path):
    la = launcher_for(tmp_path)
    try:
        la.open()
        assert la.wait_until(lambda: len(la.rescued) >= 3, 60), "mission did not start"
        la.kill("robot", 1)
        la.wait_until(lambda: False, 2.0)
        la.restart("robot", 1)
        report = la.finish(watch=True)
    finally:
        la.shutdown()
    assert_complete_once(report)
    assert any(f["fault"] == "kill robot 1" for f in report["faults"])


def test_robot_that_never_returns_has_its_tasks_reallocated(tmp_path):
    la = launcher_for(tmp_path)
    try:
        la.open()
        # Killed as soon as it has its first plan, so its victims are surely still to do.
        assert la.wait_until(lambda: 2 in la.status and la.status[2].allocation_version >= 1, 60)
        la.kill("robot", 2)
        report = la.finish(watch=True)
    finally:
        la.shutdown()
    ms = report["mission"]
    print(f"\n[fault result] {report.get('faults')} completed={ms['completed']} rescued={ms['victims_rescued']}/"
          f"{ms['victims_total']} plans={len(report['allocation']['plans'])} wall={ms['wall_s']}s")
    assert ms["completed"], (ms["victims_missed"], report["stop_reason"])
    assert len(report["allocation"]["plans"]) >= 2, "the lost robot's victims needed a new allocation"
    assert any(t["robot"] == 2 and t["why"] == "lost" for t in ms["taken_back"]), ms["taken_back"]
    assert all(2 not in p["robots"] for p in report["allocation"]["plans"][1:]), "a dead robot was planned"


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_killed_lead_ap_and_its_router_robots_fail_over(tmp_path, secure):
    """Edge topology: AP 0 is the lead and hosts the router robots 0 and 2 (home AP 0) are clients of.
    kill -9 takes the AP and its router at once: those robots' Zenoh clients reconnect to AP 1's router
    (their next endpoint), AP 1 takes over the lead and AP 0's group, and the mission completes. Secured
    (`bjot up --secure`, where each site's router is a process of its own and the AP its client): the site is
    lost, AP 0 and site 0's router killed together; every client logs in to site 1's TLS router with its own
    credentials, under its ACL."""
    if secure and shutil.which("openssl") is None:
        pytest.skip("openssl makes the run's CA")
    # The takeover comes ap_lost_s after the kill; the mission must still be running then, whatever the load.
    # Moves are paced by sleeps, so killing as soon as every robot has its plan leaves each robot its whole
    # walk (>= 100 moves in this world, >= 8 s at 80 ms/move) against 3 s + detection. (With 2 rescues done,
    # 30 ms/move and ap_lost_s=6 the robots often finished first and nothing was taken over.)
    la = launcher_for(tmp_path, "robot.step_delay_s=0.08", "ap_lost_s=3", secure=secure)
    assert la.topology == "edge" and (la.secure is not None) == secure
    try:
        la.open()
        assert la.wait_until(lambda: len(la.status) == 3 and all(s.allocation_version >= 1
                                                                 for s in la.status.values()), 60)
        if secure:  # site 0's router, a process of its own there, dies with its AP
            la.kill("router", 0)
        la.kill("ap", 0)  # the lead and its router: AP 1 must take over its robots and the lead role
        report = la.finish(watch=True)
    finally:
        la.shutdown()
    assert_complete_once(report)
    assert any(p["algorithm"] == "regroup" for p in report["allocation"]["plans"]), "AP 1 did not take over"
    # one entry per kill: the first is the router's (secured: site 0's router, then AP 0; plain: AP 0 with its router)
    assert [f["fault"] for f in report["failover"]] == (["kill router 0", "kill ap 0"] if secure else ["kill ap 0"])
    failover = report["failover"][0]
    moved = {(m["role"], m["id"]): m["reconnected_s"] for m in failover["failed_over"]}
    print(f"[failover] kill -9 ap 0 -> reconnected after (s): {moved}")
    # robots 0 and 2 had AP 0's router only; the scanner and the launcher dial AP 0 first
    assert {("robot", 0), ("robot", 2), ("scanner", 0), ("launcher", 0)} <= set(moved), failover
    assert ("robot", 1) not in moved, "robot 1's router (AP 1) never went away"
    assert all(0 <= s < 30 for s in moved.values()), moved


def test_star_router_restart_every_process_reconnects(tmp_path):
    la = launcher_for(tmp_path, topology="star")
    try:
        la.open()
        assert la.wait_until(lambda: len(la.rescued) >= 2, 60)
        la.restart_router(down_s=1.0)
        report = la.finish(watch=True)
    finally:
        la.shutdown()
    assert_complete_once(report)
    assert all(p["reported"] for p in report["processes"])


def test_ten_second_outages_on_every_wireless_link(tmp_path):
    # Windows count from the shared clock origin, set before any process starts. On a loaded machine the roles
    # took more than 13 s to start, so a single [3, 13) window passed before anyone sent a byte. A 10 s outage in
    # every 15 s instead: any 5 s of the mission overlaps one, however late it starts.
    windows = [[3.0 + 15.0 * k, 13.0 + 15.0 * k] for k in range(9)]
    la = launcher_for(tmp_path, f"links.wireless.outages.schedule={windows}")
    try:
        la.open()
        report = la.finish(watch=True)
    finally:
        la.shutdown()
    assert_complete_once(report)
    assert report["bytes"]["by_link"]["wireless"]["dropped_by_reason"]["outage"] > 0


def test_a_mission_that_cannot_progress_ends_as_stalled_with_its_report(tmp_path):
    # Robots that take 3 s per move rescue nothing within stall_s: the mission must end, not run on.
    la = launcher_for(tmp_path, "robot.step_delay_s=3.0", "stall_s=12", "timeout_s=120")
    report = la.run()
    reason = report["stop_reason"]
    assert reason.startswith("stalled: no rescue for"), reason
    assert "victims left [" in reason and "robot 0 " in reason, reason
    assert report["mission"]["wall_s"] < 60
    assert (tmp_path / "run" / "report.json").exists()
