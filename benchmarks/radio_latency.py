"""Status and task latency on the emulated radio, idle and while models upload (docs/deploy.md).

Robot-role and an AP-role `ZenohBus`es on a local router; every 50 ms robot 0 publishes a status and the AP a
tasks message to robot 0, over the emulated `wireless` link (default 250 kbit/s, 20 ms latency); each
subscription timestamps its arrivals (one host: one monotonic clock). First `--idle` rounds with nothing else on
the radio, then the same while `--uploaders` robots (robot 0 among them) each upload a CCQ-sized model (137k
weights, int8, 135 chunks) with `ModelUploader`; with `--cell-kbps` they share one AP cell of that capacity.

    python benchmarks/radio_latency.py [--kbps 250] [--latency-ms 20] [--idle 20]
    python benchmarks/radio_latency.py --kbps 0 --cell-kbps 1000 --uploaders 6     # six robots, one 1 Mbit/s cell

Prints JSON: median, 95th percentile and max of each latency, idle and during the uploads, and their ratios;
with a cell, the model bytes the cell carried over the upload's time / its capacity (`cell_use`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from common import wire  # noqa: E402
from common.config import load_config  # noqa: E402
from common.ports import free_port  # noqa: E402
from common.transport import ZenohBus  # noqa: E402
from common.zenoh_cli import ZenohOptions, open_session  # noqa: E402
from robot.model_upload import ModelUploader  # noqa: E402

CCQ_LAYERS = [(13, 256), (256, 256), (256, 256), (256, 8)]


def _model(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for i, (n_in, n_out) in enumerate(CCQ_LAYERS):
        out[f"layers.{i}.weight"] = rng.normal(0, 0.05, (n_out, n_in)).astype(np.float32)
        out[f"layers.{i}.bias"] = rng.normal(0, 0.05, (n_out,)).astype(np.float32)
    return out


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _stats(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0}
    return {"median": round(statistics.median(values), 1), "p95": round(_pct(values, 0.95), 1),
            "max": round(max(values), 1), "n": len(values)}


def measure(kbps: float, latency_ms: float, idle: int, uploaders: int = 1, cell_kbps: float = 0.0) -> dict[str, Any]:
    """Status (robot 0 -> AP) and tasks (AP -> robot 0) latency, idle and while `uploaders` robots (robot 0
    among them) upload a model at once; with `cell_kbps` they share one cell of that capacity per direction."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", connect=[], listen=[ep]))
    mission = f"lat{uuid.uuid4().hex[:8]}"
    overrides = [f"mission={mission!r}", f"robots={uploaders}", "aps=1", f"links.wireless.bandwidth_kbps={kbps}",
                 f"links.wireless.latency_ms={latency_ms}"]
    if cell_kbps > 0:
        overrides.append(f"links.wireless.cell_kbps={cell_kbps}")
    cfg = load_config(overrides=overrides)
    opts = ZenohOptions(connect=[ep])
    robots = [ZenohBus(cfg, "robot", r, opts) for r in range(uploaders)]
    robot, ap = robots[0], ZenohBus(cfg, "ap", 0, opts)
    sent: dict[tuple[str, int], float] = {}
    got: dict[tuple[str, int], float] = {}
    lock = threading.Lock()

    def on_status(key: str, msg: Any) -> None:
        if isinstance(msg, wire.StatusMessage):
            with lock:
                got.setdefault(("status", msg.seq), time.monotonic())

    def on_tasks(key: str, msg: Any) -> None:
        if isinstance(msg, wire.TasksMessage):
            with lock:
                got.setdefault(("tasks", msg.allocation_version), time.monotonic())

    uploaders_: list[ModelUploader] = []
    try:
        ap.subscribe(robot.keys.status(0), handler=on_status)
        robot.subscribe(robot.keys.tasks(0), handler=on_tasks)
        time.sleep(0.5)
        seq = 0

        def tick() -> None:
            nonlocal seq
            seq += 1
            with lock:
                sent[("status", seq)] = sent[("tasks", seq)] = time.monotonic()
            robot.publish(robot.keys.status(0), wire.StatusMessage(
                robot_id=0, seq=seq, x=1, y=1, battery=50.0, state=wire.RobotState.moving, task_index=0,
                allocation_version=1, steps=seq, energy_used=0.0))
            ap.publish(ap.keys.tasks(0), wire.TasksMessage(robot_id=0, ap_id=0, allocation_version=seq,
                                                           targets=np.array([1, 2, 3], dtype=np.uint16)))

        for _ in range(idle):
            tick()
            time.sleep(0.05)
        idle_seqs = range(1, seq + 1)
        uploaders_ = [ModelUploader(bus, r, cfg.model) for r, bus in enumerate(robots)]
        t0 = time.monotonic()
        for r, up in enumerate(uploaders_):
            up.upload(_model(r), 1)
        burst_first = seq + 1

        def busy() -> bool:
            return any(up.paced_pending() or up.bus.emulator(up.link).pending() for up in uploaders_)

        while time.monotonic() - t0 < 1.0 or busy():
            tick()
            time.sleep(0.05)
            if time.monotonic() - t0 > 120:
                break
        upload_s = time.monotonic() - t0
        time.sleep(0.5 + latency_ms / 1000)
        with lock:
            lat = {k: (got[k] - sent[k]) * 1000 for k in got if k in sent}
    finally:
        for up in uploaders_:
            up.close()
        for bus in robots:
            bus.close()
        ap.close()
        router.close()
    out: dict[str, Any] = {"kbps": kbps, "latency_ms": latency_ms, "uploaders": uploaders, "cell_kbps": cell_kbps,
                           "upload_s": round(upload_s, 2)}
    if cell_kbps > 0:
        model_bytes = sum(sum(s["wire_bytes"] for s in up.summaries) for up in uploaders_)
        out["cell_use"] = round(model_bytes / upload_s / (cell_kbps * 125.0), 3)
    for kind in ("status", "tasks"):
        idle_l = [lat[(kind, s)] for s in idle_seqs if (kind, s) in lat]
        burst_l = [lat[(kind, s)] for s in range(burst_first, seq + 1) if (kind, s) in lat]
        out[kind] = {"idle_ms": _stats(idle_l), "upload_ms": _stats(burst_l)}
        if idle_l and burst_l:
            out[kind]["median_ratio"] = round(statistics.median(burst_l) / statistics.median(idle_l), 2)
            out[kind]["p95_ratio"] = round(_pct(burst_l, 0.95) / _pct(idle_l, 0.95), 2)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kbps", type=float, default=250.0)
    p.add_argument("--latency-ms", type=float, default=20.0)
    p.add_argument("--idle", type=int, default=20)
    p.add_argument("--uploaders", type=int, default=1, help="robots uploading a model at once (robot 0 among them)")
    p.add_argument("--cell-kbps", type=float, default=0.0, help="the robots share one cell of this capacity")
    args = p.parse_args(argv)
    if args.kbps < 0 or args.idle < 1 or args.uploaders < 1 or args.cell_kbps < 0:
        p.error("--kbps and --cell-kbps must be >= 0, --idle and --uploaders >= 1")
    if args.kbps == 0 and args.cell_kbps == 0:
        p.error("give the radio a rate: --kbps or --cell-kbps")
    print(json.dumps(measure(args.kbps, args.latency_ms, args.idle, args.uploaders, args.cell_kbps), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
