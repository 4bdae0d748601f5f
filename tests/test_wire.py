"""Wire formats: golden bytes per message type, round trips, and malformed input that must raise WireError only."""

from __future__ import annotations

import dataclasses
import json
import math
import random
import re
import zlib
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import wire
from common.wire import (
    ChunkCrcError,
    Codec,
    ControlMessage,
    EventMessage,
    KnowledgeMessage,
    MetricsMessage,
    ModelChunk,
    ModelManifest,
    PlanMessage,
    PoiMessage,
    RepairRequest,
    RobotState,
    StatusMessage,
    TasksMessage,
    WireError,
    decode,
    encode,
    message_type_name,
)

# One fixed message per type and its exact bytes (docs/wire.md shows the same dumps).
GOLDEN: dict[str, tuple[wire.Message, str]] = {
    "poi": (
        PoiMessage(version=3, width=48, height=40, victims=[[1, 2], [47, 39], [12, 5]], stations=[[0, 0]]),
        "970101033028c40c010002002f0027000c000500c40400000000",
    ),
    "tasks": (
        TasksMessage(robot_id=2, ap_id=1, allocation_version=7, targets=[5, 0, 48, 300]),
        "960102020107c4080500000030002c01",
    ),
    "status": (
        StatusMessage(robot_id=2, seq=41, x=10, y=20, battery=87.5, state="moving", task_index=1,
                      allocation_version=7, steps=123, energy_used=12.5, rescued=[3, 9]),
        "9d010302290a14ca42af00000101077bcb4029000000000000c40403000900",
    ),
    "event": (
        EventMessage(robot_id=2, seq=42, kind="rescued", target_id=5, x=11, y=20, battery=70.25, steps=130,
                     path_length=9.0, time_s=12.75),
        "9f0104022a01050b14ca428c8000cc82cb4022000000000000cb402980000000000000ca00000000cb0000000000000000",
    ),
    "knowledge": (
        KnowledgeMessage(robot_id=2, seq=43, width=48, height=40, obstacles=[[3, 4], [4, 4], [5, 6]], free=[[3, 5]]),
        "980105022b3028c404c3010060c402f301",
    ),
    "plan": (
        PlanMessage.from_sequences(ap_id=0, allocation_version=7, algorithm="greedy", groups=[0, 1, 0],
                                   sequences=[[5, 0], [], [48]]),
        "9801060007a6677265656479c403000100c406050000003000c4080000020002000300",
    ),
    "model_manifest": (
        ModelManifest(robot_id=2, model_version=1, codec="int8",
                      tensors=[("w", (2, 3), "float32"), ("b", (2,), "float32")], scales=[0.5, 0.25],
                      total_bytes=8, chunk_size=4, chunk_count=2, blob_hash=bytes(range(16)), fec_k=2, fec_m=3,
                      source_time=1700000000.5),
        "9f01070201029293a177a7666c6f61743332c408020000000300000093a162a7666c6f61743332c40402000000c4080000003f"
        "0000803e080402c410000102030405060708090a0b0c0d0e0f0203cb41d954fc40200000c400",
    ),
    "model_chunk": (
        ModelChunk.make(robot_id=2, model_version=1, chunk_index=1, payload=b"\x01\x02\x03\x04"),
        "980108cd0002ce00000001cd0001c2ce9fa9036cc5000401020304",
    ),
    "repair_request": (
        RepairRequest(robot_id=2, model_version=1, missing=[0, 2, 300]),
        "9501090201c406000002002c01",
    ),
    "metrics": (
        MetricsMessage(role="robot", role_id=2, pid=4242, host="h1",
                       counters={"sent": {"status": 10, "bytes": 1234}, "ok": True, "rmse": 0.5, "tags": ["a", 1]}),
        "97010aa5726f626f7402cd1092a2683184a473656e7482a67374617475730aa56279746573cd04d2a26f6bc3a4726d7365cb3fe0"
        "000000000000a47461677392a16101",
    ),
    "control": (
        ControlMessage(kind="mission_complete", victims_rescued=48, victims_total=48, reason="all rescued",
                       sender_role="ap", sender_id=0, seq=1),
        "9b010b013030ab616c6c2072657363756564a261700001cb0000000000000000c400",
    ),
}
NAMES = sorted(GOLDEN)


def raw(name: str) -> list:
    """The golden message as a plain msgpack list, to corrupt field by field."""
    return msgpack.unpackb(bytes.fromhex(GOLDEN[name][1]))


def repack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# --------------------------------------------------------------------------- golden bytes and round trips


@pytest.mark.parametrize("name", NAMES)
def test_golden_bytes(name: str) -> None:
    msg, hexstr = GOLDEN[name]
    assert encode(msg).hex() == hexstr
    assert decode(bytes.fromhex(hexstr)) == msg
    assert message_type_name(msg) == name


def test_every_type_has_a_golden_message() -> None:
    assert {cls.TYPE_NAME for cls in wire.MESSAGE_TYPES} == set(GOLDEN)
    assert len({cls.TYPE_CODE for cls in wire.MESSAGE_TYPES}) == len(wire.MESSAGE_TYPES)
    for cls in wire.MESSAGE_TYPES:  # fixarray header: at most 15 elements, optional trailing fields left out
        assert 2 + len(cls._KINDS) - cls._OPTIONAL_TAIL <= 15


