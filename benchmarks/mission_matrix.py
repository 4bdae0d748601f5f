"""Mission matrix: whole missions (real router, scanner, APs and robots as processes) over seeds x conditions x
sizes, one at a time; prints a markdown table and writes matrix.json and matrix.csv. Outside CI (a short slice
runs in tests/test_mission_matrix.py).

    .venv/bin/python benchmarks/mission_matrix.py                                   # every condition, seed 1, all sizes
    .venv/bin/python benchmarks/mission_matrix.py --sizes small --seeds 1 \\
        --conditions default,kill_robot_early --set allocation.algorithm=greedy
    .venv/bin/python benchmarks/mission_matrix.py --seeds 3 --sizes small,default --timeout 300
    .venv/bin/python benchmarks/mission_matrix.py --maps generated,public --sizes small --seeds 1,2 \
        --conditions default,kill_robot_early                  # the map-kind axis: the public benchmark maps too

Maps (`--maps`, comma-separated; default `generated`): `generated` (the mission's own generator), `public` (every
public benchmark map in benchmarks/maps/, `common.maps.benchmark_maps()`), `public:KIND` (those of one kind: maze,
room, warehouse, random, empty, game, city), a map's name there, or a path to any map file bjot reads; `NAME@X:Y:W:H`
runs a crop of it (`world.crop`).

Conditions (each builds config overrides and/or drives a fault through `Launcher` while the mission runs):
default, loss20 (Bernoulli 20 % on the wireless link), bursts (Gilbert-Elliott on the wireless link),
outage10 (a 10 s wireless outage mid-mission), kill_robot_early (kill -9 robot 0 as soon as it first reports,
never restarted), kill_robot_mid_restart / kill_robot_mid (kill -9 a busy robot after a few rescues, restarted
2 s later / never), kill_lead_ap (kill -9 AP 0, the lead, after a few rescues), contention (two CPU-burning
processes for the whole mission).
Radio conditions, under `bjot up --netns` (needs root; `app.launcher.run_mission_netns`: every role in its own
network namespace, tc tbf on the veths, TCP under Zenoh): tbf250 / tbf100 (each robot a private radio of 250 /
100 kbit/s), cell1M (the whole fleet in one AP cell of 1 Mbit/s, shared in each direction:
`links.wireless.cell_kbps=1000`, `aps=1`), cell1M_loss10 (the same, plus 10 % Bernoulli loss in the emulator).

A victim is *lost* when it was not rescued and not given up with a proof the true map confirms (report.json
`mission.victims_lost`; a report without it: `mission.victims_missed` with no AP reason). A victim given up with
a valid proof is a failure too when the fleet rescued fewer victims than it could have together from the start
(`mission.victims_lost_by_fleet`: the joint optimum `mission.victims_achievable_at_start` on the true map, each robot
serving the tether component of its first charge, less the rescued): the fleet made them unreachable. The per-victim
count (`mission.victims_given_up_reachable`, some robot alone could) is shown but does not fail a mission: no fleet
reaches all of it at once. A robot out of energy fails a mission too. Exit code 1 when any mission failed so, stalled
(`stop_reason` mentions "stalled"), or raised.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.launcher import Launcher, prepare_launcher, run_mission_netns  # noqa: E402
from common.config import MissionConfig, load_config  # noqa: E402
from common.errors import BjotError  # noqa: E402
from common.maps import benchmark_kind  # noqa: E402
from common.run_folder import robot_state_path  # noqa: E402
from common.state import RobotState  # noqa: E402
from common.wire import WireError  # noqa: E402
from common.world import MAX_VICTIM_STATION_DISTANCE, build_world, distance_field  # noqa: E402

#: name -> overrides; every size runs 2 APs so kill_lead_ap has an AP to take over.
SIZES: dict[str, list[str]] = {
    "small": ["robots=4", "victims=16", "aps=2"],
    "default": ["robots=6", "victims=48", "aps=2"],
    "large": ["robots=8", "victims=120", "aps=2"],
}
#: The AP's reason for a victim it did not give up (app/report.py build_report).
NOT_GIVEN_UP = "not rescued when the mission stopped"
FALLBACK_OUTAGE = (15.0, 25.0)
OUTAGE_S = 10.0
ORIGIN_AFTER_START_S = 1.0  # prepare_launcher puts the clock origin 1 s ahead; open() follows at once
RESTART_AFTER_S = 2.0
MAX_REASON_CHARS = 250  # ControlMessage.reason takes at most 256 characters


@dataclass(frozen=True)
class MapChoice:
    """One value of the map axis: its name in the matrix, its kind, and the config overrides that select it."""

    name: str
    kind: str
    overrides: tuple[str, ...] = ()


GENERATED = MapChoice("generated", "generated")


def parse_maps(text: str | None) -> list[MapChoice]:
    """`--maps`: 'generated', 'public', 'public:KIND', a public map's name, or a path to a map file; a name or path
    followed by `@X:Y:W:H` is that crop of the map (`world.crop`), e.g. `den520d@40:40:96:96`."""
    if not text:
        return [GENERATED]
    out: list[MapChoice] = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        if "@" in item:
            base, _, crop = item.partition("@")
            parts = crop.split(":")
            if len(parts) != 4 or not all(p.isdigit() for p in parts):
                raise SystemExit(f"map {item!r}: a crop is @X:Y:W:H with four whole numbers")
            for m in parse_maps(base):
                out.append(MapChoice(f"{m.name}@{crop}", m.kind, (*m.overrides, f"world.crop=[{','.join(parts)}]")))
            continue
        if item == "generated":
            out.append(GENERATED)
            continue
        if item == "public" or item.startswith("public:") or not Path(item).exists():
            public = _public_maps()
            kind = item.partition(":")[2] if item.startswith("public:") else None
            chosen = [m for m in public if (item == "public" or (kind and m.kind == kind) or m.name == item)]
            if not chosen:
                known = ", ".join(sorted({m.kind for m in public} | {m.name for m in public}))
                raise SystemExit(f"unknown map {item!r} (not a file; public maps and kinds: {known})")
            out.extend(chosen)
            continue
        path = Path(item)
        # A user's own copy of a benchmark map (or one named like one) keeps its kind in the by-kind tables.
        kind = benchmark_kind(path.stem)
        out.append(MapChoice(path.stem, "file" if kind == "other" else kind, (f"world.map={path.resolve()}",)))
    return list(dict.fromkeys(out))


def _public_maps() -> list[MapChoice]:
    from common.maps import benchmark_maps

    return [MapChoice(name, kind, (f"world.map={path}",)) for name, kind, path in benchmark_maps()]


def few_rescues(victims: int) -> int:
    """'A few rescues' before a mid-mission fault: 3, more on big missions so the fault lands after the start."""
    return max(3, victims // 10)


# --------------------------------------------------------------------------- one mission's view


@dataclass
class Observer:
    """Times (s from Launcher.started, which includes process start-up) seen while the script follows a mission.

    report.json carries no timestamps, so they are measured here from the launcher's view: the robots' status
    (every status_period_s) and rescue events (at once); each is late by at most one status period.
    """

    first_report_s: float | None = None
    first_tasks_s: float | None = None  # first status showing an allocation version (tasks received)
    first_move_s: float | None = None  # first status with steps > 0, or the first rescue if that came first
    complete_s: float | None = None  # the AP's mission_complete

    def poll(self, la: Launcher) -> None:
        t = round(time.monotonic() - la.started, 2)
        statuses = list(la.status.values())
        if self.first_report_s is None and statuses:
            self.first_report_s = t
        if self.first_tasks_s is None and any(s.allocation_version >= 0 for s in statuses):
            self.first_tasks_s = t
        if self.first_move_s is None and (la.rescued or any(s.steps > 0 for s in statuses)):
            self.first_move_s = t
        if self.complete_s is None and la.complete is not None:
            self.complete_s = t


@dataclass
class Mission:
    """What a condition's driver gets: the launcher, the observer, and a place for notes."""

    la: Launcher
    cfg: MissionConfig
    observer: Observer = field(default_factory=Observer)
    notes: dict[str, Any] = field(default_factory=dict)

    def remaining_s(self) -> float:
        return max(0.0, self.la.started + self.cfg.timeout_s - time.monotonic())

    def over(self) -> bool:
        """The mission ended on its own: complete, every robot or every AP gone, or the router gone (for good)."""
        la = self.la
        router_gone = la.router is not None and la.router.proc.poll() is not None and not la.router_restarting
        return la.complete is not None or router_gone or self.all_exited("robot") or self.all_exited("ap")

    def all_exited(self, role: str) -> bool:
        procs = [c.proc for c in self.la.children if c.role == role]
        return bool(procs) and all(p.poll() is not None for p in procs)

    def wait(self, condition: Callable[[], bool], timeout: float | None = None) -> bool:
        """`Launcher.wait_until`, observing every status on the way; gives up when the mission is over."""
        def check() -> bool:
            self.observer.poll(self.la)
            return condition() or self.over()

        limit = self.remaining_s() if timeout is None else min(timeout, self.remaining_s())
        return self.la.wait_until(check, limit) and condition()

    def hold(self, seconds: float) -> None:
        """Keep following the mission for a fixed time (the 2 s between a kill and its restart)."""
        end = time.monotonic() + seconds
        self.la.wait_until(lambda: self.observer.poll(self.la) or time.monotonic() >= end, seconds + 1.0)

    def busy_robot(self, prefer: int = 1) -> int:
        """A robot still walking its tasks (prefer `prefer`), so killing it leaves work to re-allocate."""
        order = [(prefer + k) % self.cfg.robots for k in range(self.cfg.robots)]
        alive = {c.id for c in self.la.children if c.role == "robot" and c.proc.poll() is None}
        for rid in order:
            st = self.la.status.get(rid)
            if rid in alive and st is not None and st.state.name not in ("done", "out_of_energy", "idle"):
                return rid
        return next((r for r in order if r in alive), prefer % self.cfg.robots)


