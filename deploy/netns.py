#!/usr/bin/env python3
"""Multi-host on one box (root): every role in its own network namespace, links shaped by tc tbf.

    deploy/netns.py up [bjot up flags]         = `bjot up --netns ...`: a whole mission, report.json with
                                                 the veth counters beside the application's byte counts
    deploy/netns.py bench [--rate-kbit 2000 --bytes 600000 --chunk 1024]
                                               time a Zenoh put stream (a model upload) through one
                                               tbf-limited veth against bytes / rate
    deploy/netns.py model [--rate-kbit 250 --codec fp32 --chunk 1024]
                                               a real CCQ model upload (137k weights, manifest + CRC'd
                                               chunks from common.chunks, BLOCK puts on the docs/contract.md §3 keys)
                                               through a tbf-limited veth, reassembled and hash-checked
    deploy/netns.py cell [--robots 6 --cell-kbit 1000 --latency-ms 20]
                                               robots of one AP cell (bridge + tbf) uploading at once, paced
                                               as in a mission: status/task latency idle and during, the
                                               cell's use from its veth
    deploy/netns.py list                       namespaces of bjot runs (bjot<pid>-*)
    deploy/netns.py cleanup                    delete those left by runs whose launcher died

The topology and its teardown live in `app.netns` (`run_in_netns`); see docs/deploy.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from app.netns import NS_PREFIX, NodeSpec, cleanup_stale, list_namespaces, run_in_netns  # noqa: E402

PROBE = str(ROOT / "deploy" / "probe.py")
ZENOH_BASE = ["--cfg", "scouting/multicast/enabled:false", "--cfg", "transport/shared_memory/enabled:false"]


def _event(proc: subprocess.Popen[str], event: str, timeout: float) -> dict[str, Any]:
    end = time.monotonic() + timeout
    assert proc.stdout is not None
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"probe exited (rc={proc.poll()}) before {event!r}")
        msg = json.loads(line)
        if msg["event"] == event:
            return msg
    raise RuntimeError(f"no {event!r} within {timeout} s")


def bench(rate_kbit: float, n_bytes: int, chunk: int, port: int = 7447) -> dict[str, Any]:
    """Router (sink) in the router namespace, client (stream) in `robot-0`'s, tbf at `rate_kbit` between."""
    py = sys.executable
    expected = n_bytes * 8 / (rate_kbit * 1000)
    with run_in_netns([NodeSpec("robot-0", rate_kbit=rate_kbit)]) as net:
        sink = net.popen("router", [py, PROBE, "sink", *ZENOH_BASE, "--cfg", 'mode:"router"', "--cfg",
                                    f'listen/endpoints:["tcp/0.0.0.0:{port}"]', "--key", "bjot/bench",
                                    "--bytes", str(n_bytes), "--seconds", str(3 * expected + 30)],
                         stdout=subprocess.PIPE, text=True)
        _event(sink, "ready", 30)
        before = net.counters()["robot-0"]
        stream = net.popen("robot-0", [py, PROBE, "stream", *ZENOH_BASE, "--cfg", 'mode:"client"', "--cfg",
                                       f'connect/endpoints:["{net.router_endpoint(port)}"]', "--key", "bjot/bench",
                                       "--bytes", str(n_bytes), "--chunk", str(chunk), "--linger", "0.2",
                                       "--seconds", str(3 * expected + 30)],
                           stdout=subprocess.PIPE, text=True)
        sent = _event(stream, "sent", 3 * expected + 30)
        done = _event(sink, "done", 3 * expected + 30)
        after = net.counters()["robot-0"]
    took = done["t_end"] - sent["t_start"]
    wire = after.tx_bytes - before.tx_bytes
    return {"rate_kbit": rate_kbit, "bytes": n_bytes, "chunk": chunk, "received": done["bytes"],
            "seconds": round(took, 3), "bytes_over_rate_s": round(expected, 3),
            "time_ratio": round(took / expected, 4), "veth_tx_bytes": wire, "wire_over_app": round(wire / n_bytes, 4),
            "wire_over_rate_s": round(wire * 8 / (rate_kbit * 1000), 3), "tbf_drops": after.tx_dropped}


