"""The view without a mission: timeline records from real wire messages, what the collector infers of the links,
mission.mcap read back with the mcap reader, the page and its streams over HTTP, and bad input at the CLI."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from warm_cli import bjot

from app.view.mcap_log import MCAP_FILE
from app.view.server import ViewServer, bind_socket, replay_log
from app.view.timeline import TIMELINE_FILE, RecordLog, Timeline, parse_records
from common import wire
from common.config import load_config
from common.world import build_world

CFG = load_config(overrides=["robots=2", "aps=1", "victims=4", "world.size=16", "seed=2"])


def status(rid: int, seq: int, x: int, rescued=()) -> wire.StatusMessage:
    return wire.StatusMessage(robot_id=rid, seq=seq, x=x, y=1, battery=90.0, state="moving", task_index=0,
                              allocation_version=1, steps=seq, energy_used=1.0,
                              rescued=np.array(rescued, dtype=np.uint16))


def heard_timeline(run_dir: Path) -> Timeline:
    """A timeline fed the messages of a small mission, as the collector's inbox hands them over."""
    tl = Timeline(CFG, run_dir, build_world(CFG))
    tl.start(time.monotonic())
    tasks = wire.TasksMessage(robot_id=0, ap_id=0, allocation_version=1, targets=np.array([1, 4], dtype=np.uint16))
    plan = wire.PlanMessage.from_sequences(0, 1, "greedy", np.array([0, 0], dtype=np.uint8), [[1, 4], [0, 2, 3]])
    manifest = wire.ModelManifest(robot_id=1, model_version=7, codec="fp32",
                                  tensors=(wire.TensorSpec("w", (8,), "float32"),),
                                  scales=np.zeros(0, dtype=np.float32), total_bytes=32, chunk_size=8, chunk_count=4,
                                  blob_hash=b"\0" * 16, fec_k=0, fec_m=0, source_time=1.0)
    messages = [
        status(0, 0, 1), status(0, 1, 2), status(0, 3, 4, rescued=[1]),  # seq 2 never came: lost on the radio
        tasks, tasks,  # re-sent until acknowledged: one record
        plan, plan,
        wire.KnowledgeMessage(robot_id=0, seq=0, width=16, height=16, obstacles=np.array([[3, 3]], dtype=np.uint16),
                              free=np.array([[2, 1], [3, 1]], dtype=np.uint16)),
        manifest,
        *[wire.ModelChunk.make(1, 7, i, bytes(8)) for i in (0, 1, 3)],  # chunk 2 lost
        wire.EventMessage(robot_id=1, seq=0, kind="model_sent", target_id=-1, x=1, y=1, battery=80.0, steps=3,
                          path_length=0.0, time_s=1.0),
        wire.EventMessage(robot_id=0, seq=0, kind="rescued", target_id=1, x=4, y=1, battery=80.0, steps=3,
                          path_length=3.0, time_s=1.2),
        wire.ControlMessage(kind="mission_complete", victims_rescued=4, victims_total=4, reason="all victims rescued",
                            sender_role="ap", sender_id=0, seq=1),
    ]
    for msg in messages:
        tl.hear(msg)
    tl.tick(force=True)
    return tl


def test_timeline_records_what_was_heard_once(tmp_path):
    tl = heard_timeline(tmp_path)
    recs = parse_records(tl.log.since(0, len(tl.log)))
    kinds = [r["k"] for r in recs]
    assert kinds[0] == "init" and recs[0]["n_victims"] == 4 and len(recs[0]["grid"]) == 16
    assert kinds.count("status") == 3 and kinds.count("tasks") == 1 and kinds.count("plan") == 1
    assert kinds.count("model") == 1 and kinds.count("know") == 1 and kinds.count("control") == 1
    plan = next(r for r in recs if r["k"] == "plan")
    assert plan["seqs"] == [[1, 4], [0, 2, 3]]
    know = next(r for r in recs if r["k"] == "know")
    assert know["obs"] == [3, 3] and know["free"] == [2, 1, 3, 1]
    assert all(recs[i]["t"] <= recs[i + 1]["t"] for i in range(len(recs) - 1))
    # the file says the same as the log the page reads
    assert (tmp_path / TIMELINE_FILE).read_text().splitlines() == tl.log.since(0, len(tl.log))