# --------------------------------------------------------------------------- conditions


@dataclass
class Context:
    """Matrix-wide state a condition may use: the default run's timing per (size, seed) calibrates outage10."""

    calibration: dict[tuple[str, str, int], dict[str, float]] = field(default_factory=dict)
    map_name: str = GENERATED.name  # the map of the mission being configured


@dataclass(frozen=True)
class Condition:
    name: str
    summary: str
    overrides: Callable[[str, int, Context], list[str]] = lambda size, seed, ctx: []
    drive: Callable[[Mission], None] | None = None
    background: Callable[[], list[subprocess.Popen]] | None = None
    netns: bool = False  # run under `bjot up --netns` (kernel tbf radios), not on the application emulator alone


def _radio(kbps: float) -> Callable[[str, int, Context], list[str]]:
    """A private radio of `kbps` per robot (under --netns, tc tbf on each robot's veth, both directions)."""
    return lambda size, seed, ctx: [f"links.wireless.bandwidth_kbps={kbps:g}"]


def _cell(kbps: float, loss: float = 0.0) -> Callable[[str, int, Context], list[str]]:
    """The whole fleet in one AP cell of `kbps`, shared in each direction (under --netns, the robots' veths on
    the cell's bridge, one tbf per direction on its link to the AP); `loss` Bernoulli in the emulator on top.
    One AP, so that every robot of the size shares the one cell (the issue's "6 robots sharing 1 Mbit/s")."""
    def overrides(size: str, seed: int, ctx: Context) -> list[str]:
        out = ["aps=1", f"links.wireless.cell_kbps={kbps:g}"]
        return out + ([f"links.wireless.loss.p={loss:g}"] if loss > 0 else [])

    return overrides


