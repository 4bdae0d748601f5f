"""Live forgeries (issue 15, item 5): benchmarks/forgery_harness.py plays the attacker with a plain Zenoh client
against real missions (3 robots, 1 AP, 8 victims): on a plain router every well-formed forgery is refused by
the roles and counted, and a stop on the stop key (which anyone may send there) ends the mission loudly at
once; on a secured router (`bjot up --secure`) an outsider cannot connect, and real credentials can do no more
than their keys allow. Every mission that was not stopped completes correctly; no role crashes."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import forgery_harness  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # whole missions


def _check_completed(phase: dict, victims: int = 8) -> None:
    assert phase["completed"] and phase["victims_rescued"] == phase["victims_total"] == victims, phase
    assert phase["anomalies"] == [] and phase["role_crashes"] == 0, phase
    assert phase["state_file_victims"] == list(range(victims)), phase["state_files"]  # the robots' own records
    tried = [a for a in phase["attacks"] if "messages_read" not in a]
    obeyed = [a for a in tried if not a["outcome"].startswith(("refused", "dropped", "ignored"))]
    assert tried and not obeyed, obeyed  # only the attacks that got through: the whole list hides which one
    _check_ap_loop(phase)


def _check_ap_loop(phase: dict) -> None:
    """Issue 24: no AP loop stall over 1 s, as each AP measured its own loop (common/loop_timing.py). Asserted on the
    loop's own part of each gap (the wall gap less the time its thread waited on the run queue): what work or a wait
    on the loop, and so an attack, can cause; the wall gap (reported) also holds the load of a busy machine. Honest
    and attacked runs measure 0.05-0.15 s. The lead's further training runs on a thread of its own (edge/further.py;
    on the loop it had stalled it 6-11 s on the 16-victim phase)."""
    from common.loop_timing import STALL_MAX_S

    loops = phase["ap_loop"]
    assert loops and len(loops) == len(phase["ap_max_rss_mb"]), phase.get("ap_loop")
    for ap, loop in loops.items():
        assert loop["max_own_s"] < STALL_MAX_S and loop["own_over_1_s"] == 0, (ap, loop)


def test_plain_router_forgeries_are_refused_and_counted(tmp_path: Path) -> None:
    phase = forgery_harness.run_phase("plain", tmp_path)
    _check_completed(phase)
    refused = phase["refused"]
    assert refused["plan"]["version jump"] >= 1 and refused["plan"]["in this AP's name, never made by it"] == 1
    assert refused["tasks"]["ap id outside the mission"] == 1
    # The forged status is robot 1's latest one step on: refused for its claims, or, when robot 1 has walked on
    # by the time it lands, because its steps went back (which one depends on the robot's pace, not on the AP).
    assert sum(refused["status"].get(why, 0) for why in ("rescue claim off the robot's reported path",
                                                          "steps went back")) >= 1, refused["status"]
    assert refused["liveliness"]["id outside the mission"] >= 1
    assert phase["attacks"][0]["messages_read"] > 0  # a plain router hides nothing: the reason for --secure


def test_plain_router_foreign_stop_ends_the_mission_loudly(tmp_path: Path) -> None:
    phase = forgery_harness.run_phase("plain-stop", tmp_path)
    assert not phase["completed"] and phase["role_crashes"] == 0
    assert phase["stop_reason"] == "stopped by a stop this launcher did not send ('forged stop')"


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the per-run CA")
def test_secured_router_holds_against_real_credentials(tmp_path: Path) -> None:
    phase = forgery_harness.run_phase("secure", tmp_path)
    _check_completed(phase)
    by = {(a["attack"], a["as"]): a["outcome"] for a in phase["attacks"]}
    assert by[("connect without credentials or the CA", "outsider")] == "refused by the router (no session)"
    for attack in ("stop on the stop key", "stop on the control key", "liveliness token alive/ap/-1",
                   "plan on ap/0/plan", "tasks to robot 1 from robot 0"):
        assert by[(attack, "robot 0")].startswith("dropped by the router"), attack
    assert by[("stop on the stop key", "ap 0")].startswith("dropped by the router")
    assert by[("robot 0's own status 'I rescued all 8' (its latest, one step on)", "robot 0")] == \
        "refused by the roles, counted"
    assert phase["attacks"][0]["messages_read"] == 0  # robot 0's credentials read nothing with `**`


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the per-run CA")
@pytest.mark.parametrize("phase", ["insider-star", "insider-edge"])
def test_one_insiders_credentials_cannot_fake_or_poison_the_mission(tmp_path: Path, phase: str) -> None:
    """Issue 24: robot 0's own credentials (and, in the edge, AP 1's router user at AP 0's router) send steps
    2^32-1, 'I rescued all 8' at seq +400, a beyond_reach, metrics without fields, a model of weights 3.0 with a
    valid hash (signed with robot 0's own key), manifests that are not the CCQ network or declare 4 GB, a chunk of
    version 2^32-1; an AP's credentials declare the mission complete at once; in the edge AP 1's router user also
    publishes models for robot 2, races forged chunks against robot 2's genuine ones and stops the mission. The
    mission completes for real, nothing is falsely credited, the poisoned models are quarantined or refused and
    said so, and only the launcher's signed stop, once the robots' own records hold every victim, ends it."""
    phase_out = forgery_harness.run_phase(phase, tmp_path)
    _check_completed(phase_out)
    refused = phase_out["refused"]
    assert refused["status"]["steps beyond the robot's top speed"] >= 1
    assert refused["status"]["sequence ahead of the robot's pace"] >= 1  # the lie at seq +400 is not taken
    assert refused["metrics"]["missing fields"] == 1
    assert refused["model"]["quarantined"] >= 1 and refused["model"]["tensors_mismatch"] >= 1
    assert refused["model"]["version_ahead"] >= 1
    # robot 0's own key signs its poisoned model: the signature passes, the weight check quarantines it
    failed = {f["robot"] for f in phase_out["models_failed"] if f["error"].startswith("quarantined")}
    assert failed == {0}, phase_out["models_failed"]
    if phase == "insider-edge":
        # AP 1's router user, which the mesh lets put on robot 2's keys, is not robot 2: its models for robot 2,
        # weights 3.0 or plausible ones (the reference negated, which the weight check would pass), unsigned or
        # signed with robot 0's key, are refused at the manifest and never rebuilt nor trained with
        assert refused["model"]["unsigned"] >= 1 and refused["model"]["bad_signature"] >= 1, refused["model"]
        forged = {(a["robot"], a["version"]) for a in phase_out["attacks"] if a.get("robot") == 2 and "race" not in a}
        assert len(forged) == 3 and not forged & {tuple(m) for m in phase_out["models_received"]}
        # and its stops (unsigned, signed with robot 0's key, a genuine one replayed from an hour ago) are refused
        # by every role, counted: the mission above completed for real
        control = refused["control"]
        assert control["unsigned stop"] >= 1 and control["stop signature invalid"] >= 1, control
        assert control["stop signed before this process started (a replay)"] >= 1, control
        assert "did not send" not in phase_out["stop_reason"]
        # it speaks for robot 2 (statuses claiming every victim, rescued events, then a mission_complete): without
        # robot 2's signature the APs and the launcher refuse them, so even the launcher's record of the statuses
        # (what decides without state files, `bjot collect`) holds none of them
        forged = [a for a in phase_out["attacks"] if a["attack"].startswith(("robot 2's status", "robot 2's 'rescued"))]
        assert len(forged) == 2 and all(not a.get("collect_record_forged") for a in forged), forged
        assert refused["status"]["unsigned"] >= 1 and refused["status"]["signature invalid"] >= 1, refused["status"]
        assert sum(refused["event"].get(why, 0) for why in ("unsigned", "signature invalid")) >= 1, refused["event"]
    # one AP's mission_complete, sent while victims were open, is refused: only the robots' records end it
    assert refused["control"]["mission_complete the robots' own records do not confirm"] >= 1, refused["control"]
    claims = [a for a in phase_out["attacks"] if a.get("completes")]
    assert not claims[0]["taken_as_complete"] and claims[0]["victims_open"], claims[0]
    assert all(not c["taken_as_complete"] for c in claims if c["victims_open"]), claims
    assert "(forged)" not in phase_out["stop_reason"]
    if phase == "insider-edge":
        # AP 1's router user raced forged chunks (valid CRC, finite weights) against every model of robot 2, and
        # answered repair queries with them: robot 2's genuine model was rebuilt exactly and trained with
        [race] = [a for a in phase_out["attacks"] if "race" in a]
        assert race["race"]["forged_chunks_put"] > 0 and race["outcome"] == "refused by the roles, counted", race
    if phase == "insider-edge":
        # least privilege (issue 24): each site's router is a process of its own and AP 1's own credentials are an
        # AP client's: its puts on robot 2's status and model keys and on the stop key never reach a reader (a
        # witness with the launcher's credentials at the same router), and `bjot/<m>/**` reads nothing
        ap_puts = [a for a in phase_out["attacks"] if "reached" in a]
        assert len(ap_puts) == 4 and all(a["witness_live"] and not a["reached"] for a in ap_puts), ap_puts
        [greedy_ap] = [a for a in phase_out["attacks"] if "messages_read" in a and a["as"] == "ap 1"]
        assert greedy_ap["messages_read"] == 0, greedy_ap
    if any(a["attack"].startswith("robot 0's beyond_reach") for a in phase_out["attacks"]):
        # refuted on the AP's own map; or, when robot 0 walked on between the status the attacker read and the event
        # (the robot's pace, not the AP), refused first by the trail check: either way no victim is given up on it
        assert sum(refused["event"].get(why, 0) for why in ("beyond_reach the AP's own map refutes",
                                                             "position unreachable from its last reports")) >= 1, \
            refused["event"]
    assert max(phase_out["ap_max_rss_mb"]) < 1024  # the 4 GB manifest allocated nothing
    _check_replays_and_floods(phase_out)


def _check_replays_and_floods(phase_out: dict) -> None:
    """Issue 24, second round: the robot's own signed reports replayed (its latest status, its first of the run, its
    first events, one signed an hour ago) are refused and counted, the launcher's record never goes back to one; a
    flood of mission_completes leaves the launcher holding a bounded number of claims and takes none early; the
    launcher's own checks confirm the 8 real rescues."""
    from app.completion import MAX_COUNTED, MAX_PENDING

    refused = phase_out["refused"]
    replays = [a for a in phase_out["attacks"] if a.get("replay")]
    assert len(replays) >= 3, [a["attack"] for a in phase_out["attacks"]]
    assert all(not a.get("record_went_back") and not a.get("record_took_it") for a in replays), replays
    assert refused["status"]["signed too long ago (a replay)"] >= 1, refused["status"]
    assert sum(refused["status"].get(why, 0) for why in ("replayed", "older than the last heard",
                                                          "from an earlier robot process")) >= 1, refused["status"]
    [flood] = [a for a in phase_out["attacks"] if "claims_held" in a]
    assert flood["claims_held"] <= MAX_PENDING + MAX_COUNTED, flood
    assert not (flood["taken_as_complete"] and flood["victims_open"]), flood
    assert phase_out["rescue_claims"]["confirmed"] == 8, phase_out["rescue_claims"]


