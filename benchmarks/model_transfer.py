"""Model transfer throughput, printed as JSON: goodput on an emulated link, and chunk transport on loopback.

    .venv/bin/python benchmarks/model_transfer.py [--quick] [--repeats 3] [--bandwidths 250,1000]

Both parts run in this one process against a Zenoh router in router mode on a free 127.0.0.1 port,
with a robot-role and an AP-role `ZenohBus` (shared memory off, multicast scouting off).

goodput: a CCQ-sized model (137,224 weights: 3 x 256 hidden, 13 inputs) is uploaded with
`ModelUploader` over the wireless link emulated at each bandwidth (no loss, no latency, token-bucket
depth 2 KiB so the initial burst does not inflate the rate) and rebuilt by `ModelReceiver`.
goodput = blob bytes * 8 / (last chunk handled at the AP - first send), reported against the emulated
bandwidth; link_utilisation counts every message byte (chunk headers and the manifest too).

chunk transport: the emulator off (pass-through), a larger model (--loopback-weights, fp32) uploaded
in chunks of each --chunk-sizes, from the first put to the moment the AP's role loop (inbox -> handle)
knows the model is complete, against raw `session.put`s of the same bytes (the upload's manifest and
chunks, encoded just before, one key per message) to a subscriber that only takes the bytes. Each repeat
runs both paths back to back, in alternating order; medians over repeats, and the ratio per repeat.
`chunk_transport` (the headline) has the AP in its own process, as in bjot; `chunk_transport_one_process`
has both ends in this one. Reassembly after the last chunk (blob joined, hash checked, weights decoded)
is timed apart (`finish_ms`) and done before the next path starts. `*_cpu_us_per_message`: CPU time per
message of each process's threads (`thread_cpu_ns`: robot.main = the send loop, encoding and storing for
repair taken out; ap.py = Zenoh's callback threads, where chunks are decoded and filed; *.zenoh = Zenoh's Rust
threads, the router's among the robot's): on a loaded 2-core machine, where wall times swing from repeat to
repeat, the steadier measure of where the time goes.

    .venv/bin/python benchmarks/model_transfer.py --quick --loopback-only --loopback-repeats 9
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common import wire  # noqa: E402
from common.chunks import encode_model  # noqa: E402
from common.config import MissionConfig, load_config  # noqa: E402
from common.ports import free_port  # noqa: E402
from common.transport import ZenohBus  # noqa: E402
from common.zenoh_cli import ZenohOptions, open_session  # noqa: E402
from edge.model_receiver import ModelReceiver  # noqa: E402
from robot.model_upload import ModelUploader  # noqa: E402


def thread_cpu_ns(pid: int | None = None) -> dict[str, int]:
    """CPU time (ns, from /proc/<pid>/task/*/schedstat) of a process's threads, by group: `main` (the
    thread that runs the role loop or the send loop), `py` (other Python threads: Zenoh callback threads
    run subscriber callbacks), `zenoh` (Zenoh's Rust runtime threads: rx, tx, net, app, acc; in the robot's
    process of this benchmark, the router's too). Empty where /proc has no schedstat."""
    pid = os.getpid() if pid is None else pid
    out = {"main": 0, "py": 0, "zenoh": 0}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return {}
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                ns = int(f.read().split()[0])
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                comm = f.read().strip()
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
        group = "main" if int(tid) == pid else "py" if comm.startswith("python") else "zenoh"
        out[group] += ns
    return out


def _cpu_delta(after: dict[str, int], before: dict[str, int], prefix: str) -> dict[str, int]:
    return {f"{prefix}.{k}": after[k] - before.get(k, 0) for k in after}


def ccq_shaped(n_in: int = 13, hidden: int = 256, layers: int = 3, seed: int = 0) -> dict[str, np.ndarray]:
    """Random weights with the CCQ network's names and shapes."""
    rng = np.random.default_rng(seed)
    dims = [n_in] + [hidden] * layers
    out: dict[str, np.ndarray] = {}
    for i in range(layers):
        out[f"fc{i + 1}.weight"] = rng.normal(0, 0.1, (dims[i + 1], dims[i])).astype(np.float32)
        out[f"fc{i + 1}.bias"] = rng.normal(0, 0.1, dims[i + 1]).astype(np.float32)
    out["out.weight"] = rng.normal(0, 0.1, (8, hidden)).astype(np.float32)
    out["out.bias"] = rng.normal(0, 0.1, 8).astype(np.float32)
    return out


@contextmanager
def _pair(endpoint: str, overrides: list[str]) -> Iterator[tuple[MissionConfig, ZenohBus, ZenohBus]]:
    cfg = load_config(overrides=[f"mission='b{uuid.uuid4().hex[:8]}'", "robots=1", *overrides])
    opts = ZenohOptions(connect=[endpoint])
    robot = ZenohBus(cfg, "robot", 0, opts)
    ap = ZenohBus(cfg, "ap", 0, opts)
    try:
        yield cfg, robot, ap
    finally:
        robot.close()
        ap.close()


class _APLoop:
    """The AP's role loop in a thread: inbox -> receiver.handle; records when a model is complete."""

    def __init__(self, rx: ModelReceiver, bus: ZenohBus) -> None:
        self.rx, self.bus = rx, bus
        self.done: queue.Queue[tuple[int, float]] = queue.Queue()
        self._want: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def expect(self, version: int) -> None:
        self._want = version

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self.bus.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            self.rx.handle(item)
            want = self._want
            if want is not None and self.rx.is_complete(0, want):
                done = time.monotonic()
                self._want = None
                self.rx.poll()  # reassembly, before the caller goes on: nothing else runs meanwhile
                self.done.put((want, done))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def _wait_route(robot: ZenohBus, ap: ZenohBus) -> None:
    """Return once the robot's puts reach the AP's subscribers (declared before this call)."""
    _wait_route_key(robot, ap, f"{ap.keys.root}/probe")


def goodput(endpoint: str, bandwidth_kbps: float, codec: str, repeats: int) -> dict[str, Any]:
    tensors = ccq_shaped()
    overrides = [f"links.wireless.bandwidth_kbps={bandwidth_kbps}", "links.wireless.burst_bytes=2048",
                 f"model.codec='{codec}'"]
    results = []
    with _pair(endpoint, overrides) as (cfg, robot, ap):
        rx = ModelReceiver(ap, cfg.model, settle_s=30.0)
        rx.subscribe()
        _wait_route(robot, ap)
        loop = _APLoop(rx, ap)
        up = ModelUploader(robot, 0, cfg.model)
        try:
            for version in range(1, repeats + 1):
                time.sleep(0.3)  # let the token bucket refill between uploads, as between real checkpoints
                loop.expect(version)
                t0 = time.monotonic()
                summary = up.upload(tensors, version)
                _, t_end = loop.done.get(timeout=120)
                elapsed = t_end - (t0 + summary["encode_s"])
                results.append((summary, elapsed))
        finally:
            loop.stop()
            up.close()
    summary = results[0][0]
    secs = [e for _, e in results]
    med = statistics.median(secs)
    goodput_kbps = summary["bytes"] * 8 / 1000 / med
    return {
        "bandwidth_kbps": bandwidth_kbps, "codec": codec, "blob_bytes": summary["bytes"],
        "wire_bytes": summary["wire_bytes"], "chunks": summary["chunks"], "seconds": [round(s, 3) for s in secs],
        "median_s": round(med, 3), "ideal_s": round(summary["wire_bytes"] * 8 / 1000 / bandwidth_kbps, 3),
        "goodput_kbps": round(goodput_kbps, 1), "goodput_ratio": round(goodput_kbps / bandwidth_kbps, 4),
        "link_utilisation": round(summary["wire_bytes"] * 8 / 1000 / med / bandwidth_kbps, 4),
    }


def _raw_puts(robot: ZenohBus, ap: ZenohBus, payloads: list[bytes], root: str) -> float:
    """Seconds from the first raw put to the last delivery of `payloads` (one key per message)."""
    n = len(payloads)
    got = [0]
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()  # a receiver needs the bytes at least
        got[0] += 1
        if got[0] == n:
            done.set()

    sub = ap.session.declare_subscriber(f"{root}/**", on_sample)
    _wait_route_key(robot, ap, f"{root}-probe")  # outside root/**: the count stays clean
    keys = [f"{root}/{i}" for i in range(n)]
    put = robot.session.put
    block = zenoh.CongestionControl.BLOCK
    t0 = time.monotonic()
    for k, p in zip(keys, payloads, strict=True):
        put(k, p, congestion_control=block)
    if not done.wait(60):
        raise RuntimeError(f"raw puts: {got[0]} of {n} arrived")
    elapsed = time.monotonic() - t0
    sub.undeclare()
    return elapsed


def _wait_route_key(robot: ZenohBus, ap: ZenohBus, key: str) -> None:
    # Declared after the caller's subscriber on the same session: once this one hears, so does that one.
    heard = threading.Event()
    sub = ap.session.declare_subscriber(key, lambda _s: heard.set())
    deadline = time.monotonic() + 10
    while not heard.is_set():
        if time.monotonic() > deadline:
            raise RuntimeError("the AP never heard the robot")
        robot.session.put(key, b"x")
        time.sleep(0.02)
    sub.undeclare()


def chunk_transport(endpoint: str, chunk_bytes: int, n_weights: int, repeats: int) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    tensors = {"w": rng.normal(0, 0.1, n_weights).astype(np.float32)}
    ours, raw = [], []
    with _pair(endpoint, ["links.wireless.enabled=false", "model.codec='fp32'",
                          f"model.chunk_bytes={chunk_bytes}"]) as (cfg, robot, ap):
        rx = ModelReceiver(ap, cfg.model, settle_s=30.0)
        rx.subscribe()
        _wait_route(robot, ap)
        loop = _APLoop(rx, ap)
        up = ModelUploader(robot, 0, cfg.model)
        sizes: list[int] = []
        try:
            for version in range(1, repeats + 1):
                loop.expect(version)
                t0 = time.monotonic()
                summary = up.upload(tensors, version)
                _, t_end = loop.done.get(timeout=60)
                ours.append(t_end - (t0 + summary["encode_s"]))
                wire_bytes = summary["wire_bytes"]
                rx.models.clear()  # keep memory flat over repeats
                # raw puts in between, so both see the same machine load; the same bytes as the upload
                manifest, chunks = encode_model(tensors, "fp32", chunk_bytes, 0, version)
                payloads = [wire.encode(manifest)] + [wire.encode(c) for c in chunks]
                sizes = [len(p) for p in payloads]
                raw.append(_raw_puts(robot, ap, payloads, f"{robot.keys.root}/raw{version}"))
        finally:
            loop.stop()
            up.close()
    ours_s, raw_s = statistics.median(ours), statistics.median(raw)
    return {
        "chunk_bytes": chunk_bytes, "messages": len(sizes), "bytes": wire_bytes,
        "ours_MBps": round(wire_bytes / ours_s / 1e6, 2), "raw_MBps": round(sum(sizes) / raw_s / 1e6, 2),
        "ours_us_per_chunk": round(ours_s / len(sizes) * 1e6, 2), "raw_us_per_put": round(raw_s / len(sizes) * 1e6, 2),
        "ratio": round((wire_bytes / ours_s) / (sum(sizes) / raw_s), 4),
    }


# --------------------------------------------------------------------------- AP in its own process

def ap_sink(endpoint: str, mission: str, chunk_bytes: int) -> int:
    """The AP side in a child process (robots and APs are separate processes in bjot): reads commands on
    stdin, prints JSON events. `{"model": V}` arms for model version V, `{"raw": N}` for N raw messages under
    <root>/raw/; each answers `{"event": "armed", "cpu": ...}` and reports `{"done": monotonic time, "cpu": ...}`
    (one clock for every process of a host; cpu: `thread_cpu_ns` of this process)."""
    cfg = load_config(overrides=[f"mission='{mission}'", "robots=1", "links.wireless.enabled=false",
                                 "model.codec='fp32'", f"model.chunk_bytes={chunk_bytes}"])
    bus = ZenohBus(cfg, "ap", 0, ZenohOptions(connect=[endpoint]))
    rx = ModelReceiver(bus, cfg.model, settle_s=30.0)
    rx.subscribe()
    raw_count = [0, -1]  # received, wanted

    def on_raw(sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()  # a receiver needs the bytes at least
        raw_count[0] += 1
        if raw_count[0] == raw_count[1]:
            print(json.dumps({"done": time.monotonic(), "cpu": thread_cpu_ns()}), flush=True)

    raw_sub = bus.session.declare_subscriber(f"{bus.keys.root}/raw/**", on_raw)
    heard = threading.Event()
    probe = bus.session.declare_subscriber(f"{bus.keys.root}/probe", lambda _s: heard.set())
    print(json.dumps({"event": "ready"}), flush=True)
    heard.wait(30)
    probe.undeclare()
    print(json.dumps({"event": "heard"}), flush=True)
    want: list[int | None] = [None]
    stop = threading.Event()
    idle = threading.Event()  # no model being finished: the next path measured has the machine to itself
    idle.set()

    def commands() -> None:
        for line in sys.stdin:
            idle.wait(60)
            cmd = json.loads(line)
            if "model" in cmd:
                want[0] = int(cmd["model"])
            elif "raw" in cmd:
                raw_count[:] = [0, int(cmd["raw"])]
            print(json.dumps({"event": "armed", "cpu": thread_cpu_ns()}), flush=True)
        stop.set()

    threading.Thread(target=commands, daemon=True).start()
    while not stop.is_set():  # the AP's role loop: inbox -> handle
        try:
            item = bus.inbox.get(timeout=0.05)
        except queue.Empty:
            continue
        rx.handle(item)
        v = want[0]
        if v is not None and rx.is_complete(0, v):
            idle.clear()
            done = time.monotonic()
            cpu = thread_cpu_ns()
            want[0] = None
            finished = rx.poll()  # reassembly: the blob joined, its hash checked, the weights decoded
            if not finished or not finished[0].exact:
                raise RuntimeError(f"model v{v} was not rebuilt exactly: {rx.failures}")
            print(json.dumps({"done": done, "cpu": cpu, "finish_s": time.monotonic() - done}), flush=True)
            rx.models.clear()
            idle.set()
    raw_sub.undeclare()
    bus.close()
    return 0


class _Child:
    def __init__(self, endpoint: str, mission: str, chunk_bytes: int) -> None:
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--ap-sink", endpoint, mission,
                                      str(chunk_bytes)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     cwd=str(Path(__file__).resolve().parents[1]))

    def read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the AP process ended early")
        return json.loads(line)

    def send(self, cmd: dict[str, Any]) -> dict[str, int]:
        """Arm the AP; returns its CPU snapshot at arming."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        event = self.read()
        if event.get("event") != "armed":
            raise RuntimeError("the AP process did not arm")
        return event["cpu"]

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _cpu_us_per_message(samples: list[dict[str, int]], n: int) -> dict[str, float]:
    """Median over repeats of each group's CPU time, in microseconds per message."""
    keys = sorted({k for s in samples for k in s})
    out = {k: round(statistics.median(s.get(k, 0) for s in samples) / n / 1e3, 2) for k in keys}
    out["total"] = round(statistics.median(sum(s.values()) for s in samples) / n / 1e3, 2)
    return out


def chunk_transport_processes(endpoint: str, chunk_bytes: int, n_weights: int, repeats: int) -> dict[str, Any]:
    """As `chunk_transport`, with the AP in its own process (the raw subscriber there too), and the CPU time
    each process's threads spent per message (`thread_cpu_ns`), for both paths. Each repeat runs both paths
    back to back, in alternating order, so that both see the same machine load."""
    mission = f"x{uuid.uuid4().hex[:8]}"
    cfg = load_config(overrides=[f"mission='{mission}'", "robots=1", "links.wireless.enabled=false",
                                 "model.codec='fp32'", f"model.chunk_bytes={chunk_bytes}"])
    robot = ZenohBus(cfg, "robot", 0, ZenohOptions(connect=[endpoint]))
    child = _Child(endpoint, mission, chunk_bytes)
    ours: list[float] = []
    raw: list[float] = []
    ours_cpu: list[dict[str, int]] = []
    raw_cpu: list[dict[str, int]] = []
    finish: list[float] = []
    try:
        if child.read().get("event") != "ready":
            raise RuntimeError("the AP process did not start")
        heard = threading.Event()

        def probe() -> None:
            while not heard.is_set():
                robot.session.put(f"{robot.keys.root}/probe", b"x")
                time.sleep(0.02)

        threading.Thread(target=probe, daemon=True).start()
        event = child.read()
        heard.set()
        if event.get("event") != "heard":
            raise RuntimeError(f"unexpected {event}")
        rng = np.random.default_rng(1)
        tensors = {"w": rng.normal(0, 0.1, n_weights).astype(np.float32)}
        up = ModelUploader(robot, 0, cfg.model)
        sizes: list[int] = []
        put = robot.session.put
        block = zenoh.CongestionControl.BLOCK

        def encode_cpu_s(summary: dict[str, Any]) -> float:
            if "encode_cpu_s" in summary:
                return float(summary["encode_cpu_s"])
            # An uploader that does not say (the code before it did): the same encoding, timed here.
            c0 = time.thread_time()
            manifest, chunks = encode_model(tensors, cfg.model.codec, cfg.model.chunk_bytes, 0, 10**6)
            [wire.encode(manifest)] + [wire.encode(c) for c in chunks]
            return time.thread_time() - c0

        def run_ours(version: int) -> None:
            c_ap = child.send({"model": version})
            c_robot = thread_cpu_ns()
            t0 = time.monotonic()
            summary = up.upload(tensors, version)
            done = child.read()
            c_robot_end = thread_cpu_ns()
            ours.append(done["done"] - (t0 + summary["encode_s"]))
            finish.append(done["finish_s"])
            cpu = _cpu_delta(c_robot_end, c_robot, "robot") | _cpu_delta(done["cpu"], c_ap, "ap")
            cpu["robot.main"] -= int(encode_cpu_s(summary) * 1e9)  # encoding is not transport
            ours_cpu.append(cpu)

        def run_raw(version: int) -> None:
            # The same bytes as the upload of this version (the manifest, then each chunk), encoded just before,
            # as the upload encodes them: the same memory traffic (zero-filled buffers would all read one page).
            manifest, chunks = encode_model(tensors, cfg.model.codec, cfg.model.chunk_bytes, 0, version)
            payloads = [wire.encode(manifest)] + [wire.encode(c) for c in chunks]
            sizes[:] = [len(p) for p in payloads]
            keys = [f"{robot.keys.root}/raw/{version}/{i}" for i in range(len(payloads))]
            c_ap = child.send({"raw": len(payloads)})
            c_robot = thread_cpu_ns()
            t0 = time.monotonic()
            for k, payload in zip(keys, payloads, strict=True):
                put(k, payload, congestion_control=block)
            done = child.read()
            c_robot_end = thread_cpu_ns()
            raw.append(done["done"] - t0)
            raw_cpu.append(_cpu_delta(c_robot_end, c_robot, "robot") | _cpu_delta(done["cpu"], c_ap, "ap"))

        for version in range(1, repeats + 1):
            if version % 2:
                run_ours(version)
                run_raw(version)
            else:
                run_raw(version)
                run_ours(version)
        up.close()
    finally:
        child.close()
        robot.close()
    ours_s, raw_s = statistics.median(ours), statistics.median(raw)
    total = sum(sizes)
    ratios = [r / o for o, r in zip(ours, raw, strict=True)]
    return {
        "chunk_bytes": chunk_bytes, "messages": len(sizes), "bytes": total, "repeats": repeats,
        "ours_MBps": round(total / ours_s / 1e6, 2), "raw_MBps": round(total / raw_s / 1e6, 2),
        "ours_us_per_chunk": round(ours_s / len(sizes) * 1e6, 2), "raw_us_per_put": round(raw_s / len(sizes) * 1e6, 2),
        "ratio": round(raw_s / ours_s, 4),
        "ratio_per_repeat": [round(r, 3) for r in ratios],
        "finish_ms": round(statistics.median(finish) * 1e3, 2),
        "ours_cpu_us_per_message": _cpu_us_per_message(ours_cpu, len(sizes)),
        "raw_cpu_us_per_message": _cpu_us_per_message(raw_cpu, len(sizes)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 repeat, int8 only, fewer sizes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bandwidths", default="250,1000", help="kbit/s, comma-separated")
    ap.add_argument("--codecs", default="int8,fp32")
    ap.add_argument("--chunk-sizes", default="1024,4096,16384,60000")
    ap.add_argument("--loopback-weights", type=int, default=1_000_000, help="fp32 weights of the loopback model")
    ap.add_argument("--loopback-repeats", type=int, default=None, help="repeats of each loopback path "
                    "(default 5; 2 with --quick)")
    ap.add_argument("--loopback-only", action="store_true", help="skip the emulated-link goodput part")
    ap.add_argument("--ap-sink", nargs=3, metavar=("ENDPOINT", "MISSION", "CHUNK"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ap_sink:
        return ap_sink(args.ap_sink[0], args.ap_sink[1], int(args.ap_sink[2]))
    repeats = 1 if args.quick else args.repeats
    codecs = ["int8"] if args.quick else args.codecs.split(",")
    sizes = [1024, 16384] if args.quick else [int(s) for s in args.chunk_sizes.split(",")]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohOptions(mode="router", connect=[], listen=[endpoint]))
    try:
        rows = [] if args.loopback_only else [goodput(endpoint, float(bw), codec, repeats)
                                               for bw in args.bandwidths.split(",") for codec in codecs]
        n_loop = args.loopback_repeats or (2 if args.quick else 5)
        procs = [chunk_transport_processes(endpoint, s, args.loopback_weights, n_loop) for s in sizes]
        loop = [chunk_transport(endpoint, s, args.loopback_weights, n_loop) for s in sizes]
    finally:
        router.close()
    out = {
        "goodput": rows,
        "goodput_ratio_min": min((r["goodput_ratio"] for r in rows), default=None),
        "chunk_transport": procs,
        "chunk_transport_ratio": {str(r["chunk_bytes"]): r["ratio"] for r in procs},
        "chunk_transport_one_process": loop,
        "chunk_transport_one_process_ratio": {str(r["chunk_bytes"]): r["ratio"] for r in loop},
        "targets": {"goodput_ratio": 0.9, "chunk_transport_ratio": 0.8},
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