# CCQ's evaluation network (docs/contract.md §8): 13 inputs, 3 x 256 hidden, 8 actions = 137,224 weights.
CCQ_LAYERS = [(13, 256), (256, 256), (256, 256), (256, 8)]


def ccq_sized_model(seed: int = 0) -> dict[str, Any]:
    import numpy as np

    rng = np.random.default_rng(seed)
    tensors: dict[str, Any] = {}
    for i, (n_in, n_out) in enumerate(CCQ_LAYERS):
        tensors[f"layers.{i}.weight"] = rng.normal(0, 0.05, (n_out, n_in)).astype(np.float32)
        tensors[f"layers.{i}.bias"] = rng.normal(0, 0.05, (n_out,)).astype(np.float32)
    return tensors


def _model_sink(port: int, timeout: float) -> None:
    """Router-namespace side: a router session that reassembles robot 0's model v1 and reports when complete."""
    import threading

    import zenoh

    from common.chunks import ModelAssembler
    from common.keys import Keys

    keys = Keys("m1")
    asm = ModelAssembler(robot_id=0, model_version=1)
    state: dict[str, Any] = {"bytes": 0, "messages": 0, "t_end": None}
    done = threading.Event()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with lock:
            asm.add_bytes(data)
            state["bytes"] += len(data)
            state["messages"] += 1
            if asm.complete:  # O(1); missing() lists every index
                state["t_end"] = time.monotonic()
                done.set()

    conf = zenoh.Config()
    for key, value in (("mode", '"router"'), ("listen/endpoints", f'["tcp/0.0.0.0:{port}"]'),
                       ("scouting/multicast/enabled", "false"), ("transport/shared_memory/enabled", "false")):
        conf.insert_json5(key, value)
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"{keys.root}/robot/0/model/1/**", on_sample)
        print(json.dumps({"event": "ready"}), flush=True)
        done.wait(timeout)
        sub.undeclare()
        with lock:
            ok = asm.manifest is not None and not asm.missing()
            if ok:
                from common.chunks import blob_hash

                blob = b"".join(asm.data[i] for i in range(asm.manifest.chunk_count))
                ok = blob_hash(asm.manifest, blob) == asm.manifest.blob_hash
            result = {**state, "complete": ok, "counts": dict(asm.counts)}
        session.put(f"{keys.root}/robot/0/model/ack", b"done")
        print(json.dumps({"event": "done", **result}), flush=True)
        time.sleep(0.2)


def _model_send(endpoint: str, codec: str, chunk: int, timeout: float) -> None:
    """Robot-namespace side: encode the model and put the manifest and every chunk with BLOCK."""
    import threading

    import zenoh

    from common import wire
    from common.chunks import encode_model
    from common.keys import Keys

    keys = Keys("m1")
    manifest, chunks = encode_model(ccq_sized_model(), codec, chunk, robot_id=0, model_version=1)
    messages = [(keys.model_manifest(0, 1), wire.encode(manifest))]
    messages += [(keys.model_chunk(0, 1, c.chunk_index), wire.encode(c)) for c in chunks]
    conf = zenoh.Config()
    for key, value in (("mode", '"client"'), ("connect/endpoints", json.dumps([endpoint])),
                       ("scouting/multicast/enabled", "false"), ("transport/shared_memory/enabled", "false")):
        conf.insert_json5(key, value)
    acked = threading.Event()
    with zenoh.open(conf) as session:
        ack = session.declare_subscriber(f"{keys.root}/robot/0/model/ack", lambda _s: acked.set())
        time.sleep(0.5)  # let the router see the subscription before timing starts
        t_start = time.monotonic()
        for key, data in messages:
            session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        print(json.dumps({"event": "sent", "t_start": t_start, "messages": len(messages),
                          "bytes": sum(len(d) for _, d in messages), "weight_bytes": manifest.total_bytes}),
              flush=True)
        acked.wait(timeout)
        ack.undeclare()