@pytest.mark.parametrize("name", NAMES)
def test_decode_accepts_bytearray_and_memoryview(name: str) -> None:
    data = bytes.fromhex(GOLDEN[name][1])
    assert decode(bytearray(data)) == decode(memoryview(data)) == GOLDEN[name][0]


def test_docs_hex_dumps_are_the_golden_messages() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "wire.md").read_text()
    seen = set()
    for block in re.findall(r"```\n(.*?)```", text, re.S):
        hexes = re.findall(r"^((?:[0-9a-f]{2} )*[0-9a-f]{2})", block, re.M)
        if hexes:
            msg = decode(bytes.fromhex(" ".join(hexes)))
            assert msg == GOLDEN[msg.TYPE_NAME][0]
            seen.add(msg.TYPE_NAME)
    assert seen == set(GOLDEN)


def test_decode_expected_type() -> None:
    data = encode(GOLDEN["tasks"][0])
    assert isinstance(decode(data, TasksMessage), TasksMessage)
    with pytest.raises(WireError, match="expected poi"):
        decode(data, PoiMessage)


def test_round_trip_random_messages() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        w, h = (int(v) for v in rng.integers(1, 2000, 2))
        n = int(rng.integers(0, 300))
        pts = np.stack([rng.integers(0, w, n), rng.integers(0, h, n)], axis=1)
        msgs = [
            PoiMessage(int(rng.integers(0, 2**32)), w, h, pts, pts[: n // 4]),
            KnowledgeMessage(1, 2, w, h, pts, pts[::-1][: n // 3]),
            TasksMessage(3, 1, 9, rng.integers(0, 65535, n)),
            RepairRequest(1, 2, np.unique(rng.integers(0, 65536, n))),
            StatusMessage(1, 2, 3, 4, float(rng.random() * 100), RobotState.stuck, 0, 0, 5, float(rng.random())),
        ]
        for m in msgs:
            assert decode(encode(m)) == m


def test_arrays_are_read_only_and_typed() -> None:
    m = decode(encode(GOLDEN["poi"][0]))
    assert m.victims.dtype == np.uint16 and m.victims.shape == (3, 2)
    with pytest.raises(ValueError):
        m.victims[0, 0] = 5
    with pytest.raises(AttributeError):
        m.width = 3  # type: ignore[misc]
    np.testing.assert_array_equal(m.targets, [[1, 2], [47, 39], [12, 5], [0, 0]])


def test_status_rescued_is_sorted_and_allocation_may_be_none() -> None:
    m = StatusMessage(1, 2, 3, 4, 50.0, "idle", 0, -1, 0, 0.0, rescued=np.array([9, 3, 3]))
    assert m.rescued.tolist() == [3, 9] and m.allocation_version == -1
    assert decode(encode(m)) == m
    assert StatusMessage(1, 2, 3, 4, 50.0, "idle", 0, 0, 0, 0.0).rescued.shape == (0,)


def test_floats_are_rounded_to_their_wire_width() -> None:
    m = StatusMessage(1, 2, 3, 4, 0.1, "idle", 0, 0, 0, 0.1)
    assert m.battery == float(np.float32(0.1)) and m.energy_used == 0.1
    assert decode(encode(m)) == m


def test_knowledge_cells_are_canonical() -> None:
    a = KnowledgeMessage(0, 0, 10, 10, [[5, 5], [1, 0], [5, 5], [0, 1]])
    np.testing.assert_array_equal(a.obstacles, [[1, 0], [0, 1], [5, 5]])
    assert len(a.free) == 0 and a.free.shape == (0, 2)
    assert decode(encode(a)) == a


def test_knowledge_varints_cross_byte_boundaries() -> None:
    # indices chosen so the gaps need 1, 2, 3, 4 and 5 varint bytes
    w = h = 65535
    idx = np.array([0, 200, 200 + 20_000, 200 + 20_000 + 3_000_000, 3_020_200 + 300_000_000, w * h - 1])
    cells = np.stack([idx % w, idx // w], axis=1)
    m = KnowledgeMessage(0, 0, w, h, cells)
    assert decode(encode(m)) == m


def test_plan_sequences() -> None:
    plan = GOLDEN["plan"][0]
    assert [s.tolist() for s in plan.sequences()] == [[5, 0], [], [48]]
    assert plan.sequence(2).tolist() == [48]


# --------------------------------------------------------------------------- sizes


def test_poi_message_size_48_victims_6_stations() -> None:
    rng = np.random.default_rng(1)
    victims, stations = rng.integers(0, 48, (48, 2)), rng.integers(0, 48, (6, 2))
    data = encode(PoiMessage(1, 48, 48, victims, stations))
    as_json = json.dumps({"version": 1, "width": 48, "height": 48, "victims": victims.tolist(),
                          "stations": stations.tolist()}, separators=(",", ":"))
    assert len(data) == 226  # 54 PoIs x 4 B + 10 B header
    assert len(data) <= 4 * 54 + 32 < len(as_json)


def test_knowledge_bytes_per_cell() -> None:
    # cells along a robot's path are clustered: the delta varints cost 1-2 B per cell, not 4 as (x, y) pairs
    rng = np.random.default_rng(3)
    path = np.cumsum(rng.integers(-1, 2, (300, 2)), axis=0) + 24
    path = np.clip(path, 0, 47)
    cells = np.unique(np.concatenate([path + d for d in ((1, 0), (0, 1), (-1, -1))]).clip(0, 47), axis=0)
    msg = KnowledgeMessage(0, 0, 48, 48, cells)
    header = len(encode(KnowledgeMessage(0, 0, 48, 48, [])))
    assert (len(encode(msg)) - header) / len(msg.obstacles) < 1.5


# --------------------------------------------------------------------------- malformed input


@pytest.mark.parametrize(
    "data",
    [b"", b"\xc1", b"\x01", b"\x90", b"\x91\x01", b"\x80", b"\xa3abc", b"\x92\x01\x02\x03", b"\xdd\xff\xff\xff\xff",
     b"\xc6\x7f\xff\xff\xff", b"\xdf\x7f\xff\xff\xff", b"\x91" * 100_000, b"\xd4\x01\x00", b"\x92\x01\xc7\x00\x05"],
)
def test_not_a_message(data: bytes) -> None:
    with pytest.raises(WireError):
        decode(data)


@pytest.mark.parametrize("data", [None, "97", 5, [1, 2], {"a": 1}])
def test_not_bytes(data: object) -> None:
    with pytest.raises(WireError):
        decode(data)  # type: ignore[arg-type]


def test_too_large() -> None:
    with pytest.raises(WireError, match="exceeds"):
        decode(b"\x00" * (wire.MAX_MESSAGE_BYTES + 1))


@pytest.mark.parametrize("name", NAMES)
def test_truncated_and_trailing(name: str) -> None:
    data = bytes.fromhex(GOLDEN[name][1])
    for n in range(len(data)):
        with pytest.raises(WireError):
            decode(data[:n])
    with pytest.raises(WireError):
        decode(data + b"\x00")


@pytest.mark.parametrize("version", [0, 2, -1, 255, "1", True, 1.0, None])
def test_wrong_version(version: object) -> None:
    obj = raw("tasks")
    obj[0] = version
    with pytest.raises(WireError, match="version"):
        decode(repack(obj))


@pytest.mark.parametrize("code", [0, 12, 99, -1, "poi", True, None, 1.0])
def test_unknown_type(code: object) -> None:
    obj = raw("tasks")
    obj[1] = code
    with pytest.raises(WireError, match="type"):
        decode(repack(obj))


@pytest.mark.parametrize("name", NAMES)
def test_wrong_field_count(name: str) -> None:
    obj = raw(name)
    tail = [b""] * type(GOLDEN[name][0])._OPTIONAL_TAIL  # optional fields left out of the golden bytes
    for bad in (obj[:-1], obj + tail + [0], obj[:2]):
        with pytest.raises(WireError, match="fields"):
            decode(repack(bad))


@pytest.mark.parametrize("name", NAMES)
def test_wrong_field_types(name: str) -> None:
    obj = raw(name)
    for i in range(2, len(obj)):
        for bad in (None, [], {1: 1}, "zz" * 3000, -(2**40)):
            mutated = list(obj)
            mutated[i] = bad
            with pytest.raises(WireError):
                decode(repack(mutated))


def test_bool_and_float_are_not_ints() -> None:
    for bad in (True, 2.0):
        obj = raw("tasks")
        obj[2] = bad
        with pytest.raises(WireError, match="robot_id"):
            decode(repack(obj))


def test_str_is_not_bin() -> None:
    obj = raw("tasks")
    obj[5] = "\x05\x00"
    with pytest.raises(WireError, match="bin"):
        decode(repack(obj))


def field(name: str, fname: str) -> int:
    """Index of a field in the wire array."""
    cls = next(c for c in wire.MESSAGE_TYPES if c.TYPE_NAME == name)
    return 2 + [f.name for f in wire.fields(cls)].index(fname)


# (type, field, bad value, error text)
OUT_OF_RANGE = [
    ("poi", "victims", (48).to_bytes(2, "little") + b"\x00\x00", "outside"),
    ("poi", "stations", b"\x00\x00" + (40).to_bytes(2, "little"), "outside"),
    ("poi", "victims", b"\x00\x00\x00", "multiple of 4"),
    ("poi", "width", 0, "outside"),
    ("poi", "width", 70_000, "outside"),
    ("poi", "version", -1, "outside"),
    ("tasks", "robot_id", 65_536, "outside"),
    ("tasks", "ap_id", 256, "outside"),
    ("tasks", "targets", b"\x01\x00\x02", "multiple of 2"),
    ("status", "battery", float("nan"), "finite"),
    ("status", "battery", float("inf"), "finite"),
    ("status", "battery", -1.0, "outside"),
    ("status", "battery", 1e39, "finite"),
    ("status", "state", 7, "RobotState"),
    ("status", "energy_used", -0.5, "outside"),
    ("status", "x", -1, "outside"),
    ("status", "allocation_version", -2, "outside"),
    ("status", "rescued", b"\x01", "multiple of 2"),
    ("event", "target_id", -2, "outside"),
    ("event", "target_id", 65_535, "outside"),
    ("event", "kind", 99, "EventKind"),
    ("event", "path_length", float("nan"), "finite"),
    ("event", "time_s", -1.0, "outside"),
    ("knowledge", "obstacles", bytes([0xC0, 0x0F]), "outside"),  # index 1984 >= 48 * 40
    ("knowledge", "obstacles", b"\x83", "truncated"),
    ("knowledge", "obstacles", b"\x80\x00", "non-minimal"),
    ("knowledge", "obstacles", b"\x80\x80\x80\x80\x80\x01", "longer"),
    ("plan", "offsets", b"\x00\x00\x02\x00\x01\x00\x03\x00", "never decrease"),
    ("plan", "offsets", b"\x00\x00\x02\x00\x02\x00", "robots \\+ 1"),
    ("plan", "offsets", b"\x01\x00\x02\x00\x02\x00\x03\x00", "start at 0"),
    ("plan", "algorithm", "no spaces", "match"),
    ("plan", "algorithm", "", "match"),
    ("model_manifest", "codec", 3, "Codec"),
    ("model_manifest", "total_bytes", 9, "total_bytes"),
    ("model_manifest", "chunk_count", 3, "chunk_count"),
    ("model_manifest", "chunk_size", 61_441, "outside"),
    ("model_manifest", "scales", b"\x00\x00\x00\x3f", "scales"),
    ("model_manifest", "scales", b"\x00\x00\x00\x00\x00\x00\x80\x3e", "> 0"),
    ("model_manifest", "scales", b"\x00\x00\xc0\x7f\x00\x00\x80\x3e", "finite"),
    ("model_manifest", "blob_hash", bytes(15), "16..16"),
    ("model_manifest", "fec_m", 2, "FEC"),
    ("model_manifest", "fec_k", 0, "FEC"),
    ("model_manifest", "tensors", [], "tensors"),
    ("model_manifest", "tensors", [["w", "float32", b"\x08\x00\x00\x00"], ["w", "float32", b""]], "unique"),
    ("model_manifest", "tensors", [["w", "int64", b"\x08\x00\x00\x00"]], "dtype"),
    ("model_manifest", "tensors", [["w", "float32", b"\x00\x00\x00\x00"]], "outside"),
    ("model_manifest", "tensors", [["w", "float32", b"\x08\x00\x00"]], "multiple of 4"),
    ("model_manifest", "tensors", [["", "float32", b"\x08\x00\x00\x00"]], "match"),
    ("model_manifest", "tensors", [["w", "float32"]], "expected"),
    ("model_manifest", "source_time", float("nan"), "finite"),
    ("model_chunk", "chunk_index", 65_536, "outside"),
    ("model_chunk", "chunk_index", -1, "outside"),
    ("model_chunk", "robot_id", 65_536, "outside"),
    ("model_chunk", "model_version", 2**32, "outside"),
    ("model_chunk", "crc32", 2**32, "outside"),
    ("model_chunk", "crc32", -1, "outside"),
    ("model_chunk", "chunk_index", True, "msgpack int"),
    ("model_chunk", "payload", "text", "msgpack bin"),
    ("model_chunk", "payload", b"", "bytes, expected"),
    ("model_chunk", "payload", b"\x00" * (wire.MAX_CHUNK_PAYLOAD + 1), "bytes, expected"),
    ("model_chunk", "is_parity", 0, "bool"),
    ("repair_request", "missing", b"\x02\x00\x01\x00", "increasing"),
    ("repair_request", "missing", b"\x02\x00\x02\x00", "increasing"),
    ("metrics", "role", "Robot", "match"),
    ("metrics", "counters", {"a": float("nan")}, "finite"),
    ("metrics", "counters", {"a": b"bin"}, "bytes"),
    ("metrics", "counters", {"a": {"b": {"c": {"d": {"e": {"f": {"g": {"h": {"i": {"j": {"k": 1}}}}}}}}}}}, "deeper"),
    ("metrics", "counters", {"a": [[[[[[[[[[1]]]]]]]]]]}, "deeper"),
    ("metrics", "counters", {b"k": 1}, "not a str"),
    ("metrics", "counters", {"a": msgpack.ExtType(1, b"x")}, "msgpack"),
    ("control", "victims_rescued", 49, "victims_total"),
    ("control", "kind", 3, "ControlKind"),
    ("control", "reason", "x" * 257, "longer"),
    ("control", "sender_role", "AP", "match"),
    ("control", "sender_role", "", "match"),
    ("control", "sender_id", 65_536, "outside"),
    ("control", "seq", 0, "outside"),
    ("control", "seq", 2**32, "outside"),
    ("control", "signature", bytes(63), "expected 0 or 64"),
    ("control", "signature", bytes(65), "0..64"),
    ("control", "signed_at", -1.0, "outside"),
    ("model_manifest", "signature", bytes(32), "expected 0 or 64"),
]


@pytest.mark.parametrize(("name", "fname", "bad", "match"), OUT_OF_RANGE)
def test_out_of_range(name: str, fname: str, bad: object, match: str) -> None:
    obj = raw(name)
    obj[field(name, fname)] = bad
    with pytest.raises(WireError, match=match):
        decode(repack(obj))


def test_counters_depth_ten_is_allowed() -> None:
    obj = raw("metrics")
    deep = {"a": {"b": {"c": {"d": {"e": {"f": {"g": {"h": {"i": {"j": 1}}}}}}}}}}
    obj[field("metrics", "counters")] = {**deep, "n": None, "l": [1, [2]]}
    assert decode(repack(obj)).counters["a"]["b"]["c"]["d"]["e"]["f"]["g"]["h"]["i"] == {"j": 1}


def test_chunk_crc_mismatch_names_the_chunk() -> None:
    data = bytearray.fromhex(GOLDEN["model_chunk"][1])
    data[-1] ^= 0x01  # a bit flip in the payload
    with pytest.raises(ChunkCrcError) as err:
        decode(bytes(data))
    assert (err.value.robot_id, err.value.model_version, err.value.chunk_index, err.value.is_parity) == (2, 1, 1, False)
    assert isinstance(err.value, WireError)


# The golden chunk's CRC input (docs/wire.md §2.8): robot_id u16, model_version u32, chunk_index u16, is_parity u8,
# little-endian, then the payload.
GOLDEN_CHUNK_CRC_INPUT = "0200" "01000000" "0100" "00" "01020304"


def test_chunk_crc_covers_the_ids_in_the_documented_layout() -> None:
    chunk = GOLDEN["model_chunk"][0]
    assert chunk.crc32 == zlib.crc32(bytes.fromhex(GOLDEN_CHUNK_CRC_INPUT)) == 0x9FA9036C
    assert wire.chunk_crc32(2, 1, 1, False, b"\x01\x02\x03\x04") == chunk.crc32
    text = (Path(__file__).resolve().parent.parent / "docs" / "wire.md").read_text()
    assert " ".join(re.findall("..", GOLDEN_CHUNK_CRC_INPUT)) in text


@pytest.mark.parametrize(("fname", "value"), [("robot_id", 3), ("model_version", 2), ("chunk_index", 0),
                                              ("is_parity", True)])
def test_a_relabelled_chunk_fails_its_crc(fname: str, value: object) -> None:
    """Any id changed with the CRC kept (a relabelled or misrouted chunk) is a CRC failure, not another chunk."""
    obj = raw("model_chunk")
    obj[field("model_chunk", fname)] = value
    with pytest.raises(ChunkCrcError):
        decode(repack(obj))


def test_chunks_at_every_limit_decode_as_constructed() -> None:
    """Model chunks are decoded by a fast path (`common.wire._decode_chunk_fast`): at each field's limits it
    accepts what the constructor accepts, and just past them the generic checks raise (test_out_of_range)."""
    for rid, ver, index, parity, payload in [(0, 0, 0, False, b"\x00"), (65_535, 2**32 - 1, 65_535, True,
                                             b"\xff" * wire.MAX_CHUNK_PAYLOAD), (127, 128, 255, False, b"ab")]:
        chunk = ModelChunk.make(rid, ver, index, payload, parity)
        assert decode(encode(chunk)) == chunk
        obj = msgpack.unpackb(encode(chunk))
        assert obj[2:] == [rid, ver, index, parity, chunk.crc32, payload]


def test_int8_manifest_needs_one_scale_per_tensor_and_others_none() -> None:
    m = GOLDEN["model_manifest"][0]
    kwargs = {f.name: getattr(m, f.name) for f in wire.fields(m)}
    with pytest.raises(WireError, match="scales"):
        ModelManifest(**{**kwargs, "codec": Codec.fp32, "total_bytes": 32, "chunk_count": 8})
    ok = ModelManifest(**{**kwargs, "codec": "fp32", "total_bytes": 32, "chunk_count": 8, "scales": []})
    assert ok.parity_count == 4 and ok.fec_groups == 4 and ok.n_elements == 8
    with pytest.raises(WireError, match="multiple of 4"):
        ModelManifest(**{**kwargs, "codec": "fp32", "total_bytes": 32, "chunk_size": 6, "chunk_count": 6,
                         "scales": []})


def test_python_side_construction_validates() -> None:
    with pytest.raises(WireError):
        PoiMessage(1, 10, 10, [[10, 0]], [])
    with pytest.raises(WireError):
        TasksMessage(1, 1, 1, [-1])
    with pytest.raises(WireError):
        TasksMessage(1, 1, 1, [1.5])
    with pytest.raises(WireError):
        TasksMessage(1, 1, 1, [[1, 2]])
    with pytest.raises(WireError):
        StatusMessage(1, 2, 3, 4, math.nan, "idle", 0, 0, 0, 0.0)
    with pytest.raises(WireError):
        StatusMessage(1, 2, 3, 4, 50.0, "flying", 0, 0, 0, 0.0)
    with pytest.raises(WireError):
        ModelChunk(1, 1, 0, False, 123, b"abc")
    with pytest.raises(WireError):
        MetricsMessage("ap", 0, 1, "h", {"x": object()})
    with pytest.raises(WireError):
        ControlMessage("stop", 0, 0, "\ud800", "launcher", 0, 1)
    with pytest.raises(TypeError):
        encode("not a message")  # type: ignore[arg-type]


def test_numpy_inputs_are_accepted_python_side() -> None:
    m = MetricsMessage("ap", np.int64(1), np.uint32(5), "h", {"a": np.float32(0.5), "b": (np.int64(2), np.bool_(1))})
    assert m.counters == {"a": 0.5, "b": [2, True]} and m.role_id == 1
    assert decode(encode(m)) == m
    crc = zlib.crc32(bytes.fromhex("0100" "01000000" "0000" "00") + b"x")  # robot 1, v1, chunk 0, data
    assert ModelChunk.make(np.int64(1), np.uint32(1), np.int16(0), b"x").crc32 == crc


# --------------------------------------------------------------------------- property tests


def _decode_only_wire_errors(data: bytes) -> None:
    try:
        decode(data)
    except WireError:
        pass


GOLDEN_BYTES = [bytes.fromhex(h) for _, h in GOLDEN.values()]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_wire_error(data: bytes) -> None:
    _decode_only_wire_errors(data)
    _decode_only_wire_errors(b"\x97\x01" + data)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(GOLDEN_BYTES), st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4),
       st.integers(0, 3))
def test_mutated_bytes_raise_only_wire_error(data: bytes, edits: list[tuple[int, int]], op: int) -> None:
    buf = bytearray(data)
    for pos, value in edits:
        pos %= len(buf) + 1
        if op == 0 and pos < len(buf):
            buf[pos] = value
        elif op == 1:
            buf.insert(pos, value)
        elif op == 2 and pos < len(buf):
            del buf[pos]
        elif pos < len(buf):
            buf[pos] ^= 1 << (value % 8)
    _decode_only_wire_errors(bytes(buf))


MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=12),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=4), kids, max_size=4),
    max_leaves=10,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(NAMES), st.integers(0, 20), MSGPACK_VALUES)