def _outage_overrides(size: str, seed: int, ctx: Context) -> list[str]:
    """A 10 s outage that starts a quarter into the default run's active phase (first move to complete), and
    at least 0.5 s after its first move, so that robots have their tasks when the radio goes.

    The schedule is fixed before any process starts and counts from the shared clock origin, about 1 s after
    Launcher.started; without a default run of the same size and seed to calibrate on, [15, 25) s.
    """
    cal = ctx.calibration.get((ctx.map_name, size, seed))
    if cal:
        active = cal["complete_s"] - cal["first_move_s"]
        start = max(0.5, round(cal["first_move_s"] - ORIGIN_AFTER_START_S + max(0.5, 0.25 * active), 1))
    else:
        start = FALLBACK_OUTAGE[0]
    return [f"links.wireless.outages.schedule=[[{start}, {start + OUTAGE_S}]]"]


def _state_files(m: Mission) -> dict[int, dict[str, Any]]:
    """The robots' body state files (RUN_DIR/state/robot-N.json), saved before every event they publish: what
    they had rescued, even where the launcher has not heard it yet."""
    out = {}
    for rid in range(m.cfg.robots):
        try:
            out[rid] = RobotState.load(robot_state_path(m.la.run_dir, rid)).model_dump()
        except (OSError, ValueError):  # not written yet, or caught mid-replace
            continue
    return out


def _kill_robot_early(m: Mission) -> None:
    # Right after the launcher has every robot's first status: the APs, on the same router, have robot 0's too
    # (killed sooner, say on its state file, the AP never hears of it and waits join_timeout_s instead), and
    # the first plan is at most being sent, so robot 0 has rescued nothing (rescued_at_kill says).
    if not m.wait(lambda: len(m.la.status) == m.cfg.robots):
        m.notes["fault_missed"] = f"only robots {sorted(m.la.status)} reported"
        return
    m.la.kill("robot", 0)
    states = _state_files(m)
    m.notes["killed_before_first_tasks"] = not any(s.allocation_version >= 0 for s in m.la.status.values())
    m.notes["rescued_at_kill"] = len(m.la.rescued | {int(v) for st in states.values() for v in st["rescued"]})


def _after_a_few_rescues(m: Mission) -> bool:
    n = few_rescues(m.cfg.victims)
    if m.wait(lambda: len(m.la.rescued) >= n):
        m.notes["rescued_at_kill"] = len(m.la.rescued)
        return True
    m.notes["fault_missed"] = f"fewer than {n} rescues before the mission ended"
    return False


def _kill_robot_mid(restart: bool) -> Callable[[Mission], None]:
    def drive(m: Mission) -> None:
        if not _after_a_few_rescues(m):
            return
        rid = m.busy_robot()
        m.la.kill("robot", rid)
        if restart:
            m.hold(RESTART_AFTER_S)
            m.la.restart("robot", rid)

    return drive


def _kill_lead_ap(m: Mission) -> None:
    if _after_a_few_rescues(m):
        m.la.kill("ap", 0)


def _cpu_burners() -> list[subprocess.Popen]:
    # Two busy loops: on a 2-core machine every role then competes with them for CPU.
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL) for _ in range(2)]


CONDITIONS: dict[str, Condition] = {c.name: c for c in (
    Condition("default", "no fault"),
    Condition("loss20", "Bernoulli 20 % loss on the wireless link",
              lambda size, seed, ctx: ["links.wireless.loss.p=0.2"]),
    Condition("bursts", "Gilbert-Elliott wireless loss: p_gb 0.05, p_bg 0.3, loss in bad 0.8",
              lambda size, seed, ctx: ['links.wireless.loss.model="gilbert_elliott"',
                                       "links.wireless.loss.p_good_to_bad=0.05",
                                       "links.wireless.loss.p_bad_to_good=0.3", "links.wireless.loss.loss_bad=0.8"]),
    Condition("outage10", "a 10 s outage on every wireless link, mid-mission", _outage_overrides),
    Condition("kill_robot_early", "kill -9 robot 0 when it first reports, never restarted", drive=_kill_robot_early),
    Condition("kill_robot_mid_restart", "kill -9 a busy robot after a few rescues, restarted 2 s later",
              drive=_kill_robot_mid(restart=True)),
    Condition("kill_robot_mid", "kill -9 a busy robot after a few rescues, never restarted",
              drive=_kill_robot_mid(restart=False)),
    Condition("kill_lead_ap", "kill -9 AP 0 (the lead) after a few rescues", drive=_kill_lead_ap),
    Condition("contention", "two CPU-burning processes for the whole mission", background=_cpu_burners),
    Condition("tbf250", "--netns: a private 250 kbit/s radio per robot (tc tbf)", _radio(250), netns=True),
    Condition("tbf100", "--netns: a private 100 kbit/s radio per robot (tc tbf)", _radio(100), netns=True),
    Condition("cell1M", "--netns: every robot in one AP cell sharing 1 Mbit/s per direction", _cell(1000),
              netns=True),
    Condition("cell1M_loss10", "--netns: one 1 Mbit/s cell, plus 10 % loss in the emulator", _cell(1000, 0.1),
              netns=True),
)}