def model_upload(rate_kbit: float, codec: str = "fp32", chunk: int = 1024, port: int = 7447) -> dict[str, Any]:
    """Time one CCQ model upload through a `rate_kbit` tbf link; bytes/rate counts the wire-encoded messages."""
    py = sys.executable
    me = str(Path(__file__).resolve())
    with run_in_netns([NodeSpec("robot-0", rate_kbit=rate_kbit)]) as net:
        budget = 30 + 3 * 700_000 * 8 / (rate_kbit * 1000)
        sink = net.popen("router", [py, me, "_model_sink", str(port), str(budget)], stdout=subprocess.PIPE, text=True)
        _event(sink, "ready", 60)
        before = net.counters()["robot-0"]
        send = net.popen("robot-0", [py, me, "_model_send", net.router_endpoint(port), codec, str(chunk), str(budget)],
                         stdout=subprocess.PIPE, text=True)
        sent = _event(send, "sent", budget)
        done = _event(sink, "done", budget)
        after = net.counters()["robot-0"]
    took = done["t_end"] - sent["t_start"] if done["t_end"] else None
    expected = sent["bytes"] * 8 / (rate_kbit * 1000)
    wire = after.tx_bytes - before.tx_bytes
    return {"rate_kbit": rate_kbit, "codec": codec, "chunk": chunk, "messages": sent["messages"],
            "weight_bytes": sent["weight_bytes"], "app_bytes": sent["bytes"], "received_bytes": done["bytes"],
            "complete": done["complete"], "seconds": None if took is None else round(took, 3),
            "bytes_over_rate_s": round(expected, 3), "time_ratio": None if took is None else round(took / expected, 4),
            "veth_tx_bytes": wire, "wire_over_app": round(wire / sent["bytes"], 4), "tbf_drops": after.tx_dropped}


def _cell_times(argv: list[str]) -> tuple[float, float, float]:
    t0, t_up, t_end = (float(a) for a in argv)
    return t0, t_up, t_end


def _cell_ap(config: str, port: int, times: list[str]) -> None:
    """AP-namespace side of `cell`: AP 0's router and bus; timestamps robot 0's statuses and every robot's
    chunks on arrival, and sends robot 0 a tasks message every 50 ms (the host's monotonic clock is every
    namespace's)."""
    import numpy as np

    from common import wire
    from common.config import MissionConfig
    from common.transport import ZenohBus
    from common.zenoh_cli import ZenohOptions

    cfg = MissionConfig.model_validate_json(Path(config).read_text())
    t0, t_up, t_end = _cell_times(times)
    bus = ZenohBus(cfg, "ap", 0, ZenohOptions(mode="router", connect=[], listen=[f"tcp/0.0.0.0:{port}"],
                                              bulk_tos=cfg.zenoh.bulk_tos))
    got: dict[int, float] = {}
    streams: dict[int, list[float]] = {}  # robot -> [first, last, bytes, chunks]

    def on_status(key: str, msg: Any) -> None:
        if isinstance(msg, wire.StatusMessage):
            got.setdefault(msg.seq, time.monotonic())

    def on_model(key: str, msg: Any) -> None:
        if isinstance(msg, wire.ModelChunk):
            now = time.monotonic()
            st = streams.setdefault(msg.robot_id, [now, now, 0.0, 0.0])
            st[1], st[2], st[3] = now, st[2] + len(wire.encode(msg)), st[3] + 1

    bus.subscribe(bus.keys.status(0), handler=on_status)
    bus.subscribe(f"{bus.keys.root}/robot/*/model/**", handler=on_model)
    print(json.dumps({"event": "ready"}), flush=True)
    sent: dict[int, float] = {}
    seq = 0
    while time.monotonic() < t0:
        time.sleep(0.01)
    while time.monotonic() < t_end:
        seq += 1
        sent[seq] = time.monotonic()
        bus.publish(bus.keys.tasks(0), wire.TasksMessage(robot_id=0, ap_id=0, allocation_version=seq,
                                                         targets=np.array([1, 2, 3], dtype=np.uint16)))
        time.sleep(0.05)
    time.sleep(1.0)
    print(json.dumps({"event": "done", "tasks_sent": sent, "status_got": got,
                      "streams": {str(r): v for r, v in streams.items()}}), flush=True)
    bus.close()


_SS_FIELDS = ("bytes_sent", "bytes_retrans", "segs_out", "data_segs_out")