def test_mutated_fields_raise_only_wire_error(name: str, index: int, value: object) -> None:
    obj = raw(name)
    obj[index % len(obj)] = value
    _decode_only_wire_errors(repack(obj))


def _generic_decode(data: bytes) -> object:
    """What the generic path (msgpack with its limits, per-field checks) makes of `data`: a message, or the
    WireError's type (the fixed-layout path must agree with it on every input)."""
    try:
        return wire._decode_fields(msgpack.unpackb(data, **wire._UNPACK_LIMITS), None)
    except WireError as e:
        return type(e)
    except Exception:  # not msgpack: decode says WireError
        return WireError


def _decoded(data: bytes) -> object:
    try:
        return decode(data)
    except WireError as e:
        return type(e)


def test_chunks_are_written_in_fixed_widths_and_read_in_any() -> None:
    """docs/wire.md §2.8: encode writes every chunk in one 23-byte head layout, whatever its ids; the same chunk
    in msgpack's smallest widths (another writer) decodes to the same message."""
    for rid, ver, index, parity, payload in [(0, 0, 0, False, b"\x00"), (2, 1, 1, False, b"\x01\x02\x03\x04"),
                                             (65_535, 2**32 - 1, 65_535, True, b"\xff" * wire.MAX_CHUNK_PAYLOAD)]:
        chunk = ModelChunk.make(rid, ver, index, payload, parity)
        data = encode(chunk)
        assert len(data) == 23 + len(payload) and data[:4] == bytes.fromhex("980108cd")
        assert data[6] == 0xCE and data[11] == 0xCD and data[15] == 0xCE and data[20] == 0xC5
        assert msgpack.unpackb(data) == [1, 8, rid, ver, index, parity, chunk.crc32, payload]
        smallest = msgpack.packb([1, 8, rid, ver, index, parity, chunk.crc32, payload], use_bin_type=True)
        assert decode(smallest) == decode(data) == decode(bytearray(data)) == chunk