# --------------------------------------------------------------------------- running


@contextmanager
def _background(cond: Condition) -> Iterator[list[subprocess.Popen]]:
    procs = cond.background() if cond.background else []
    try:
        yield procs
    finally:
        for p in procs:  # our own children, by their handle
            p.kill()
            p.wait(timeout=10)


def mission_config(size: str, condition: str, seed: int, extra: list[str], timeout_s: float,
                   ctx: Context | None = None, map_choice: MapChoice = GENERATED) -> MissionConfig:
    """The mission's config: the size, the map, the seed, the condition's overrides, then the caller's --set."""
    ctx = ctx or Context()
    cond = CONDITIONS[condition]
    return load_config(overrides=[*SIZES[size], *map_choice.overrides, f"seed={seed}", f"timeout_s={timeout_s}",
                                  f"mission=mm-{size}-{condition}-s{seed}".replace("_", "-"),
                                  *cond.overrides(size, seed, ctx), *extra])


def finish_long_reason_safe(la: Launcher, m: Mission) -> dict[str, Any]:
    """`la.finish(watch=True)`; when the stop reason is too long for the stop ControlMessage (the launcher's
    'stalled: ...' names every robot, over 256 characters with 4 robots), cut it and collect again, keeping
    the whole reason in the notes: a stall must be reported as a stall, not as an error."""
    try:
        return la.finish(watch=True)
    except WireError:
        full = la.stop_reason
        if len(full) <= MAX_REASON_CHARS:
            raise
        m.notes["stop_reason_full"] = full
        m.notes["workaround"] = f"stop reason of {len(full)} characters cut to {MAX_REASON_CHARS} for the stop message"
        la.stop_reason = full[: MAX_REASON_CHARS - 3] + "..."
        return la.finish(watch=False)


def clear_run_dir(run_dir: Path) -> None:
    """Remove an earlier run of the same mission: its robots' state files would make the new robots *resume*
    (position, battery, rescues) instead of starting fresh."""
    if not run_dir.exists():
        return
    if not (run_dir / "config.json").exists() and any(run_dir.iterdir()):
        raise BjotError(f"{run_dir} exists and is not a run folder; not removing it")
    shutil.rmtree(run_dir)


def run_one(size: str, condition: str, seed: int, out: Path, extra: list[str] | None = None,
            timeout_s: float = 300.0, ctx: Context | None = None, map_choice: MapChoice = GENERATED) -> dict[str, Any]:
    """Run one mission under `condition` and return its matrix row (also when the mission failed)."""
    ctx = ctx or Context()
    cond = CONDITIONS[condition]
    where = "" if map_choice == GENERATED else f"{map_choice.name}-"
    run_dir = out / "runs" / f"{where}{size}-{condition}-s{seed}"
    base = {"map": map_choice.name, "map_kind": map_choice.kind, "size": size, "condition": condition, "seed": seed,
            "run_dir": str(run_dir)}
    t0 = time.monotonic()
    try:
        clear_run_dir(run_dir)
        cfg = mission_config(size, condition, seed, list(extra or []), timeout_s, ctx, map_choice)
        la, m, report, origin_s = (_run_netns if cond.netns else _run_local)(cfg, run_dir, cond)
    except Exception as e:  # a mission that raised is a row too, never a silent gap in the matrix
        return {**base, "error": f"{type(e).__name__}: {e}", "ok": False, "run_s": round(time.monotonic() - t0, 1)}
    row = {**base, **summarise(report, build_world(la.cfg)), "first_report_s": m.observer.first_report_s,
           "first_tasks_s": m.observer.first_tasks_s, "first_move_s": m.observer.first_move_s,
           "complete_s": m.observer.complete_s, "fault_notes": m.notes, "run_s": round(time.monotonic() - t0, 1)}
    if cond.netns:
        row["netns"] = netns_summary(report)
    if condition == "outage10" and la.cfg.links["wireless"].outages.schedule:
        schedule = la.cfg.links["wireless"].outages.schedule
        row["outage_schedule"] = [list(w) for w in schedule]
        # The window on the launcher's clock: did it fall after the first move, with the mission still going?
        window = [round(schedule[0][0] + origin_s, 2), round(schedule[0][1] + origin_s, 2)]
        m.notes["outage_window_s"] = window
        m.notes["outage_after_first_move"] = row["first_move_s"] is not None and window[0] > row["first_move_s"]
        m.notes["outage_before_complete"] = row["complete_s"] is None or window[0] < row["complete_s"]
    if condition == "default" and None not in (row["first_move_s"], row["complete_s"]):
        ctx.calibration[(map_choice.name, size, seed)] = {"first_move_s": row["first_move_s"],
                                                          "complete_s": row["complete_s"]}
    if "stop_reason_full" in m.notes:
        row["stop_reason"] = m.notes["stop_reason_full"]
    row["ok"] = row_ok(row)
    return row