def tcp_sockets() -> dict[str, dict[str, int]]:
    """This namespace's established TCP connections, by "local>peer": the kernel's own counts (`ss -ti`) of
    payload bytes sent and retransmitted and of segments sent (with data, and all), and the socket's TOS."""
    out = subprocess.run(["ss", "-tinH", "--tos", "state", "established"], capture_output=True, text=True,
                         timeout=10).stdout
    socks: dict[str, dict[str, int]] = {}
    name = ""
    for line in out.splitlines():
        if not line.startswith((" ", "\t")):
            cols = line.split()
            name = f"{cols[2]}>{cols[3]}" if len(cols) >= 4 else ""
            tos = next((c.split(":", 1)[1] for c in cols if c.startswith("tos:")), "0")
            socks[name] = {"tos": int(tos, 0)}
            continue
        if name:
            for item in line.split():
                key, _, value = item.partition(":")
                if key in _SS_FIELDS and value.isdigit():
                    socks[name][key] = int(value)
    return socks


_TCP_EXT = ("TCPLossProbes", "TCPTimeouts", "TCPSpuriousRTOs", "TCPFastRetrans", "TCPSlowStartRetrans",
            "TCPDSACKRecv", "TCPLostRetransmit")


def tcp_ext() -> dict[str, int]:
    """This namespace's TCP recovery counters (/proc/net/netstat TcpExt): why segments were sent again."""
    lines = [line.split() for line in Path("/proc/net/netstat").read_text().splitlines() if line.startswith("TcpExt:")]
    if len(lines) < 2:
        return {}
    values = dict(zip(lines[0][1:], lines[1][1:], strict=False))
    return {k: int(values[k]) for k in _TCP_EXT if k in values}


def _cell_robot(config: str, robot: int, endpoint: str, times: list[str]) -> None:
    """Robot-namespace side of `cell`: uploads a CCQ-sized model at t_up (`ModelUploader`, paced as in a
    mission); robot 0 also sends a status every 50 ms and timestamps the AP's tasks on arrival."""
    from common import wire
    from common.config import MissionConfig
    from common.transport import ZenohBus
    from common.zenoh_cli import ZenohOptions
    from robot.model_upload import ModelUploader

    cfg = MissionConfig.model_validate_json(Path(config).read_text())
    t0, t_up, t_end = _cell_times(times)
    bus = ZenohBus(cfg, "robot", robot, ZenohOptions(connect=[endpoint], bulk_tos=cfg.zenoh.bulk_tos))
    got: dict[int, float] = {}

    def on_tasks(key: str, msg: Any) -> None:
        if isinstance(msg, wire.TasksMessage):
            got.setdefault(msg.allocation_version, time.monotonic())

    if robot == 0:
        bus.subscribe(bus.keys.tasks(0), handler=on_tasks)
    up = ModelUploader(bus, robot, cfg.model)
    up.serve_repairs()
    print(json.dumps({"event": "ready"}), flush=True)
    sent: dict[int, float] = {}
    seq, uploaded = 0, False
    while time.monotonic() < t0:
        time.sleep(0.01)
    while time.monotonic() < t_end:
        if not uploaded and time.monotonic() >= t_up:
            tcp_before = tcp_sockets()
            up.upload(ccq_sized_model(robot), 1)  # in the mission's codec (int8)
            uploaded = True
        if robot == 0:
            seq += 1
            sent[seq] = time.monotonic()
            bus.publish(bus.keys.status(0), wire.StatusMessage(
                robot_id=0, seq=seq, x=1, y=1, battery=50.0, state=wire.RobotState.moving, task_index=0,
                allocation_version=1, steps=seq, energy_used=0.0))
        time.sleep(0.05 if robot == 0 else 0.01)
    drained = up.wait_drained(30.0)
    time.sleep(0.5)  # the last chunk acknowledged
    tcp_after = tcp_sockets()
    tcp = {k: {f: v - tcp_before.get(k, {}).get(f, 0) if f != "tos" else v for f, v in c.items()}
           for k, c in tcp_after.items()} if uploaded else {}
    print(json.dumps({"event": "done", "status_sent": sent, "tasks_got": got, "drained": drained, "tcp": tcp,
                      "tcp_ext": tcp_ext(),
                      "summary": up.summaries[-1] if up.summaries else None,
                      "counters": dict(up.counters)}), flush=True)
    up.close()
    bus.close()