def test_the_fixed_layout_path_agrees_with_the_generic_decoder_on_every_one_byte_change() -> None:
    """Every byte of a fixed-layout chunk's head set to each of a spread of values (and the message cut or
    extended): decode gives what the generic msgpack path gives, the same message or the same error type."""
    data = encode(ModelChunk.make(300, 70_000, 513, b"\x10\x20\x30\x40\x50\x60\x70\x80"))
    variants = [data[:n] for n in range(len(data))] + [data + b"\x00", data + data]
    for pos in range(24):
        for value in (0x00, 0x01, 0x08, 0x7F, 0x90, 0x98, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6, 0xCC, 0xCD, 0xCE, 0xCF,
                      0xFF, data[pos] ^ 0x01):
            variants.append(data[:pos] + bytes([value]) + data[pos + 1:])
    for v in variants:
        assert _decoded(v) == _generic_decode(v), v.hex()


def test_chunk_crc_seeds_continue_to_each_chunks_crc() -> None:
    """chunk_crc_seeds works the id headers' CRCs out at once (CRC linearity): crc32(payload, seed) is the chunk's
    crc32 for every index of a model, ids at their limits included."""
    rng = random.Random(3)
    for rid, ver in ((0, 0), (65_535, 2**32 - 1), (300, 70_000), (rng.randrange(65_536), rng.randrange(2**32))):
        seeds = wire.chunk_crc_seeds(rid, ver, 65_536)
        for index in (0, 1, 255, 256, 257, 4095, 65_535, *rng.sample(range(65_536), 50)):
            payload = rng.randbytes(rng.randrange(1, 40))
            assert wire.crc32(payload, seeds[index]) == ModelChunk.make(rid, ver, index, payload).crc32