def test_collector_infers_drops_from_sequence_gaps_and_missing_chunks(tmp_path):
    tl = heard_timeline(tmp_path)
    recs = parse_records(tl.log.since(0, len(tl.log)))
    snap = next(r for r in reversed(recs) if r["k"] == "bytes")
    status_bytes = [len(wire.encode(status(0, s, x, r))) for s, x, r in ((0, 1, ()), (1, 2, ()), (3, 4, [1]))]
    delivered, dropped, messages = snap["types"]["status"]
    assert delivered == sum(status_bytes) and messages == 3
    assert dropped == sum(status_bytes) // 3  # one status missing, costed at the stream's mean size
    chunk = len(wire.encode(wire.ModelChunk.make(1, 7, 0, bytes(8))))
    assert snap["types"]["model_chunk"][1] == chunk  # the manifest announced 4, 3 came, the upload is over
    assert set(snap["links"]) == {CFG.link_for("robot", "ap"), CFG.link_for("ap", "robot"), CFG.link_for("ap", "ap"),
                                  CFG.link_for("ap", "launcher")}
    uploads = next(r for r in reversed(recs) if r["k"] == "uploads")["uploads"]
    assert uploads == [{"r": 1, "ver": 7, "expected": 4, "got": 3, "damaged": 0, "lost": 1, "sent": True}]


def small_report() -> dict:
    link = {"offered": 120, "delivered": 100, "dropped": 20, "retransmitted": 0}
    return {"stop_reason": "mission complete: all victims rescued",
            "mission": {"completed": True, "victims_rescued": 4, "victims_total": 4, "wall_s": 3.0, "given_up": {},
                        "victims_missed": {}},
            "bytes": {"by_link": {"wireless": link}, "by_type": {"status": {"bytes": 120, "delivered": 100,
                                                                             "dropped": 20, "messages": 3}}},
            "models": [{"robot": 1, "version": 7, "codec": "fp32", "bytes": 32, "chunks": 4, "lost": 1,
                        "filled": {"repair": 1}}]}


