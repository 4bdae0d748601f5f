"""Load: a real AP process flooded with 10x the normal status rate of 32 robots, plus malformed bytes, keeps
bounded memory and keeps serving.

A real router (`python -m app.cli router`) and one real AP (`python -m app.cli ap`) as subprocesses;
this test process plays the scanner (a PoI queryable) and 32 robots. Normal load is 2 status messages per
robot per second (robot.status_period_s = 0.5): 64 msg/s for 32 robots. The flood is 640 valid status
messages/s plus 160 malformed messages/s for FLOOD_S seconds, then BURST_S seconds as fast as this process
can publish. Checked: the AP's RSS (/proc/PID/status VmRSS) grows by less than 50 MB; it keeps dispatching
(task messages for the fake robots keep arriving during and after the flood, resent every 1.5 s because the
fake robots never acknowledge them); its liveliness token never goes away and answers; on a stop
ControlMessage it exits 0 and reports metrics that count every malformed message sent, as malformed.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from app.launcher import wait_for_port
from common import wire
from common.ports import free_port
from common.testing import fuzzing
from common.zenoh_cli import ZenohOptions, open_session

pytestmark = pytest.mark.integration

ROBOTS = 32
NORMAL_HZ = 2.0  # per robot
FLOOD_FACTOR = 10
MALFORMED_SHARE = 0.25  # malformed messages per valid one
FLOOD_S = 8.0  # paced at 10x
BURST_S = 2.0
RSS_GROWTH_LIMIT_MB = 50.0
ROOT = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    """Resident set size of a process, from /proc/PID/status (VmRSS, kB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for pid {pid}")


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    with open(log, "wb") as out:  # a file, not a pipe: the AP logs one line per malformed message
        return subprocess.Popen([sys.executable, "-m", "app.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                                cwd=ROOT, env=env, start_new_session=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)


def malformed_inputs(rnd: random.Random, n: int) -> list[bytes]:
    """n byte strings that decode() rejects: mutated statuses, truncations, junk, huge declared lengths."""
    out: list[bytes] = []
    while len(out) < n:
        base = wire.encode(fuzzing.random_message(rnd, wire.StatusMessage))
        kind = len(out) % 4
        data = (fuzzing.mutate_bytes(base, rnd) if kind == 0 else base[: rnd.randrange(len(base))] if kind == 1
                else rnd.randbytes(rnd.randint(1, 200)) if kind == 2 else base[:3] + rnd.choice(fuzzing.HUGE_HEADERS))
        try:
            wire.decode(data)
        except wire.WireError:
            out.append(data)
    return out


@pytest.fixture
def router(tmp_path: Path) -> Iterator[str]:
    port = free_port()
    proc = spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "router.log")
    try:
        wait_for_port(port, 15.0, proc)
        yield f"tcp/127.0.0.1:{port}"
    finally:
        stop(proc)


#: What the AP says of a rescue claim it will not credit (edge/vetting.py): the fence status makes one of them.
FENCE_REFUSALS = ("rescue claim of a victim no plan gave the robot", "rescue claim off the robot's reported path")


class FakeFleet:
    """The test's side: a PoI queryable, 32 robots' status publishers, task and metrics subscribers."""

    def __init__(self, session: zenoh.Session, mission: str) -> None:
        self.session = session
        self.root = f"bjot/{mission}"
        self.poi = wire.PoiMessage(1, 24, 24, victims=[[(3 + i) % 24, 5 + (i * 7) % 17] for i in range(ROBOTS)],
                                   stations=[[0, 0], [23, 23]])
        self.tasks: list[tuple[float, int]] = []  # (arrival time, robot id)
        self.metrics: wire.MetricsMessage | None = None
        self.complete = threading.Event()  # the AP declared the mission complete
        self.presence: list[tuple[float, str, str]] = []  # (time, key, PUT/DELETE) of liveliness tokens
        self.lock = threading.Lock()
        self.seq = [0] * ROBOTS
        cc = zenoh.CongestionControl.BLOCK  # count exactly: nothing dropped by Zenoh on the way
        self.pubs = [session.declare_publisher(f"{self.root}/robot/{r}/status", congestion_control=cc)
                     for r in range(ROBOTS)]
        self.stop = session.declare_publisher(f"{self.root}/stop", congestion_control=cc)
        self.handles = [
            session.declare_queryable(f"{self.root}/poi", lambda q: q.reply(f"{self.root}/poi", wire.encode(self.poi))),
            session.declare_subscriber(f"{self.root}/robot/*/tasks", self._on_tasks),
            session.declare_subscriber(f"{self.root}/metrics/ap/0", self._on_metrics),
            session.declare_subscriber(f"{self.root}/ap/*/control", self._on_control),
            session.liveliness().declare_subscriber(f"{self.root}/alive/**", self._on_presence),
            # Robots are alive as real ones are (liveliness tokens): the AP plans only for robots alive.
            *(session.liveliness().declare_token(f"{self.root}/alive/robot/{r}") for r in range(ROBOTS)),
        ]

    def _on_tasks(self, sample: zenoh.Sample) -> None:
        msg = wire.decode(sample.payload.to_bytes(), wire.TasksMessage)
        with self.lock:
            self.tasks.append((time.monotonic(), msg.robot_id))

    def _on_presence(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.presence.append((time.monotonic(), str(sample.key_expr), str(sample.kind)))

    def _on_control(self, sample: zenoh.Sample) -> None:
        msg = wire.decode(sample.payload.to_bytes(), wire.ControlMessage)
        if msg.kind.name == "mission_complete":
            self.complete.set()

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        self.metrics = wire.decode(sample.payload.to_bytes(), wire.MetricsMessage)

    def tasks_between(self, t0: float, t1: float) -> set[int]:
        with self.lock:
            return {r for t, r in self.tasks if t0 <= t < t1}

    def status(self, rid: int, rescued: list[int] | None = None, steps: int = 0, seq: int | None = None) -> bytes:
        self.seq[rid] += 1
        x, y = (rid * 5) % 24, (rid * 11) % 24
        return wire.encode(wire.StatusMessage(rid, self.seq[rid] if seq is None else seq, x, y, 100.0, "idle", 0,
                                              -1, steps, 0.0,
                                              rescued=np.array(rescued or [], dtype=np.int64)))

    def alive(self, role: str, pid: int, within_s: float = 60.0) -> bool:
        """Whether the token answers a liveliness query, asked until `within_s` (a router still working off a
        burst may not answer the first); that it never went away is checked apart, on `presence`."""
        deadline = time.monotonic() + within_s
        while True:
            replies = self.session.liveliness().get(f"{self.root}/alive/{role}/{pid}", timeout=2.0)
            if any(r.ok is not None for r in replies):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.2)

    def close(self) -> None:
        for h in self.handles:
            h.undeclare()


@pytest.mark.slow
def test_ap_under_a_status_flood_keeps_bounded_memory_and_serves(router: str, tmp_path: Path) -> None:
    mission = f"flood{uuid.uuid4().hex[:8]}"
    # the fake PoI set is this mission's (an AP refuses one with other victim or station counts)
    ap = spawn(["ap", "--id", "0", "--allocator", "greedy", "--robots", str(ROBOTS), "--aps", "1", "--victims",
                str(ROBOTS), "--stations", "2", "--connect", router,
                "--mission", mission, "--set", "join_timeout_s=2",
                # no models come from fake robots: the mission completes without waiting for them (the fence)
                "--set", "allocation.further_training=false"], tmp_path / "ap.log")
    rnd = random.Random(1)
    malformed = malformed_inputs(rnd, 4000)
    with open_session(ZenohOptions(mode="client", connect=[router])) as session:
        fleet = FakeFleet(session, mission)
        try:
            deadline = time.monotonic() + 60
            while not fleet.alive("ap", 0, within_s=0):
                assert ap.poll() is None and time.monotonic() < deadline, (tmp_path / "ap.log").read_text()[-3000:]
                time.sleep(0.2)

            # ---- normal load until the AP has planned and dispatches (it resends every 1.5 s: no acks)
            t0 = time.monotonic()
            warmup = 0
            while len(fleet.tasks_between(t0, time.monotonic())) < ROBOTS:
                assert time.monotonic() - t0 < 60, "no dispatch under normal load: " + (tmp_path / "ap.log").read_text()
                for r in range(ROBOTS):
                    fleet.pubs[r].put(fleet.status(r))
                    warmup += 1
                time.sleep(1 / NORMAL_HZ)
            baseline = rss_mb(ap.pid)

            # ---- the flood: 10x the normal rate, paced, with malformed messages mixed in
            sent = {"valid": 0, "bad": 0}
            peak = [baseline]

            def send_batch(n: int) -> float:
                """n valid status messages (round robin over the robots) and ~n/4 malformed ones; the longest put."""
                longest = 0.0
                for _ in range(n):
                    r = sent["valid"] % ROBOTS
                    items = [(r, fleet.status(r), "valid")]
                    if rnd.random() < MALFORMED_SHARE:
                        items.append((rnd.randrange(ROBOTS), malformed[sent["bad"] % len(malformed)], "bad"))
                    for rid, data, kind in items:
                        t = time.perf_counter()
                        fleet.pubs[rid].put(data)
                        longest = max(longest, time.perf_counter() - t)
                        sent[kind] += 1
                return longest

            flood_start = time.monotonic()
            tick = 0.05
            next_tick = next_rss = flood_start
            while (now := time.monotonic()) < flood_start + FLOOD_S:
                send_batch(int(ROBOTS * NORMAL_HZ * FLOOD_FACTOR * tick))
                if now >= next_rss:
                    peak[0] = max(peak[0], rss_mb(ap.pid))
                    next_rss = now + 0.25
                next_tick += tick
                time.sleep(max(0.0, next_tick - time.monotonic()))
            paced = dict(sent)
            rate = paced["valid"] / (time.monotonic() - flood_start)
            time.sleep(1.0)  # the AP has caught up: what follows cannot hide a paced message
            during = fleet.tasks_between(flood_start + 1.5, flood_start + FLOOD_S)

            # ---- then an overload burst: as fast as this process can publish
            burst_start = time.monotonic()
            longest_put = 0.0
            while (now := time.monotonic()) < burst_start + BURST_S:
                longest_put = max(longest_put, send_batch(200))
                if now >= next_rss:
                    peak[0] = max(peak[0], rss_mb(ap.pid))
                    next_rss = now + 0.25
            burst_end = time.monotonic()
            in_burst = fleet.tasks_between(burst_start, burst_end)
            burst_rate = (sent["valid"] - paced["valid"]) / (burst_end - burst_start)
            assert ap.poll() is None, "the AP died under the flood"

            # ---- it keeps serving: dispatch goes on after the burst (once it has worked off what the burst
            # queued: a few seconds idle, longer on a loaded machine); its token answers
            after_deadline = time.monotonic() + 60
            while len(after := fleet.tasks_between(burst_end, time.monotonic())) < ROBOTS:
                if time.monotonic() > after_deadline or ap.poll() is not None:
                    break
                time.sleep(0.2)
            assert fleet.alive("ap", 0), "the AP's liveliness token is gone"
            peak[0] = max(peak[0], rss_mb(ap.pid))

            # ---- a fence before the stop. zenoh-python runs each subscriber's callback on a thread of its own,
            # so a stop on the stop key can overtake statuses the AP has not taken yet (after the burst,
            # seconds of them on a loaded machine), and its final counts would miss them. The AP takes
            # (and counts) its statuses in arrival order on one subscriber: this last one, from robot 0 as if its
            # process had restarted (numbered afresh), claims every victim from where it stands, which the AP
            # refuses with a reason nothing in the flood gives (it claims no rescue), and logs at once: once
            # that line is in its log, it has counted everything sent before.
            fleet.pubs[0].put(fleet.status(0, rescued=list(range(len(fleet.poi.victims))), seq=1))
            sent["valid"] += 1
            log = tmp_path / "ap.log"
            fence_deadline = time.monotonic() + 120
            while not any(reason in log.read_text() for reason in FENCE_REFUSALS):
                assert time.monotonic() < fence_deadline and ap.poll() is None, \
                    "the AP never took the last status: " + log.read_text()[-3000:]
                time.sleep(0.2)

            # ---- stop it as the launcher does and read its metrics
            stop_msg = wire.encode(wire.ControlMessage("stop", 0, ROBOTS, "flood test done", "launcher", 0, 1))
            stop_sent = deadline = time.monotonic()
            deadline += 20
            while fleet.metrics is None and time.monotonic() < deadline:
                fleet.stop.put(stop_msg)
                time.sleep(0.5)
            ap_rc = ap.wait(timeout=20)
        finally:
            fleet.close()
            stop(ap)

    growth = peak[0] - baseline
    summary = (f"paced: {paced['valid']} valid ({rate:.0f}/s; normal {ROBOTS * NORMAL_HZ:.0f}/s) + {paced['bad']} "
               f"malformed; burst: {sent['valid'] - paced['valid']} valid ({burst_rate:.0f}/s) + "
               f"{sent['bad'] - paced['bad']} malformed, longest put {longest_put:.2f} s; RSS {baseline:.1f} -> peak "
               f"{peak[0]:.1f} MB (+{growth:.1f}); robots dispatched during the flood {len(during)}, during the burst "
               f"{len(in_burst)}, after it {len(after)}")
    print(summary)
    (tmp_path / "summary.txt").write_text(summary + "\n")
    assert growth < RSS_GROWTH_LIMIT_MB, summary
    assert rate >= ROBOTS * NORMAL_HZ * FLOOD_FACTOR * 0.9, f"the flood was below 10x: {summary}"
    assert len(during) == ROBOTS and len(after) == ROBOTS, f"the AP stopped dispatching: {summary}"
    flaps = [(t, k, kind) for t, k, kind in fleet.presence if t < stop_sent and "DELETE" in kind]
    assert not flaps, f"a liveliness token went away during the flood (a session was lost): {flaps}"
    assert fleet.metrics is not None, f"no metrics after stop: {(tmp_path / 'ap.log').read_text()[-3000:]}"
    report = fleet.metrics.counters
    assert ap_rc == 0 and report["error"] == "" and report["stop_reason"] == "flood test done", report
    assert "Traceback" not in (tmp_path / "ap.log").read_text()
    assert report["counters"]["robots_seen"] == list(range(ROBOTS))
    status = report["bytes"]["recv"]["unknown"]["status"]
    counted = (status["received"]["messages"], status["malformed"]["messages"])
    # Nothing is invented, every malformed message of the paced flood is counted as malformed. A put that
    # blocks longer than Zenoh's wait_before_close (5 s) closes the transport and loses what it queued (a
    # Zenoh fact, docs/reliability.md): only then may burst messages be missing.
    assert counted[0] <= warmup + sent["valid"] and paced["bad"] <= counted[1] <= sent["bad"], (summary, status)
    if longest_put < 4.0:
        assert counted == (warmup + sent["valid"], sent["bad"]), (summary, status)