def test_the_fixed_head_reads_a_data_chunk_as_encode_writes_it() -> None:
    """FIXED_CHUNK_HEAD, the receivers' one-unpack reading of a chunk: the start word, the markers, the data flag
    and the fields sit where encode puts them, the payload at CHUNK_HEAD_BYTES."""
    chunk = ModelChunk.make(300, 70_000, 513, b"\x10\x20\x30")
    data = encode(chunk)
    start, rid, m_ver, ver, m_index, index, flags, crc, m_bin, n = wire.FIXED_CHUNK_HEAD.unpack_from(data)
    assert (start, m_ver, m_index, flags, m_bin) == (wire.FIXED_CHUNK_START, 0xCE, 0xCD, wire.FIXED_DATA_FLAGS, 0xC5)
    assert (rid, ver, index, crc, n) == (300, 70_000, 513, chunk.crc32, 3)
    assert data[wire.CHUNK_HEAD_BYTES:] == chunk.payload
    parity = encode(ModelChunk.make(300, 70_000, 513, b"\x10", True))
    assert wire.FIXED_CHUNK_HEAD.unpack_from(parity)[6] != wire.FIXED_DATA_FLAGS


def test_parse_fixed_data_chunk_reads_a_data_chunk_and_declines_the_rest() -> None:
    """parse_fixed_data_chunk, what the AP files chunks from their bytes by: the fields of a data chunk as encode
    writes it; None for a parity chunk, a short or cut message, another encoding of the same chunk, or another
    message."""
    chunk = ModelChunk.make(300, 70_000, 513, b"\x10\x20\x30")
    data = encode(chunk)
    assert wire.parse_fixed_data_chunk(data) == (300, 70_000, 513, chunk.crc32, 3)
    assert wire.parse_fixed_data_chunk(encode(ModelChunk.make(300, 70_000, 513, b"\x10", True))) is None
    assert wire.parse_fixed_data_chunk(data[:-1]) is None  # the payload length no longer matches
    assert wire.parse_fixed_data_chunk(data + b"\x00") is None
    assert wire.parse_fixed_data_chunk(data[:10]) is None  # shorter than the head
    smallest = msgpack.packb([1, ModelChunk.TYPE_CODE, 300, 70_000, 513, False, chunk.crc32, chunk.payload])
    assert decode(smallest) == chunk and wire.parse_fixed_data_chunk(smallest) is None
    request = wire.RepairRequest(300, 70_000, np.array([1, 2], dtype=np.uint16))
    assert wire.parse_fixed_data_chunk(encode(request)) is None