def _run_local(cfg: MissionConfig, run_dir: Path, cond: Condition) -> tuple[Launcher, Mission, dict[str, Any], float]:
    """One mission on this host's namespace (the application emulator shapes every link): the launcher, what
    was observed, the report, and the clock origin on the launcher's clock."""
    la = prepare_launcher(cfg, run_dir)
    m = Mission(la, la.cfg)
    with _background(cond):
        try:
            la.open()
            origin_s = la.cfg.clock_origin_unix - time.time() + (time.monotonic() - la.started)
            if cond.drive:
                cond.drive(m)
            # Follow to the end here (report.json has no times); the launcher's watch then sets stop_reason.
            m.wait(lambda: m.la.complete is not None)
            if la.complete is None and m.all_exited("ap"):
                # The launcher's own watch would wait out the timeout: nothing can plan or complete now.
                la.stop_reason = "every AP exited"
                report = la.finish(watch=False)
            else:
                report = finish_long_reason_safe(la, m)
        finally:
            la.shutdown()
    return la, m, report, origin_s


def _run_netns(cfg: MissionConfig, run_dir: Path, cond: Condition) -> tuple[Launcher, Mission, dict[str, Any], float]:
    """One mission under `bjot up --netns` (`run_mission_netns`, which raises NetnsError without root): the
    condition's driver and the matrix's follow-up run in its `drive` hook, once every process runs."""
    held: list[Mission] = []

    def drive(la: Launcher) -> None:
        m = Mission(la, la.cfg)
        held.append(m)
        if cond.drive:
            cond.drive(m)
        m.wait(lambda: m.la.complete is not None)

    with _background(cond):
        report = run_mission_netns(cfg, run_dir, quiet=True, drive=drive)
    if not held:
        raise BjotError("--netns mission ended before its processes ran")
    m = held[0]
    return m.la, m, report, 0.0


def netns_summary(report: dict[str, Any]) -> dict[str, Any]:
    """What the kernel links carried (report.json `netns`): the rates tbf enforced, each robot radio's bytes
    and drops, and per cell what the shared channel carried."""
    section = report.get("netns") or {}
    links = section.get("links", {})
    radios = {name: {k: c.get(k) for k in ("tx_bytes", "rx_bytes", "tx_dropped", "router_tx_dropped", "up_rate_kbit",
                                           "down_rate_kbit") if k in c}
              for name, c in sorted(links.items()) if c.get("role") == "robot"}
    return {"kernel_links": section.get("kernel_links", {}), "robot_links": radios,
            "cells": section.get("cells", {}),
            # the radio checks: each model's chunks, lost and filled
            "models": [{k: m.get(k) for k in ("robot", "version", "bytes", "chunks", "lost", "filled")}
                       for m in report.get("models", [])],
            # plan, tasks and control as offered (report.json bytes.by_type): how often the small messages went
            "small": {t: report.get("bytes", {}).get("by_type", {}).get(t, {}).get("messages")
                      for t in ("plan", "tasks", "control")}}


def row_ok(row: dict[str, Any]) -> bool:
    """The mission's promise: no victim lost, at least as many rescued as the fleet as it started could rescue
    together (`victims_lost_by_fleet`, the joint optimum on the true map), no robot out of energy, no stall.
    A report without the joint optimum (older runs) falls back on the per-victim count
    (`given_up_reachable_at_start`), which is otherwise information only: it counts outcomes no fleet reaches at
    once (docs/energy.md)."""
    by_fleet = row.get("victims_lost_by_fleet")
    lost_by_fleet = row["given_up_reachable_at_start"] if by_fleet is None else by_fleet
    return not (row["victims_lost"] or lost_by_fleet or row["robots_out_of_energy"] or row["stalled"])


def _refuted(world: Any, victims: list[int]) -> list[int]:
    """Given-up victims the true map shows rescuable: within a battery's reach of a station (the world's rule)."""
    if not victims:
        return []
    reach = distance_field(world.grid, [tuple(map(int, s)) for s in world.stations],
                           corner_cutting=world.corner_cutting)
    xy = [(int(world.victims[v][0]), int(world.victims[v][1])) for v in victims]
    return [v for v, (x, y) in zip(victims, xy, strict=True) if reach[y, x] <= MAX_VICTIM_STATION_DISTANCE]