def test_a_flood_of_new_robot_ids_and_forged_metrics_on_the_plain_edge(tmp_path: Path) -> None:
    phase = forgery_harness.run_phase("plain-flood", tmp_path)
    _check_completed(phase)
    assert phase["refused"]["status"]["robot id outside the mission"] >= 5000  # every AP and the launcher
    assert phase["refused"]["metrics"] == {"missing fields": 1, "role or id differs from its key": 1}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the per-run CA")
@pytest.mark.parametrize("phase", ["late-complete-star", "late-complete-edge"])
def test_one_aps_credentials_cannot_end_the_mission_after_the_last_rescue(tmp_path: Path, phase: str) -> None:
    """Issue 24 (`late_completes`): 2 APs, AP 0 the lead; once every victim is rescued and before the lead's own end,
    AP 1's own credentials claim the end (a) on AP 0's control key in AP 0's name, dropped by the router, and (b)
    on its own key, refused by the launcher (AP 1 is not the lead), counted. The mission ends at the lead's own
    claim, after its joint training."""
    for attempt in range(2):  # the window (the lead's model intake and training) is a fraction of a second to
        # seconds; where the lead's own claim came first the attack was not made: once more, on a fresh mission
        phase_out = forgery_harness.run_phase(phase, tmp_path / f"try{attempt}")
        _check_completed(phase_out)
        rows = {a["attack"][:3]: a for a in phase_out["attacks"]}
        if not rows["(b)"]["lead_claim_first"]:
            break
    # sent in the window: every victim in the robots' state files, the lead's own claim not yet heard
    assert not rows["(b)"]["lead_claim_first"], rows["(b)"]
    assert not any(a["late_complete_taken"] for a in rows.values()), rows
    assert rows["(a)"]["witness_live"] and not rows["(a)"]["reached"], rows["(a)"]
    assert phase_out["refused"]["control"]["mission_complete from an AP that is not the lead"] >= 1
    assert rows["(b)"]["ended_by"] == "ap 0: all victims rescued", rows["(b)"]
    assert phase_out["stop_reason"] == "mission complete: all victims rescued"
    assert phase_out["models_used"] == [0, 1, 2]


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the per-run CA")
def test_an_insiders_expedition_claims_keep_no_robot_waiting_past_the_bound(tmp_path: Path) -> None:
    """Issue 24: robot 0's knowledge key claims a commitment (the `expedition` field) to every station for the whole
    mission, first to the station another robot has just set out for, re-sent every 0.1 s. On a rooms map where the
    far stations are reached only by expeditions (secured star, 4 robots, 16 victims), every robot at its point of
    no return may wait for it, but believes robot 0's commitments at most `COMMIT_MARGIN` times a committed
    expedition's plausible length per station (then none of robot 0's again), and waits at most `MAX_WAIT_STEPS` per
    station: the mission completes for real, every victim in the robots' own state files."""
    from robot.expedition import COMMIT_CLAIM_TTL_S, COMMIT_MARGIN, MAX_WAIT_STEPS, plausible_commit_s

    phase = forgery_harness.run_phase("insider-expedition", tmp_path)
    _check_completed(phase, victims=16)
    [claims] = [a for a in phase["attacks"] if "expedition_claims" in a]
    stations = claims["stations"]
    believed = stations * (COMMIT_MARGIN * plausible_commit_s(0.005) + COMMIT_CLAIM_TTL_S)
    for rid, robot in claims["expedition_claims"].items():
        assert robot["expedition_wait_steps"] <= stations * MAX_WAIT_STEPS, (rid, robot)
        assert robot["expedition_claims_believed_s"] <= believed, (rid, robot)
        assert set(robot["expedition_claims_disbelieved"]) <= {0}, (rid, robot)  # never an honest robot