def test_control_of_the_old_layout_is_a_typed_error() -> None:
    """A peer of the layout before sender and seq (4 fields) gets an OldFormatError that says so; any other field
    count is a plain WireError."""
    old = bytes.fromhex("96010b013030ab616c6c2072657363756564")  # mission_complete, 48 of 48, "all rescued"
    with pytest.raises(wire.OldFormatError, match="without sender_role, sender_id and seq"):
        decode(old)
    seven = raw("control")[:9]  # before signed stops: no signed_at, no signature
    with pytest.raises(wire.OldFormatError, match="without signed_at and signature"):
        decode(repack(seven))
    five = raw("control")[:7]
    with pytest.raises(WireError, match="5 fields, expected 9") as info:
        decode(repack(five))
    assert not isinstance(info.value, wire.OldFormatError)


def test_manifest_of_the_old_layout_is_a_typed_error() -> None:
    """A manifest of the layout before signed manifests (12 fields) is named as such."""
    with pytest.raises(wire.OldFormatError, match="without its signature"):
        decode(repack(raw("model_manifest")[:-1]))


#: A secured mission's manifest: signed, with its optional chunk_digests (3 chunks: 2 data, 1 parity), 16 fields in
#: an array 16 (docs/wire.md §2.7 shows the same dump).
SIGNED_MANIFEST_HEX = (
    "dc001001070201029293a177a7666c6f61743332c408020000000300000093a162a7666c6f61743332c40402000000c4080000003f"
    "0000803e080402c410000102030405060708090a0b0c0d0e0f0203cb41d954fc40200000c440" + "aa" * 64 + "c430"
    + bytes(range(48)).hex())


