"""A secured mission's mission_complete is a claim (issue 24): the launcher ends the mission only once the robots'
own records (their state files, else their statuses) hold every victim when it comes. Pure logic."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.completion import GRACE_S, UNCONFIRMED, CompletionCheck, confirmed_rescues
from common import wire
from common.config import load_config
from common.run_folder import robot_state_path
from common.state import RobotState


def _cfg(tmp_path: Path | None):  # noqa: ANN202
    over = ["robots=2", "victims=4", "mission='c1'"]
    if tmp_path is not None:
        over.append(f"output_dir='{tmp_path}'")
    return load_config(overrides=over)


def _complete(seq: int, sender: int = 0) -> wire.ControlMessage:
    return wire.ControlMessage("mission_complete", 4, 4, "all rescued", "ap", sender, seq)


def _status(rid: int, rescued: list[int]) -> wire.StatusMessage:
    return wire.StatusMessage(robot_id=rid, seq=1, x=0, y=0, battery=50.0, state="idle", task_index=0,
                              allocation_version=1, steps=10, energy_used=1.0,
                              rescued=np.array(rescued, dtype=np.uint16))


def _save(tmp_path: Path, rid: int, rescued: list[int]) -> None:
    RobotState(position=(0, 0), battery=50.0, steps=10, distance=10.0, energy_used=1.0,
               rescued=rescued).save(robot_state_path(tmp_path, rid))


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_claim_the_state_files_lack_is_refused_counted_once_and_forgotten(tmp_path: Path) -> None:
    cfg, refused, clock = _cfg(tmp_path), [], _Clock()
    # statuses (forgeable on the edge's mesh) claim every victim; the state files, the robots' own, do not
    status = {0: _status(0, [0, 1, 2, 3])}
    _save(tmp_path, 0, [0])
    _save(tmp_path, 1, [])
    check = CompletionCheck(cfg, status, lambda reason, detail: refused.append(reason), clock)
    forged = _complete(1, sender=1)
    assert check.claim(forged) is None
    check.poll()
    assert refused == [] and check.missing() == [1, 2, 3]  # not counted yet: a genuine claim may be a moment early
    clock.t += GRACE_S
    assert check.claim(forged) is None  # the same message again: refused
    check.poll()
    check.poll()
    assert refused == [UNCONFIRMED]  # counted once
    _save(tmp_path, 1, [1, 2, 3])  # the robots really rescued the rest: the forgery is not taken on its own
    genuine = _complete(2)
    assert check.claim(genuine) is genuine and refused == [UNCONFIRMED]


def test_a_genuine_claim_a_moment_early_is_taken_at_its_repeat_and_never_counted() -> None:
    cfg, refused, clock = _cfg(None), [], _Clock()
    status = {0: _status(0, [0, 1]), 1: _status(1, [2])}  # robot 1's last status lags its rescue of victim 3
    check = CompletionCheck(cfg, status, lambda reason, detail: refused.append(reason), clock)
    lead = _complete(7)
    assert check.claim(lead) is None
    status[1] = _status(1, [2, 3])
    clock.t += 1.0
    assert check.claim(lead) is lead  # the lead's repeat (same seq)
    clock.t += GRACE_S
    check.poll()
    assert refused == []


def test_without_state_files_the_robots_statuses_are_the_record() -> None:
    cfg = _cfg(None)
    status = {0: _status(0, [0, 1]), 1: _status(1, [2])}
    assert confirmed_rescues(cfg, status) == {0, 1, 2}
    check = CompletionCheck(cfg, status, lambda reason, detail: None)
    assert check.claim(_complete(1)) is None
    status[1] = _status(1, [2, 3, 9])  # 9: out of the mission's range, ignored
    assert check.claim(_complete(1)) is not None  # the lead's repeat, once the record caught up


def test_a_state_file_wins_over_the_robots_status(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    _save(tmp_path, 0, [0])
    # robot 0's file exists: its status (a forgery could claim anything there) is not read; robot 1 has none yet
    status = {0: _status(0, [0, 1, 2, 3]), 1: _status(1, [3])}
    assert confirmed_rescues(cfg, status) == {0, 3}


def test_a_claim_never_taken_is_counted_when_the_mission_ends() -> None:
    cfg, refused = _cfg(None), []
    check = CompletionCheck(cfg, {}, lambda reason, detail: refused.append(reason), _Clock())
    assert check.claim(_complete(1, sender=1)) is None
    check.poll()
    assert refused == []
    check.poll(settle=True)  # before GRACE_S: the mission ended (a short one)
    assert refused == [UNCONFIRMED]