def summarise(report: dict[str, Any], world: Any) -> dict[str, Any]:
    """One matrix row from report.json (app/report.py build_report)."""
    ms, al, paths = report["mission"], report["allocation"], report["paths"]
    n = ms["victims_total"]
    missed = {int(v): why for v, why in ms.get("victims_missed", {}).items()}
    if isinstance(ms.get("given_up"), dict):  # report.py's mission_outcome: reason, proof, true-map check
        given_up = {int(v): g.get("reason") if isinstance(g, dict) else g for v, g in ms["given_up"].items()}
        proofs = {str(v): g.get("proof") for v, g in ms["given_up"].items() if isinstance(g, dict)}
        refuted = sorted(int(v) for v, g in ms["given_up"].items() if isinstance(g, dict) and g.get("refuted"))
    else:
        given_up = {v: why for v, why in missed.items() if why != NOT_GIVEN_UP}
        proofs, refuted = {}, _refuted(world, sorted(given_up))
    # Lost: not rescued and no proof; report.py counts a give-up the true map refutes as lost too.
    lost = sorted(map(int, ms["victims_lost"])) if "victims_lost" in ms else \
        sorted(v for v, why in missed.items() if why == NOT_GIVEN_UP)
    robots = report.get("robots", [])
    lists = [int(v) for r in robots for v in r.get("rescued", [])]
    stop = str(report.get("stop_reason", ""))
    walked = al.get("total_travel")
    planned = al.get("estimated_travel")  # the first plan's total_travel: the same victims the robots walked
    planned_all = [p["total_travel"] for p in al.get("plans", []) if isinstance(p.get("total_travel"), int | float)]
    charges = sum(int(r.get("charges", 0)) for r in robots)
    killed = {f["fault"].removeprefix("kill ") for f in report.get("faults", []) if f["fault"].startswith("kill ")}
    wl = report["bytes"]["by_link"].get("wireless", {})
    return {
        "completed": bool(ms["completed"]),
        "victims_total": n,
        "victims_rescued": ms["victims_rescued"],
        "given_up": len(given_up),
        "given_up_reasons": {str(v): why for v, why in sorted(given_up.items())},
        "given_up_proofs": proofs,
        "given_up_refuted_by_map": refuted,
        # Given up with a valid proof, but reachable from the robots' start cells on the true map (report.py).
        "given_up_reachable_at_start": sorted(map(int, ms.get("victims_given_up_reachable", []))),
        # Given up with an `exhausted` proof (every robot in service refused it and was done, nothing left to ask):
        # no reach claim, so the joint optimum judges them (report.py); absent in older reports.
        "given_up_exhausted": sorted(map(int, ms.get("victims_given_up_exhausted", []))),
        "victims_reachable_at_start": ms.get("victims_reachable_at_start"),
        # The joint optimum (report.py): the most the fleet as it started could rescue together, and the shortfall.
        "victims_achievable_at_start": ms.get("victims_achievable_at_start"),
        "achievable_exact": (ms.get("achievable_at_start") or {}).get("exact"),
        "victims_lost_by_fleet": ms.get("victims_lost_by_fleet"),
        "robots_stranded": ms.get("robots_stranded_ids", []),
        # Relocations the AP asked (edge/relocation.py): robots moved between station components, over all plans.
        "relocations": sum(len(p.get("moves") or []) for p in al.get("plans", [])),
        "victims_lost": lost,
        "duplicate_rescues": int(ms.get("duplicate_rescues", 0) or 0),
        "duplicates_in_robot_lists": len(lists) - len(set(lists)),
        # Every victim exactly once: the robots' own lists, disjoint, covering all but the given-up ones.
        "rescued_exactly_once": sorted(lists) == sorted(set(range(n)) - set(given_up)),
        "stop_reason": stop,
        "stalled": "stalled" in stop.lower(),
        "timed_out": stop.startswith("timeout"),
        "robots_out_of_energy": ms["robots_out_of_energy"],
        "robots_unreported": ms.get("robots_unreported", []),
        "crashed": [f"{p['role']} {p['id']}: {p['exit_code']}" for p in report.get("processes", [])
                    if p.get("exit_code") not in (0, None) and f"{p['role']} {p['id']}" not in killed],
        "wall_s": ms["wall_s"],
        "walked_travel": walked,
        "planned_travel": planned,
        "planned_travel_all_plans": round(sum(planned_all), 3) if planned_all else None,
        "walked_over_planned": round(walked / planned, 3) if walked is not None and planned else None,
        # report.py: the first plan's routes costed on the true map (absent in older reports)
        "walked_over_planned_true_map": ms.get("walked_over_planned_true_map"),
        "plans": len(al.get("plans", [])),
        # Did the first plan count on every robot? (a robot killed before an AP heard it is left out)
        "first_plan_robots": (al.get("plans") or [{}])[0].get("robots"),
        "legs": paths.get("legs"),
        "legs_reached": round(paths["success_rate"], 4) if paths.get("legs") else None,
        "charges": charges,
        "charges_per_rescue": round(charges / ms["victims_rescued"], 3) if ms["victims_rescued"] else None,
        "wireless_dropped_by_reason": wl.get("messages_dropped_by_reason", {}),
        "bytes_balance_problems": len(report.get("bytes_balance_problems", [])),
        "faults": report.get("faults", []),
    }


def parse_seeds(text: str) -> list[int]:
    """'1,2,3' -> [1, 2, 3]; '41,' -> [41]; a bare 'N' -> 1..N."""
    if "," not in text:
        return list(range(1, int(text) + 1))
    return [int(p) for p in text.split(",") if p.strip()]


def parse_names(text: str | None, known: dict[str, Any], what: str) -> list[str]:
    if not text:
        return list(known)
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"unknown {what}: {', '.join(unknown)} (known: {', '.join(known)})")
    return [n for n in known if n in names]  # canonical order: default first, so outage10 can calibrate on it


def run_matrix(sizes: list[str], seeds: list[int], conditions: list[str], out: Path, extra: list[str] | None = None,
               timeout_s: float = 300.0, progress: Callable[[dict[str, Any]], None] | None = None,
               maps: list[MapChoice] | None = None) -> list[dict[str, Any]]:
    """Every (map, size, seed, condition), one mission at a time (the 2-core machine has no room for two)."""
    ctx, rows = Context(), []
    for map_choice in maps or [GENERATED]:
        ctx.map_name = map_choice.name
        for size in sizes:
            for seed in seeds:
                for condition in conditions:
                    row = run_one(size, condition, seed, out, extra, timeout_s, ctx, map_choice)
                    rows.append(row)
                    if progress:
                        progress(row)
    return rows


# --------------------------------------------------------------------------- output


def _median(values: list[Any]) -> float | None:
    vals = [v for v in values if isinstance(v, int | float)]
    return round(statistics.median(vals), 3) if vals else None