def test_manifest_with_chunk_digests_golden_bytes_and_the_plain_layout_unchanged() -> None:
    """chunk_digests is optional: a plain manifest keeps its 13-field bytes (the golden above); one with digests
    is 14 fields in an array 16, and decodes back to the same message."""
    plain = GOLDEN["model_manifest"][0]
    assert plain.chunk_digests == b""
    signed = dataclasses.replace(plain, signature=b"\xaa" * 64, chunk_digests=bytes(range(48)))
    assert encode(signed).hex() == SIGNED_MANIFEST_HEX
    assert decode(bytes.fromhex(SIGNED_MANIFEST_HEX)) == signed
    assert len(raw("model_manifest")) == 15  # [version, type, 13 fields]: digests left out when empty


@pytest.mark.parametrize("n", [1, 16, 32, 64])
def test_manifest_chunk_digests_must_cover_every_chunk(n: int) -> None:
    fields_ = raw("model_manifest") + [bytes(n)]  # 3 chunks need 48 bytes
    with pytest.raises(WireError, match="chunk_digests of"):
        decode(repack(fields_))


#: A knowledge message with its optional expedition (robot 2 committed to station target 20; docs/wire.md §2).
KNOWLEDGE_EXPEDITION_HEX = "990105022b3028c404c3010060c402f301c40414000100"