def test_mcap_log_reads_back(tmp_path):
    tl = heard_timeline(tmp_path)
    tl.close(small_report(), {"send": {}})
    with open(tmp_path / MCAP_FILE, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics["/map"] == "foxglove.Grid" and topics["/knowledge_map"] == "foxglove.Grid"
        assert topics["/robot/0/pose"] == "foxglove.PoseInFrame" and topics["/robot/0/status"] == "bjot.Status"
        assert {"/mission", "/plans", "/tasks", "/events", "/models", "/uploads", "/bytes", "/control",
                "/final"} <= set(topics)
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        messages = [(ch.topic, json.loads(m.data), m.log_time) for _, ch, m in reader.iter_messages()]
    poses = [d["pose"]["position"] for t, d, _ in messages if t == "/robot/0/pose"]
    assert [(p["x"], p["y"]) for p in poses] == [(1.5, 1.5), (2.5, 1.5), (4.5, 1.5)]
    grid = next(d for t, d, _ in messages if t == "/map")
    assert grid["column_count"] == 16 and len(__import__("base64").b64decode(grid["data"])) == 16 * 16
    final = next(d for t, d, _ in messages if t == "/final")
    assert final["rescued"] == 4 and final["models"][0]["filled"] == {"repair": 1}
    assert final["collector_offered_bytes"] == 0
    times = [lt for _, _, lt in messages]
    assert times == sorted(times) and times[0] > 1.6e18  # wall-clock nanoseconds


def get(url: str) -> tuple[int, str, str]:
    with urllib.request.urlopen(url, timeout=30) as r:
        return r.status, r.headers.get("content-type", ""), r.read().decode()


def read_stream(url: str, timeout: float = 30.0) -> list[dict]:
    """Every record of an event stream until its end event."""
    out: list[dict] = []
    with urllib.request.urlopen(url, timeout=timeout) as r:
        event = ""
        for raw in r:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                if event == "end":
                    return out
                out.extend(json.loads(line[6:]))
            elif not line:
                event = ""
    return out


@pytest.fixture
def run_folder(tmp_path):
    tl = heard_timeline(tmp_path)
    tl.close(small_report(), {"send": {}})
    return tmp_path


def test_replay_served_over_http(run_folder):
    server = ViewServer(replay_log(run_folder), "replay", bind_socket("127.0.0.1", 0))
    server.start()
    try:
        code, ctype, body = get(server.url)
        assert code == 200 and "text/html" in ctype and '/static/main.js' in body
        for name in ("main.js", "state.js", "style.css"):
            code, _, text = get(server.url + "static/" + name)
            assert code == 200 and text
        meta = json.loads(get(server.url + "api/meta")[2])
        assert meta == {"mode": "replay", "records": len(replay_log(run_folder)), "done": True}
        lines = get(server.url + "api/timeline")[2].splitlines()
        assert lines == (run_folder / TIMELINE_FILE).read_text().splitlines()
        streamed = read_stream(server.url + "api/stream?from=0")
        assert streamed == [json.loads(line) for line in lines]
        assert read_stream(server.url + "api/stream?from=3") == streamed[3:]
        with pytest.raises(urllib.error.HTTPError) as bad:
            get(server.url + "api/stream?from=x")
        assert bad.value.code == 400
    finally:
        server.stop()


def test_a_stalled_client_never_holds_up_the_collector():
    """A client that asks for the stream and never reads: appending goes on, another client gets everything."""
    records = RecordLog()
    server = ViewServer(records, "live", bind_socket("127.0.0.1", 0))
    server.start()
    stalled = socket.create_connection(server.sock.getsockname()[:2])
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.sendall(b"GET /api/stream?from=0 HTTP/1.1\r\nHost: x\r\n\r\n")
    try:
        got: list[dict] = []
        reader = threading.Thread(target=lambda: got.extend(read_stream(server.url + "api/stream?from=0", 120)))
        reader.start()
        pad = "x" * 2000
        for i in range(5000):  # ~10 MB: far beyond what the stalled socket's buffers hold
            records.append(json.dumps({"k": "pad", "t": i, "w": 0, "pad": pad}))
        records.close()
        reader.join(timeout=120)
        assert not reader.is_alive() and [r["t"] for r in got] == list(range(5000))
    finally:
        stalled.close()
        server.stop()


# `bjot` (tests/warm_cli.py) runs each command in a process of its own, forked from a warm interpreter.


def assert_one_line_error(out: subprocess.CompletedProcess, *needles: str) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, out.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_view_bad_input(tmp_path, run_folder):
    assert_one_line_error(bjot("view", str(tmp_path / "nowhere")), "nowhere", "not a folder")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(bjot("view", str(empty)), "timeline.jsonl", "does not exist")
    (empty / TIMELINE_FILE).write_text("not json\n")
    assert_one_line_error(bjot("view", str(empty)), "timeline.jsonl", "cannot be read")
    (empty / TIMELINE_FILE).write_text('{"k": "status", "t": 0}\n')
    assert_one_line_error(bjot("view", str(empty)), "not a bjot timeline")
    good = (run_folder / TIMELINE_FILE).read_text()
    (empty / TIMELINE_FILE).write_text(good + '{"k": "status"\n')
    assert_one_line_error(bjot("view", str(empty)), "timeline.jsonl", f"line {len(good.splitlines()) + 1} is not JSON")
    (empty / TIMELINE_FILE).write_text("")
    assert_one_line_error(bjot("view", str(empty)), "empty")
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = str(taken.getsockname()[1])
    try:
        out = bjot("view", str(run_folder), "--view-port", port)
        assert_one_line_error(out, f"view port {port}", "--view-port")
        assert "--no-view" not in out.stderr, "bjot view has no --no-view: its error must not offer it"
        # the old spelling still works, with a warning
        out = bjot("view", str(run_folder), "--port", port)
        assert out.returncode == 2 and "deprecated" in out.stderr and f"view port {port}" in out.stderr, out.stderr
        # `bjot up` checks its view port before anything starts
        assert_one_line_error(bjot("up", "--view-port", port, "--no-live"), f"view port {port}")
        assert_one_line_error(bjot("collect", "--view-port", port, "--no-live", "--connect", "tcp/127.0.0.1:1"),
                              f"view port {port}")
    finally:
        taken.close()