def aggregate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    done = [r for r in rows if "error" not in r]
    return {
        "missions": len(rows),
        "errors": len(rows) - len(done),
        "completed_fraction": round(sum(r["completed"] for r in done) / len(rows), 4) if rows else None,
        "victims_rescued": sum(r["victims_rescued"] for r in done),
        "victims_total": sum(r["victims_total"] for r in done),
        "victims_given_up": sum(r["given_up"] for r in done),
        "victims_given_up_reachable_on_map": sum(len(r["given_up_refuted_by_map"]) for r in done),
        "victims_lost": sum(len(r["victims_lost"]) for r in done),
        "not_exactly_once": sum(not r["rescued_exactly_once"] for r in done),
        "duplicate_rescues": sum(r["duplicate_rescues"] for r in done),
        "stalls": sum(r["stalled"] for r in done),
        "timeouts": sum(r["timed_out"] for r in done),
        "robots_out_of_energy": sum(r["robots_out_of_energy"] for r in done),
        "median_wall_s": _median([r["wall_s"] for r in done]),
        "median_first_move_s": _median([r["first_move_s"] for r in done]),
        "median_walked_over_planned": _median([r["walked_over_planned"] for r in done]),
        "median_walked_over_planned_true_map": _median([r.get("walked_over_planned_true_map") for r in done]),
        "median_legs_reached": _median([r["legs_reached"] for r in done]),
        "victims_given_up_reachable_at_start": sum(len(r.get("given_up_reachable_at_start", [])) for r in done),
        "victims_given_up_exhausted": sum(len(r.get("given_up_exhausted", [])) for r in done),
        "victims_lost_by_fleet": sum(int(r.get("victims_lost_by_fleet") or 0) for r in done),
        "joint_optimum_misses": sum(bool(r.get("victims_lost_by_fleet")) for r in done),
        "robots_stranded": sum(len(r.get("robots_stranded", [])) for r in done),
        "failed": sum(not r["ok"] for r in rows),
        "ok_fraction": round(sum(r["ok"] for r in rows) / len(rows), 4) if rows else None,
        "by_map_kind": {kind: {"missions": len(group), "ok": sum(r["ok"] for r in group),
                               "completed": sum(bool(r.get("completed")) for r in group)}
                        for kind, group in _group(rows, "map_kind").items()},
    }


def _group(rows: list[dict[str, Any]], key: str) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(str(r.get(key, GENERATED.kind)), []).append(r)
    return out


def _fmt(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    return format(v, spec) if spec else str(v)


def short_stop(reason: str) -> str:
    """The stop reason up to its first ';' ('stalled: no rescue for 160 s (stall_s 150); victims left ...')."""
    return reason.removeprefix("mission complete: ").split(";")[0]


def notes_cell(r: dict[str, Any]) -> str:
    """What a reader of the table must know beyond the numbers: crashes, a fault that never landed."""
    notes = []
    if r.get("crashed"):
        notes.append("exited " + ", ".join(r["crashed"]))
    fn = r.get("fault_notes", {})
    if fn.get("fault_missed"):
        notes.append(f"no fault: {fn['fault_missed']}")
    if r["condition"] == "outage10" and not (fn.get("outage_after_first_move") and fn.get("outage_before_complete")):
        notes.append(f"outage {fn.get('outage_window_s')} not within first move..complete")
    if r.get("bytes_balance_problems"):
        notes.append(f"{r['bytes_balance_problems']} byte balance problems")
    return "; ".join(notes)


def _given_up_cell(r: dict[str, Any]) -> str:
    refuted = len(r["given_up_refuted_by_map"])
    at_start = len(r.get("given_up_reachable_at_start", []))
    by_fleet = int(r.get("victims_lost_by_fleet") or 0)
    notes = ([f"{refuted} reachable"] * bool(refuted) + [f"{at_start} reachable at start"] * bool(at_start)
             + [f"**{by_fleet} below the joint optimum**"] * bool(by_fleet))
    return f"{r['given_up']} ({', '.join(notes)})" if notes else str(r["given_up"])


def markdown(rows: list[dict[str, Any]]) -> str:
    head = ["map", "size", "condition", "seed", "completed", "rescued", "given up", "exhausted", "lost", "once", "dup",
            "stop",
            "out of E", "wall s", "first move s", "walked/planned", "legs ok", "charges/rescue", "notes"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 4 + ["---:"] * (len(head) - 5) + ["---"]) + "|"]
    for r in rows:
        where = r.get("map", GENERATED.name)
        if "error" in r:
            lines.append(f"| {where} | {r['size']} | {r['condition']} | {r['seed']} | **error** | "
                         + " | ".join(["-"] * (len(head) - 6)) + f" | {r['error'][:80].replace('|', '/')} |")
            continue
        stop = short_stop(r["stop_reason"])
        lines.append("| " + " | ".join([
            where, r["size"], r["condition"], str(r["seed"]), "yes" if r["completed"] else "**NO**",
            f"{r['victims_rescued']}/{r['victims_total']}", _given_up_cell(r),
            str(len(r.get("given_up_exhausted", []))),
            f"**{len(r['victims_lost'])}**" if r["victims_lost"] else "0",
            "yes" if r["rescued_exactly_once"] else "**no**", str(r["duplicate_rescues"]),
            f"**{stop}**" if r["stalled"] else stop, str(r["robots_out_of_energy"]), _fmt(r["wall_s"], ".1f"),
            _fmt(r["first_move_s"], ".1f"), _fmt(r["walked_over_planned"], ".3f"), _fmt(r["legs_reached"], ".1%"),
            _fmt(r["charges_per_rescue"], ".2f"), notes_cell(r)]) + " |")
    a = aggregate(rows)
    lines += ["", f"{a['missions']} missions: {a['completed_fraction']:.0%} completed, "
              f"{a['victims_rescued']}/{a['victims_total']} rescued, {a['victims_given_up']} given up "
              f"({a['victims_given_up_reachable_on_map']} of them reachable on the true map), "
              f"{a['victims_given_up_reachable_at_start']} given up though reachable at the start (per victim), "
              f"{a['victims_given_up_exhausted']} given up as exhausted, "
              f"{a['victims_lost_by_fleet']} below the joint optimum in {a['joint_optimum_misses']} missions, "
              f"{a['victims_lost']} lost, {a['stalls']} stalled, {a['robots_out_of_energy']} robots out of energy, "
              f"{a['robots_stranded']} stranded, {a['ok_fraction']:.0%} kept the promise, "
              f"median walked/planned {_fmt(a['median_walked_over_planned'])}, "
              f"median legs reached {_fmt(a['median_legs_reached'])}" if rows else "no missions"]
    return "\n".join(lines)


