"""A run's timeline as RUN_DIR/mission.mcap, for Foxglove and other MCAP tools (topics: docs/view.md).

JSON-encoded channels: the map and the AP's knowledge map as `foxglove.Grid`, every robot's position as
`foxglove.PoseInFrame` (frame `map`, one cell = 1 m, x right, y down the map's rows), the rest in bjot schemas
(JSON Schema), one message per timeline record. Log times are the collector's wall clock when it heard each.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

MCAP_FILE = "mission.mcap"
FRAME = "map"
KNOWLEDGE_EVERY_S = 1.0

_NUM, _INT, _STR, _BOOL = {"type": "number"}, {"type": "integer"}, {"type": "string"}, {"type": "boolean"}
_INTS = {"type": "array", "items": _INT}
_OBJ = {"type": "object"}
_TIME = {"type": "object", "properties": {"sec": _INT, "nsec": _INT}}
_VEC3 = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": {
    "type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}}}

FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.Grid": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": _STR, "pose": _POSE, "column_count": _INT,
        "cell_size": {"type": "object", "properties": {"x": _NUM, "y": _NUM}}, "row_stride": _INT, "cell_stride": _INT,
        "fields": {"type": "array", "items": {"type": "object", "properties": {
            "name": _STR, "offset": _INT, "type": _INT}}},
        "data": {"type": "string", "contentEncoding": "base64"}}},
    "foxglove.PoseInFrame": {"type": "object", "properties": {"timestamp": _TIME, "frame_id": _STR, "pose": _POSE}},
}

_T = {"t": _NUM, "w": _NUM}
BJOT_SCHEMAS: dict[str, dict[str, Any]] = {
    "bjot.Mission": {**_T, "mission": _STR, "seed": _INT, "robots": _INT, "aps": _INT, "n_victims": _INT,
                     "timeout_s": _NUM, "width": _INT, "height": _INT, "victims": _OBJ, "stations": _OBJ,
                     "starts": _OBJ, "links": _OBJ},
    "bjot.Status": {**_T, "r": _INT, "seq": _INT, "x": _INT, "y": _INT, "b": _NUM, "s": _STR, "ti": _INT, "v": _INT,
                    "steps": _INT, "e": _NUM, "rescued": _INTS},
    "bjot.Event": {**_T, "r": _INT, "seq": _INT, "kind": _STR, "target": _INT, "x": _INT, "y": _INT, "b": _NUM,
                   "reason": _STR, "need": _NUM, "home": _NUM},
    "bjot.Tasks": {**_T, "r": _INT, "ap": _INT, "v": _INT, "targets": _INTS},
    "bjot.Plan": {**_T, "ap": _INT, "v": _INT, "algorithm": _STR, "groups": _INTS,
                  "seqs": {"type": "array", "items": _INTS}},
    "bjot.Knowledge": {**_T, "r": _INT, "seq": _INT, "obs": _INTS, "free": _INTS},
    "bjot.ModelManifest": {**_T, "r": _INT, "ver": _INT, "codec": _STR, "bytes": _INT, "chunks": _INT,
                           "parity": _INT},
    "bjot.Uploads": {**_T, "uploads": {"type": "array", "items": _OBJ}},
    "bjot.Bytes": {**_T, "links": _OBJ, "types": _OBJ},
    "bjot.Control": {**_T, "kind": _STR, "reason": _STR, "rescued": _INT, "total": _INT},
    "bjot.Collected": {**_T, "role": _STR, "id": _INT},
    "bjot.Final": {**_T, "stop_reason": _STR, "completed": _BOOL, "rescued": _INT, "total": _INT, "wall_s": _NUM,
                   "given_up": _OBJ, "missed": _OBJ, "links": _OBJ, "types": _OBJ,
                   "models": {"type": "array", "items": _OBJ}, "collector_offered_bytes": _INT},
}

#: record kind -> (topic, schema); robot records go to /robot/<rid>/... (see `topic_of`)
TOPIC_OF_KIND: dict[str, tuple[str, str]] = {
    "init": ("/mission", "bjot.Mission"), "status": ("/robot/{r}/status", "bjot.Status"),
    "event": ("/events", "bjot.Event"), "tasks": ("/tasks", "bjot.Tasks"), "plan": ("/plans", "bjot.Plan"),
    "know": ("/knowledge", "bjot.Knowledge"), "model": ("/models", "bjot.ModelManifest"),
    "uploads": ("/uploads", "bjot.Uploads"), "bytes": ("/bytes", "bjot.Bytes"), "control": ("/control", "bjot.Control"),
    "metrics": ("/collected", "bjot.Collected"), "final": ("/final", "bjot.Final"),
}


def _stamp(w: float) -> dict[str, int]:
    ns = int(round(w * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _grid(cells: bytes, width: int, w: float) -> dict[str, Any]:
    """A foxglove.Grid of uint8 cells, row 0 first; the pose puts cell (0, 0) at the origin."""
    return {"timestamp": _stamp(w), "frame_id": FRAME,
            "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "column_count": width, "cell_size": {"x": 1.0, "y": 1.0}, "row_stride": width, "cell_stride": 1,
            "fields": [{"name": "value", "offset": 0, "type": 1}],  # 1 = UINT8 (foxglove.NumericType)
            "data": base64.b64encode(cells).decode()}


def _pose(x: int, y: int, w: float) -> dict[str, Any]:
    return {"timestamp": _stamp(w), "frame_id": FRAME,
            "pose": {"position": {"x": x + 0.5, "y": y + 0.5, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


class _Channels:
    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.seq = 0

    def channel(self, topic: str, schema: str) -> int:
        if topic not in self.channels:
            if schema not in self.schemas:
                body = FOXGLOVE_SCHEMAS.get(schema) or {"type": "object", "properties": BJOT_SCHEMAS[schema]}
                self.schemas[schema] = self.writer.register_schema(schema, "jsonschema", json.dumps(body).encode())
            self.channels[topic] = self.writer.register_channel(topic, "json", self.schemas[schema])
        return self.channels[topic]

    def put(self, topic: str, schema: str, w: float, message: dict[str, Any]) -> None:
        ns = int(round(w * 1e9))
        self.seq += 1
        self.writer.add_message(self.channel(topic, schema), log_time=ns, publish_time=ns, sequence=self.seq,
                                data=json.dumps(message, separators=(",", ":")).encode())


def topic_of(record: dict[str, Any]) -> tuple[str, str] | None:
    spec = TOPIC_OF_KIND.get(record["k"])
    if spec is None:
        return None
    topic, schema = spec
    return topic.format(r=record.get("r", 0)), schema


def write_mcap(path: Path, records: Iterable[dict[str, Any]]) -> list[str]:
    """Write the records (the init record first) as an MCAP file; returns its topics."""
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="bjot")
        ch = _Channels(writer)
        known = bytearray()
        width = 0
        next_knowledge = 0.0
        changed = False
        last_w = 0.0
        for rec in records:
            w = float(rec["w"])
            if rec["k"] == "init":
                width = int(rec["width"])
                cells = bytes(100 if c == "1" else 0 for row in rec["grid"] for c in row)
                ch.put("/map", "foxglove.Grid", w, _grid(cells, width, w))
                known = bytearray(len(cells))
            spec = topic_of(rec)
            if spec is not None:
                ch.put(*spec, w, {k: v for k, v in rec.items() if k != "k"})
            if rec["k"] == "status":
                ch.put(f"/robot/{rec['r']}/pose", "foxglove.PoseInFrame", w, _pose(rec["x"], rec["y"], w))
            elif rec["k"] == "know" and width:
                # the AP's knowledge map: 0 unknown, 50 free, 100 obstacle; at most one grid a second
                for flat, value in ((rec["free"], 50), (rec["obs"], 100)):
                    for i in range(0, len(flat) - 1, 2):
                        c = flat[i + 1] * width + flat[i]
                        if value == 100 or known[c] == 0:
                            known[c] = value
                changed = True
            if changed and rec["t"] >= next_knowledge:
                ch.put("/knowledge_map", "foxglove.Grid", w, _grid(bytes(known), width, w))
                next_knowledge, changed = rec["t"] + KNOWLEDGE_EVERY_S, False
            last_w = w
        if changed:  # the last change, however soon after the one before
            ch.put("/knowledge_map", "foxglove.Grid", last_w, _grid(bytes(known), width, last_w))
        writer.finish()
    return sorted(ch.channels)