#: Ethernet (14) + IPv4 (20) + TCP (20, and 12 of timestamps) in front of every segment on a veth
FRAME_HEADER_BYTES = 66


def _upload_bytes(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Where the uplink's bytes went during the uploads, every robot together, from each robot's own sockets
    (`tcp_sockets`, before the upload and once it was acknowledged): the model's messages as the application
    sent them, Zenoh's framing on top (its link's TCP payload less those), the frames' headers (per segment),
    and the same for everything else the robots sent meanwhile (statuses, ACKs of what they received)."""
    from app.netns import BULK_TOS

    model = sum((r["summary"] or {}).get("wire_bytes", 0) for r in results)
    chunks = sum((r["summary"] or {}).get("chunks", 0) for r in results)
    bulk = {f: 0 for f in _SS_FIELDS}
    other = {f: 0 for f in _SS_FIELDS}
    for r in results:
        for sock in (r.get("tcp") or {}).values():
            into = bulk if sock.get("tos") == BULK_TOS else other
            for f in _SS_FIELDS:
                into[f] += sock.get(f, 0)
    if not bulk["segs_out"]:  # one link: the model shares it with everything else
        bulk, other = other, {f: 0 for f in _SS_FIELDS}
    headers = bulk["segs_out"] * FRAME_HEADER_BYTES
    wire = bulk["bytes_sent"] + headers
    out: dict[str, Any] = {"model_app": model, "chunks": chunks, "zenoh_framing": bulk["bytes_sent"] - model,
                           "frame_headers": headers, "segments": bulk["segs_out"],
                           "data_segments": bulk["data_segs_out"], "retransmitted": bulk["bytes_retrans"],
                           "wire": wire, "wire_over_model": round(wire / model, 4) if model else None,
                           "other_wire": other["bytes_sent"] + other["segs_out"] * FRAME_HEADER_BYTES,
                           "tcp_ext": {k: sum(r.get("tcp_ext", {}).get(k, 0) for r in results) for k in _TCP_EXT}}
    if chunks:
        out["per_chunk"] = {"model_app": round(model / chunks, 1),
                            "zenoh_framing": round((bulk["bytes_sent"] - model) / chunks, 1),
                            "frame_headers": round(headers / chunks, 1)}
    return out


def cell_latency(robots: int, cell_kbit: float, latency_ms: float, idle_s: float = 3.0,
                 port: int = 7447, share_only: bool = False, one_link: bool = False,
                 overrides: Sequence[str] = ()) -> dict[str, Any]:
    """`robots` robots in one AP cell of `cell_kbit` (the --netns cell: a bridge, one tbf per direction), every
    robot uploading a CCQ-sized model at once, paced as in a mission; robot 0's status and the AP's tasks to it
    every 50 ms, idle and during the uploads; the cell's load sampled off its veth. `share_only`: every robot
    keeps to its fixed share of the cell (the pace before `common.sendq.DelayPacer`), for comparison; `one_link`:
    every message on one Zenoh link per robot (no bulk link, so nothing for the cell's priority to tell apart);
    `overrides`: more KEY=VALUE settings of the mission config (`bjot up --set`)."""
    import statistics

    from app.netns import CounterSampler, NetnsCellReader, NodeSpec, plan_netns
    from common.config import load_config

    py, me = sys.executable, str(Path(__file__).resolve())
    cfg = load_config(overrides=[f"robots={robots}", "aps=1", f"links.wireless.cell_kbps={cell_kbit:g}",
                                 f"links.wireless.latency_ms={latency_ms:g}", "mission='cellbench'", *overrides])
    plan = plan_netns(cfg)
    if share_only:
        plan.child_config.links["wireless"].kernel_cell_kbps = 0.0
    if one_link:
        plan.child_config.zenoh.bulk_tos = 0
    nodes = [NodeSpec("ap-0", 0.0, role="ap")] + [NodeSpec(f"robot-{r}", 0.0, role="robot") for r in range(robots)]
    home = {f"robot-{r}": "ap-0" for r in range(robots)}
    burst_s = 1.5 * robots * 141_000 / (cell_kbit * 125) + 3.0
    with run_in_netns(nodes, home=home, cell_kbit=cell_kbit) as net:
        conf = net.socket_dir / "cell-children.json"
        conf.write_text(plan.child_config.model_dump_json())
        reader = NetnsCellReader(net.cells)  # type: ignore[attr-defined]
        sampler = CounterSampler(reader).start()
        t0 = time.monotonic() + 20.0  # every process started and connected by then (a loaded machine)
        times = [f"{t0:.4f}", f"{t0 + idle_s:.4f}", f"{t0 + idle_s + burst_s:.4f}"]
        ap = net.popen("ap-0", [py, me, "_cell_ap", str(conf), str(port), *times], stdout=subprocess.PIPE, text=True)
        _event(ap, "ready", 60)
        procs = [net.popen(f"robot-{r}", [py, me, "_cell_robot", str(conf), str(r),
                                          net.ap_endpoint(f"robot-{r}", "ap-0", port), *times],  # type: ignore
                           stdout=subprocess.PIPE, text=True) for r in range(robots)]
        for proc in procs:
            _event(proc, "ready", 60)
        if time.monotonic() > t0:
            raise RuntimeError("the processes took more than 20 s to start; try again on a quieter machine")
        budget = idle_s + burst_s + 60
        results = [_event(proc, "done", budget) for proc in procs]
        ap_done = _event(ap, "done", budget)
        samples = sampler.stop().get("ap-0", [])
        reader.close()
        drops = net.cell_counters()["ap-0"]["up"]["tbf_drops"]  # type: ignore[attr-defined]
    status_sent = {int(k): v for k, v in results[0]["status_sent"].items()}
    status_got = {int(k): v for k, v in ap_done["status_got"].items()}
    tasks_sent = {int(k): v for k, v in ap_done["tasks_sent"].items()}
    tasks_got = {int(k): v for k, v in results[0]["tasks_got"].items()}
    streams = {int(r): v for r, v in ap_done["streams"].items()}
    first = min(v[0] for v in streams.values())
    last = max(v[1] for v in streams.values())
    from benchmarks.radio_report import bytes_between, overlap

    # two or more streams coming in (as benchmarks/radio_report.py counts a mission's cell): the wire's bytes then
    # (the cell's veth, framing included) and the model bytes, each stream taken as uniform over its span
    _, overlap_s, carried, spans = overlap([(v[0], v[1], int(v[2])) for v in streams.values()])
    wire = sum(bytes_between(samples, a, b) for a, b in spans)
    cap = cell_kbit * 125.0
    model_bytes = sum(v[2] for v in streams.values())
    expected = {r: (res["summary"] or {}).get("chunks", 0) for r, res in enumerate(results)}

    def lat(sent: dict[int, float], got: dict[int, float], lo: float, hi: float) -> list[float]:
        return [(got[k] - t) * 1000 for k, t in sent.items() if k in got and lo <= t <= hi]

    def stats(v: list[float]) -> dict[str, Any]:
        if not v:
            return {"n": 0}
        v = sorted(v)
        return {"median": round(statistics.median(v), 1), "p95": round(v[min(len(v) - 1, int(0.95 * len(v)))], 1),
                "max": round(v[-1], 1), "n": len(v)}

    out: dict[str, Any] = {"robots": robots, "cell_kbit": cell_kbit, "latency_ms": latency_ms,
                           "pace": "fixed share" if share_only else "delay-based (DelayPacer)",
                           "links": "one" if one_link else "two (model transfers on a bulk link, CS1)",
                           "uploads_complete": sum(1 for r, v in streams.items() if v[3] >= expected.get(r, 1)),
                           "chunks_per_robot": sorted(int(v[3]) for v in streams.values()),
                           "chunk_bytes": sorted({(res["summary"] or {}).get("chunk_bytes") for res in results}),
                           "upload_s": round(last - first, 3), "overlap_s": round(overlap_s, 3),
                           "wire_use_overlap": round(wire / overlap_s / cap, 3) if overlap_s else None,
                           "model_use_overlap": round(carried / overlap_s / cap, 3) if overlap_s else None,
                           "wire_over_model": round(wire / carried, 4) if carried else None,
                           "model_use_upload": round(model_bytes / (last - first) / cap, 3),
                           "tbf_drops": drops,
                           "bytes": _upload_bytes(results),
                           "paced_on_tcp_queue": [r["counters"].get("paced_on_tcp_queue", 0) for r in results]}
    for kind, sent, got in (("status", status_sent, status_got), ("tasks", tasks_sent, tasks_got)):
        idle, burst = lat(sent, got, 0.0, first - 0.1), lat(sent, got, first, last)
        out[kind] = {"idle_ms": stats(idle), "upload_ms": stats(burst)}
        if idle and burst:
            out[kind]["median_ratio"] = round(statistics.median(burst) / statistics.median(idle), 2)
            out[kind]["p95_ratio"] = round(out[kind]["upload_ms"]["p95"] / out[kind]["idle_ms"]["p95"], 2)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="netns.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("up", help="bjot up --netns (flags after `up` go to bjot up)", add_help=False)
    p = sub.add_parser("bench", help="time a put stream through one tbf-limited veth")
    p.add_argument("--rate-kbit", type=float, default=2000.0)
    p.add_argument("--bytes", type=int, default=600_000)
    p.add_argument("--chunk", type=int, default=1024, help="bytes per put (bjot's model chunk is 1 KiB)")
    p = sub.add_parser("model", help="time a real CCQ model upload through one tbf-limited veth")
    p.add_argument("--rate-kbit", type=float, default=250.0)
    p.add_argument("--codec", default="fp32", choices=["fp32", "fp16", "int8"])
    p.add_argument("--chunk", type=int, default=1024)
    p = sub.add_parser("_model_sink")
    p.add_argument("port", type=int)
    p.add_argument("timeout", type=float)
    p = sub.add_parser("_model_send")
    p.add_argument("endpoint")
    p.add_argument("codec")
    p.add_argument("chunk", type=int)
    p.add_argument("timeout", type=float)
    p = sub.add_parser("cell", help="status/task latency and cell use while robots of one cell upload at once")
    p.add_argument("--robots", type=int, default=6)
    p.add_argument("--cell-kbit", type=float, default=1000.0)
    p.add_argument("--latency-ms", type=float, default=20.0, help="the emulator's radio latency (idle baseline)")
    p.add_argument("--share-only", action="store_true", help="robots keep to a fixed share (the pace before)")
    p.add_argument("--one-link", action="store_true", help="one Zenoh link per robot: no bulk link (as before)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a mission config setting")
    p = sub.add_parser("_cell_ap")
    p.add_argument("config")
    p.add_argument("port", type=int)
    p.add_argument("times", nargs=3)
    p = sub.add_parser("_cell_robot")
    p.add_argument("config")
    p.add_argument("robot", type=int)
    p.add_argument("endpoint")
    p.add_argument("times", nargs=3)
    sub.add_parser("list", help="namespaces of bjot runs")
    sub.add_parser("cleanup", help="delete namespaces of dead bjot runs")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["up"]:
        from app.cli import main as bjot_main

        return bjot_main(["up", "--netns", *argv[1:]])
    args = parser.parse_args(argv)
    if args.command == "bench":
        print(json.dumps(bench(args.rate_kbit, args.bytes, args.chunk), indent=2))
    elif args.command == "model":
        print(json.dumps(model_upload(args.rate_kbit, args.codec, args.chunk), indent=2))
    elif args.command == "_model_sink":
        _model_sink(args.port, args.timeout)
    elif args.command == "_model_send":
        _model_send(args.endpoint, args.codec, args.chunk, args.timeout)
    elif args.command == "cell":
        if args.robots < 2 or args.cell_kbit <= 0 or args.latency_ms < 0:
            parser.error("cell: --robots >= 2, --cell-kbit > 0, --latency-ms >= 0")
        print(json.dumps(cell_latency(args.robots, args.cell_kbit, args.latency_ms, share_only=args.share_only,
                                      one_link=args.one_link, overrides=args.set),
                         indent=2))
    elif args.command == "_cell_ap":
        _cell_ap(args.config, args.port, args.times)
    elif args.command == "_cell_robot":
        _cell_robot(args.config, args.robot, args.endpoint, args.times)
    elif args.command == "list":
        print("\n".join(ns for ns in list_namespaces() if ns.startswith(NS_PREFIX)))
    else:
        removed = cleanup_stale()
        print(f"removed {len(removed)} namespace(s){': ' + ', '.join(removed) if removed else ''}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