CSV_FIELDS = ["map", "map_kind", "size", "condition", "seed", "ok", "completed", "victims_total", "victims_rescued",
              "given_up", "victims_lost", "rescued_exactly_once", "duplicate_rescues", "duplicates_in_robot_lists",
              "stop_reason",
              "stalled", "timed_out", "robots_out_of_energy", "wall_s", "first_report_s", "first_tasks_s",
              "first_move_s", "complete_s", "walked_travel", "planned_travel", "planned_travel_all_plans",
              "walked_over_planned", "walked_over_planned_true_map", "plans", "first_plan_robots", "legs",
              "legs_reached", "charges", "charges_per_rescue", "given_up_reasons", "given_up_proofs",
              "given_up_refuted_by_map", "given_up_reachable_at_start", "given_up_exhausted",
              "victims_reachable_at_start", "victims_achievable_at_start", "achievable_exact", "victims_lost_by_fleet",
              "robots_stranded", "crashed", "fault_notes", "error", "run_dir"]


def write_outputs(out: Path, rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "matrix.json").write_text(json.dumps({**meta, "rows": rows, "aggregate": aggregate(rows)}, indent=2))
    with open(out / "matrix.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, dict | list) else v for k, v in r.items()})


def progress_line(row: dict[str, Any]) -> str:
    head = f"{row.get('map', GENERATED.name)[:18]:<19}{row['size']:<8}{row['condition']:<24}seed {row['seed']:<3}"
    if "error" in row:
        return f"{head} ERROR {row['error']}"
    flags = [f for f, on in (("LOST", row["victims_lost"]), ("STALLED", row["stalled"]),
                             ("BELOW-JOINT-OPTIMUM", row.get("victims_lost_by_fleet")),
                             ("OUT-OF-ENERGY", row["robots_out_of_energy"]),
                             ("not-exactly-once", not row["rescued_exactly_once"])) if on]
    word = "FAIL" if not row["ok"] else "done" if row["completed"] else "gave up"
    return (f"{head} {word:<7} {row['victims_rescued']}/{row['victims_total']} rescued, "
            f"{row['given_up']} given up, {len(row['victims_lost'])} lost, {row['wall_s']:.1f} s, "
            f"{short_stop(row['stop_reason'])}{'  ' + ' '.join(flags) if flags else ''}")


def failures(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Missions that broke the promise (`row_ok`) or raised."""
    return [r for r in rows if not r["ok"]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1", help="'1,2,3' ('41,' for seed 41 alone), or N for 1..N (default 1)")
    p.add_argument("--conditions", default=None, help=f"comma-separated (default all): {', '.join(CONDITIONS)}")
    p.add_argument("--sizes", default=None, help=f"comma-separated (default all): {', '.join(SIZES)}")
    p.add_argument("--out", default="out/mission_matrix", help="matrix.json, matrix.csv and runs/ go here")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override for every mission (e.g. allocation.algorithm=greedy)")
    p.add_argument("--timeout", type=float, default=300.0, help="each mission's wall-time limit, s")
    p.add_argument("--maps", default=None, help="comma-separated map axis (default generated): generated, public, "
                                                "public:KIND, a public map's name, or a map file")
    args = p.parse_args(argv)
    maps = parse_maps(args.maps)
    sizes = parse_names(args.sizes, SIZES, "sizes")
    conditions = parse_names(args.conditions, CONDITIONS, "conditions")
    seeds = parse_seeds(args.seeds)
    out = Path(args.out)
    total = len(maps) * len(sizes) * len(seeds) * len(conditions)
    print(f"{total} missions: maps {[m.name for m in maps]}, sizes {sizes}, seeds {seeds}, conditions {conditions}, "
          f"extra {args.set}",
          file=sys.stderr)
    done: list[dict[str, Any]] = []

    def progress(row: dict[str, Any]) -> None:
        done.append(row)
        print(f"[{len(done)}/{total}] {progress_line(row)}", file=sys.stderr, flush=True)

    meta = {"argv": sys.argv[1:] if argv is None else argv, "maps": [m.name for m in maps], "sizes": sizes,
            "seeds": seeds, "conditions": conditions,
            "extra_overrides": args.set, "timeout_s": args.timeout,
            "condition_summaries": {c: CONDITIONS[c].summary for c in conditions}}
    try:
        run_matrix(sizes, seeds, conditions, out, args.set, args.timeout, progress, maps)
    except KeyboardInterrupt:  # keep what finished
        meta["interrupted"] = True
        write_outputs(out, done, meta)
        print(markdown(done))
        return 130
    write_outputs(out, done, meta)
    print(markdown(done))
    print(f"\nwrote {out / 'matrix.json'} and {out / 'matrix.csv'}", file=sys.stderr)
    bad = failures(done)
    for r in bad:
        print(f"failed: {progress_line(r)}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