def test_knowledge_with_an_expedition_golden_bytes_and_the_plain_layout_unchanged() -> None:
    """expedition is optional: a knowledge message without one keeps its 6-field bytes (the golden above); one with
    it is 7 fields, and decodes back to the same message."""
    plain = GOLDEN["knowledge"][0]
    assert len(plain.expedition) == 0 and len(raw("knowledge")) == 8
    with_it = dataclasses.replace(plain, expedition=[20, 1])
    assert encode(with_it).hex() == KNOWLEDGE_EXPEDITION_HEX
    back = decode(bytes.fromhex(KNOWLEDGE_EXPEDITION_HEX))
    assert back == with_it and back.expedition.tolist() == [20, 1]
    docs = (Path(__file__).resolve().parent.parent / "docs" / "wire.md").read_text()
    spaced = " ".join(KNOWLEDGE_EXPEDITION_HEX[i:i + 2] for i in range(0, len(KNOWLEDGE_EXPEDITION_HEX), 2))
    assert spaced in docs, "docs/wire.md shows the same dump"


@pytest.mark.parametrize(("value", "match"), [([20], "0 or 2"), ([20, 1, 0], "0 or 2|at most 2"),
                                              ([20, 3], "state 3"), ([-1, 0], "range|negative|out of")])
def test_knowledge_expedition_must_be_a_station_and_a_state(value: list[int], match: str) -> None:
    fields_ = raw("knowledge") + [np.asarray(value, dtype=np.int64).astype("<u2").tobytes()
                                  if min(value) >= 0 else b"\xff\xff\xff"]
    with pytest.raises(WireError):
        decode(repack(fields_))
    with pytest.raises(WireError, match=match):
        dataclasses.replace(GOLDEN["knowledge"][0], expedition=value)


def test_an_empty_optional_field_sent_is_refused_one_message_one_encoding() -> None:
    with pytest.raises(WireError, match="empty optional field is left out"):
        decode(repack(raw("model_manifest") + [b""]))


# A signed status and event (docs/wire.md §2.3, §2.4, §5): the plain golden bytes, a bin 8 of 64 bytes (here 0xaa,
# a stand-in signature) and the f64 signing time 1800000000.5; the event's array header becomes array 16.
SIGNED_STATUS_HEX = ("9f010302290a14ca42af00000101077bcb4029000000000000c40403000900c440" + "aa" * 64 +
                     "cb41dad27480200000")
SIGNED_EVENT_HEX = ("dc00110104022a01050b14ca428c8000cc82cb4022000000000000cb402980000000000000ca00000000cb00000000"
                    "00000000c440" + "aa" * 64 + "cb41dad27480200000")


@pytest.mark.parametrize(("name", "hexstr"), [("status", SIGNED_STATUS_HEX), ("event", SIGNED_EVENT_HEX)])
def test_golden_bytes_of_a_signed_status_and_event(name: str, hexstr: str) -> None:
    import dataclasses

    plain = GOLDEN[name][0]
    signed = dataclasses.replace(plain, signature=b"\xaa" * 64, signed_at=1800000000.5)
    assert encode(signed).hex() == hexstr and decode(bytes.fromhex(hexstr)) == signed
    assert encode(plain).hex() == GOLDEN[name][1]  # left out at their defaults: the plain bytes, as before
    # one message, one encoding: a signing time of 0 sent is refused, an empty signature before a time is not
    with pytest.raises(WireError, match="empty optional field is left out"):
        decode(repack(raw(name) + [b"\xaa" * 64, 0.0]))
    timed = dataclasses.replace(plain, signed_at=1800000000.5)
    assert decode(encode(timed)) == timed and len(msgpack.unpackb(encode(timed))) == len(raw(name)) + 2
