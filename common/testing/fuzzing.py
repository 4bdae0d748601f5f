"""Fuzzing support for the one network decoder (`common.wire.decode`) and the model-chunk paths: random valid
messages, mutators, and the checks every accepted input must pass (`InvariantViolation` names a broken one). Shared
by tests/test_fuzz_properties.py and benchmarks/fuzz_wire.py; the contract under test: docs/reliability.md,
"Fuzzing support".
"""

from __future__ import annotations

import math
import random
import re
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import msgpack
import numpy as np

from common import wire
from common.chunks import (
    RECOVERY_METHODS,
    ChunkOutcome,
    ModelAssembler,
    ModelRecoveryError,
    blob_hash,
    chunk_weight_range,
    decode_blob,
    encode_model,
    flatten_tensors,
    recover,
    unflatten,
)
from common.wire import (
    MAX_CHUNK_PAYLOAD,
    MAX_CHUNKS,
    U16_MAX,
    U32_MAX,
    Codec,
    ControlMessage,
    EventKind,
    EventMessage,
    KnowledgeMessage,
    Message,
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
)


class InvariantViolation(AssertionError):
    """An input was accepted although it breaks a documented invariant (a fuzzing finding).

    `gap` names a known, documented design gap (docs/reliability.md) rather than a plain bug, so that
    fuzzers can count it apart. None is open at present: the two found so far, "manifest-not-hashed" and
    "chunk-crc-excludes-header", are fixed (docs/reliability.md), so hitting either is a plain finding now."""

    def __init__(self, what: str, gap: str = "") -> None:
        super().__init__(what)
        self.gap = gap


def _require(ok: bool, what: str, gap: str = "") -> None:
    if not ok:
        raise InvariantViolation(what, gap)


# --------------------------------------------------------------------------- random valid messages

_EDGE_U16 = (0, 1, 0x7F, 0x80, 0xFF, 0x100, U16_MAX - 1, U16_MAX)
_EDGE_U32 = (0, 1, 0x7F, 0x80, U16_MAX, U16_MAX + 1, U32_MAX - 1, U32_MAX)


def _uint(rnd: random.Random, hi: int, edges: Sequence[int] = ()) -> int:
    """A uint in [0, hi], often a boundary value (msgpack changes its int width at 0x7f, 0xff, 0xffff, ...)."""
    usable = [e for e in edges if e <= hi]
    if usable and rnd.random() < 0.3:
        return rnd.choice(usable)
    return rnd.randint(0, hi) if rnd.random() < 0.5 else rnd.randint(0, min(hi, 300))


def _float(rnd: random.Random, hi: float = 1e6) -> float:
    if rnd.random() < 0.2:
        return rnd.choice((0.0, 1.0, 100.0, 0.1, hi))
    return rnd.uniform(0.0, hi)


def _name(rnd: random.Random, alphabet: str, lo: int, hi: int) -> str:
    return "".join(rnd.choice(alphabet) for _ in range(rnd.randint(lo, hi)))


def _cells(rnd: random.Random, width: int, height: int, n_max: int) -> np.ndarray:
    n = rnd.randint(0, n_max)
    return np.array([[rnd.randrange(width), rnd.randrange(height)] for _ in range(n)], dtype=np.int64).reshape(-1, 2)


def _counters(rnd: random.Random, depth: int = 0) -> Any:
    pick = rnd.randrange(8 if depth < 3 else 6)
    if pick == 0:
        return None
    if pick == 1:
        return rnd.random() < 0.5
    if pick == 2:
        return rnd.choice((0, -1, 1, U32_MAX, -(2**63), 2**64 - 1, rnd.randint(-1000, 1000)))
    if pick == 3:
        return rnd.choice((0.0, -1.5, 1e300, rnd.uniform(-1e6, 1e6)))
    if pick in (4, 5):
        return _name(rnd, "abcxyz _-é", 0, 6)
    if pick == 6:
        return [_counters(rnd, depth + 1) for _ in range(rnd.randint(0, 3))]
    return {_name(rnd, "abcdef_", 1, 5): _counters(rnd, depth + 1) for _ in range(rnd.randint(0, 3))}


def _poi(rnd: random.Random) -> PoiMessage:
    w, h = rnd.randint(1, 300) if rnd.random() < 0.8 else U16_MAX, rnd.randint(1, 300)
    return PoiMessage(_uint(rnd, U32_MAX, _EDGE_U32), w, h, _cells(rnd, w, h, 12), _cells(rnd, w, h, 4),
                      _signature(rnd))


def _signature(rnd: random.Random) -> bytes:
    """An optional signature field (docs/wire.md §1): left out (plain), or 64 bytes (secured; not a valid one)."""
    return rnd.randbytes(64) if rnd.random() < 0.5 else b""


def _tasks(rnd: random.Random) -> TasksMessage:
    targets = [_uint(rnd, U16_MAX, _EDGE_U16) for _ in range(rnd.randint(0, 12))]
    return TasksMessage(_uint(rnd, U16_MAX, _EDGE_U16), _uint(rnd, 255), _uint(rnd, U32_MAX, _EDGE_U32),
                        np.array(targets, dtype=np.int64))


def _status(rnd: random.Random) -> StatusMessage:
    rescued = [_uint(rnd, U16_MAX, _EDGE_U16) for _ in range(rnd.randint(0, 10))]
    return StatusMessage(
        robot_id=_uint(rnd, U16_MAX, _EDGE_U16), seq=_uint(rnd, U32_MAX, _EDGE_U32), x=_uint(rnd, U16_MAX),
        y=_uint(rnd, U16_MAX), battery=_float(rnd, 1e9), state=rnd.choice(list(RobotState)),
        task_index=_uint(rnd, U32_MAX), allocation_version=rnd.choice((-1, _uint(rnd, U32_MAX, _EDGE_U32))),
        steps=_uint(rnd, U32_MAX), energy_used=_float(rnd, 1e12), rescued=np.array(rescued, dtype=np.int64),
        signature=_signature(rnd),
    )


def _event(rnd: random.Random) -> EventMessage:
    return EventMessage(
        robot_id=_uint(rnd, U16_MAX, _EDGE_U16), seq=_uint(rnd, U32_MAX, _EDGE_U32), kind=rnd.choice(list(EventKind)),
        target_id=rnd.choice((-1, _uint(rnd, U16_MAX - 1))), x=_uint(rnd, U16_MAX), y=_uint(rnd, U16_MAX),
        battery=_float(rnd, 1e9), steps=_uint(rnd, U32_MAX), path_length=_float(rnd), time_s=_float(rnd, 2e9),
        signature=_signature(rnd),
    )


def _knowledge(rnd: random.Random) -> KnowledgeMessage:
    w = rnd.choice((1, 2, 48, 300, U16_MAX))
    h = rnd.choice((1, 3, 48, 300, U16_MAX))
    expedition = rnd.choice(((), (_uint(rnd, U16_MAX), rnd.randrange(len(wire.EXPEDITION_STATES)))))
    return KnowledgeMessage(_uint(rnd, U16_MAX), _uint(rnd, U32_MAX), w, h, _cells(rnd, w, h, 16),
                            _cells(rnd, w, h, 8), expedition=expedition)


def _plan(rnd: random.Random) -> PlanMessage:
    n_robots = rnd.randint(0, 8)
    groups = [rnd.randint(0, 255) for _ in range(n_robots)]
    seqs = [[_uint(rnd, U16_MAX, _EDGE_U16) for _ in range(rnd.randint(0, 4))] for _ in range(n_robots)]
    algorithm = _name(rnd, "abcXYZ019_.-", 1, 32)
    return PlanMessage.from_sequences(_uint(rnd, 255), _uint(rnd, U32_MAX, _EDGE_U32), algorithm,
                                      np.array(groups, dtype=np.int64), seqs)


def _tensor_specs(rnd: random.Random, max_weights: int) -> list[tuple[str, tuple[int, ...], str]]:
    specs, names = [], set()
    for _ in range(rnd.randint(1, 4)):
        name = _name(rnd, "wbW0129_.:/-", 1, 8)
        if name in names:
            continue
        names.add(name)
        ndim = rnd.randint(0, 3)
        shape = tuple(rnd.randint(1, 5) for _ in range(ndim))
        if math.prod(shape) > max_weights:
            shape = (1,)
        specs.append((name, shape, rnd.choice(wire.TENSOR_DTYPES)))
    return specs


def _manifest(rnd: random.Random) -> ModelManifest:
    codec = rnd.choice(list(Codec))
    specs = _tensor_specs(rnd, 64)
    total = sum(math.prod(s) for _, s, _ in specs) * codec.element_size
    chunk_size = codec.element_size * rnd.randint(1, 16) if rnd.random() < 0.9 else MAX_CHUNK_PAYLOAD
    chunk_count = -(-total // chunk_size)
    fec_k, fec_m = (0, 0) if rnd.random() < 0.5 else (k := rnd.randint(1, 8), rnd.randint(k + 1, 12))
    scales = [rnd.choice((1e-30, 1.0, 3.4e38, rnd.uniform(1e-6, 10.0))) for _ in specs] if codec == Codec.int8 else []
    return ModelManifest(
        robot_id=_uint(rnd, U16_MAX, _EDGE_U16), model_version=_uint(rnd, U32_MAX, _EDGE_U32), codec=codec,
        tensors=specs, scales=np.array(scales, dtype=np.float64), total_bytes=total, chunk_size=chunk_size,
        chunk_count=chunk_count, blob_hash=rnd.randbytes(16), fec_k=fec_k, fec_m=fec_m, source_time=_float(rnd, 2e9),
    )


def _chunk(rnd: random.Random) -> ModelChunk:
    size = rnd.choice((1, 2, 4, 1024)) if rnd.random() < 0.9 else MAX_CHUNK_PAYLOAD
    return ModelChunk.make(_uint(rnd, U16_MAX, _EDGE_U16), _uint(rnd, U32_MAX, _EDGE_U32),
                           _uint(rnd, MAX_CHUNKS - 1, _EDGE_U16), rnd.randbytes(size), rnd.random() < 0.3)


def _repair(rnd: random.Random) -> RepairRequest:
    missing = sorted({_uint(rnd, U16_MAX, _EDGE_U16) for _ in range(rnd.randint(0, 10))})
    return RepairRequest(_uint(rnd, U16_MAX), _uint(rnd, U32_MAX, _EDGE_U32), np.array(missing, dtype=np.int64))


def _metrics(rnd: random.Random) -> MetricsMessage:
    counters = {_name(rnd, "abcdefgh_", 1, 6): _counters(rnd) for _ in range(rnd.randint(0, 5))}
    return MetricsMessage(_name(rnd, "abcdefghijklmnopqrstuvwxyz_", 1, 16), _uint(rnd, U16_MAX), _uint(rnd, U32_MAX),
                          _name(rnd, "host-1.é", 0, 12), counters)


def _control(rnd: random.Random) -> ControlMessage:
    total = _uint(rnd, U32_MAX, _EDGE_U32)
    return ControlMessage(rnd.choice(list(wire.ControlKind)), rnd.randint(0, min(total, 1000)), total,
                          _name(rnd, "stop all rescued é", 0, 40), rnd.choice(["ap", "launcher", "scanner"]),
                          _uint(rnd, U16_MAX, _EDGE_U16), rnd.randint(1, U32_MAX))


BUILDERS: dict[type[Message], Callable[[random.Random], Message]] = {
    PoiMessage: _poi, TasksMessage: _tasks, StatusMessage: _status, EventMessage: _event,
    KnowledgeMessage: _knowledge, PlanMessage: _plan, ModelManifest: _manifest, ModelChunk: _chunk,
    RepairRequest: _repair, MetricsMessage: _metrics, ControlMessage: _control,
}  # fmt: skip
assert set(BUILDERS) == set(wire.MESSAGE_TYPES), "every wire message type needs a builder"


def random_message(rnd: random.Random, kind: type[Message] | None = None) -> Message:
    """A valid message of `kind` (or of a random type) with boundary-heavy random fields."""
    cls = kind or rnd.choice(wire.MESSAGE_TYPES)
    return BUILDERS[cls](rnd)


def seed_corpus(rnd: random.Random, per_type: int = 3) -> list[bytes]:
    """Wire bytes of `per_type` random valid messages of every type (the fuzzer's starting inputs)."""
    return [encode(random_message(rnd, cls)) for cls in wire.MESSAGE_TYPES for _ in range(per_type)]


# --------------------------------------------------------------------------- invariants of accepted messages

_ALGORITHM = re.compile(r"[A-Za-z0-9_.\-]{1,32}")
_TENSOR_NAME = re.compile(r"[A-Za-z0-9_.:/\-]{1,64}")
_ROLE = re.compile(r"[a-z_]{1,16}")


def _array(msg: Message, name: str, dtype: str, cols: int = 1) -> np.ndarray:
    a = getattr(msg, name)
    _require(isinstance(a, np.ndarray), f"{msg.TYPE_NAME}.{name} is not an ndarray")
    _require(a.dtype == np.dtype(dtype), f"{msg.TYPE_NAME}.{name} has dtype {a.dtype}, not {dtype}")
    want_ndim = 1 if cols == 1 else 2
    _require(a.ndim == want_ndim and (cols == 1 or a.shape[1] == cols), f"{msg.TYPE_NAME}.{name} shape {a.shape}")
    _require(not a.flags.writeable, f"{msg.TYPE_NAME}.{name} is writeable")
    return a


def _in_grid(cells: np.ndarray, width: int, height: int) -> bool:
    return not len(cells) or (int(cells[:, 0].max()) < width and int(cells[:, 1].max()) < height)


def _ints(msg: Message, **ranges: tuple[int, int]) -> None:
    for name, (lo, hi) in ranges.items():
        v = getattr(msg, name)
        _require(type(v) is int and lo <= v <= hi, f"{msg.TYPE_NAME}.{name} = {v!r} outside [{lo}, {hi}]")


def _floats(msg: Message, single: Sequence[str] = (), hi: float = math.inf, names: Sequence[str] = ()) -> None:
    for name in (*single, *names):
        v = getattr(msg, name)
        _require(type(v) is float and math.isfinite(v) and 0.0 <= v <= hi, f"{msg.TYPE_NAME}.{name} = {v!r}")
        if name in single:
            _require(float(np.float32(v)) == v, f"{msg.TYPE_NAME}.{name} = {v!r} is not a float32 value")


def _strictly_increasing(a: np.ndarray) -> bool:
    return bool(np.all(np.diff(a.astype(np.int64)) > 0))


def _counters_ok(v: Any, depth: int) -> bool:
    if v is None or type(v) in (bool, str):
        return True
    if type(v) is int:
        return -(2**63) <= v <= 2**64 - 1
    if type(v) is float:
        return math.isfinite(v)
    if depth >= wire.MAX_COUNTERS_DEPTH:
        return False
    if type(v) is list:
        return all(_counters_ok(x, depth + 1) for x in v)
    if type(v) is dict:
        return all(type(k) is str and _counters_ok(x, depth + 1) for k, x in v.items())
    return False


def check_message(msg: Message) -> None:
    """Every limit of docs/wire.md for `msg`, checked independently of the decoder's validators."""
    _require(type(msg) in wire.MESSAGE_TYPES, f"{type(msg).__name__} is not a wire message type")
    if isinstance(msg, PoiMessage):
        _ints(msg, version=(0, U32_MAX), width=(1, U16_MAX), height=(1, U16_MAX))
        v, s = _array(msg, "victims", "uint16", 2), _array(msg, "stations", "uint16", 2)
        _require(_in_grid(v, msg.width, msg.height) and _in_grid(s, msg.width, msg.height), "poi: PoI off the map")
        _require(len(v) + len(s) <= U16_MAX, "poi: too many PoIs")
    elif isinstance(msg, TasksMessage):
        _ints(msg, robot_id=(0, U16_MAX), ap_id=(0, 255), allocation_version=(0, U32_MAX))
        _array(msg, "targets", "uint16")
    elif isinstance(msg, StatusMessage):
        _ints(msg, robot_id=(0, U16_MAX), seq=(0, U32_MAX), x=(0, U16_MAX), y=(0, U16_MAX), task_index=(0, U32_MAX),
              allocation_version=(-1, U32_MAX), steps=(0, U32_MAX))
        _require(isinstance(msg.state, RobotState), "status.state is not a RobotState")
        _floats(msg, single=("battery",), hi=1e9)
        _floats(msg, names=("energy_used",))
        _require(_strictly_increasing(_array(msg, "rescued", "uint16")), "status.rescued is not sorted and unique")
    elif isinstance(msg, EventMessage):
        _ints(msg, robot_id=(0, U16_MAX), seq=(0, U32_MAX), target_id=(-1, U16_MAX - 1), x=(0, U16_MAX),
              y=(0, U16_MAX), steps=(0, U32_MAX))
        _require(isinstance(msg.kind, EventKind), "event.kind is not an EventKind")
        _floats(msg, single=("battery",), hi=1e9)
        _floats(msg, names=("path_length", "time_s"))
    elif isinstance(msg, KnowledgeMessage):
        _ints(msg, robot_id=(0, U16_MAX), seq=(0, U32_MAX), width=(1, U16_MAX), height=(1, U16_MAX))
        for name in ("obstacles", "free"):
            cells = _array(msg, name, "uint16", 2)
            _require(len(cells) <= wire.MAX_CELLS, f"knowledge.{name}: too many cells")
            _require(_in_grid(cells, msg.width, msg.height), f"knowledge.{name}: cell off the grid")
            idx = cells[:, 1].astype(np.int64) * msg.width + cells[:, 0]
            _require(_strictly_increasing(idx), f"knowledge.{name} is not row-major sorted and unique")
        expedition = _array(msg, "expedition", "uint16")
        _require(len(expedition) in (0, 2) and (not len(expedition) or expedition[1] < len(wire.EXPEDITION_STATES)),
                 "knowledge.expedition is neither empty nor (station, state)")
    elif isinstance(msg, PlanMessage):
        _ints(msg, ap_id=(0, 255), allocation_version=(0, U32_MAX))
        _require(type(msg.algorithm) is str and bool(_ALGORITHM.fullmatch(msg.algorithm)), "plan.algorithm")
        groups, targets = _array(msg, "groups", "uint8"), _array(msg, "targets", "uint16")
        off = _array(msg, "offsets", "uint16").astype(np.int64)
        _require(len(off) == len(groups) + 1 and off[0] == 0 and off[-1] == len(targets)
                 and bool(np.all(np.diff(off) >= 0)), "plan.offsets do not cut targets into one range per robot")
    elif isinstance(msg, ModelManifest):
        _check_manifest(msg)
    elif isinstance(msg, ModelChunk):
        _ints(msg, robot_id=(0, U16_MAX), model_version=(0, U32_MAX), chunk_index=(0, MAX_CHUNKS - 1),
              crc32=(0, U32_MAX))
        _require(type(msg.is_parity) is bool, "model_chunk.is_parity is not a bool")
        _require(type(msg.payload) is bytes and 1 <= len(msg.payload) <= MAX_CHUNK_PAYLOAD, "model_chunk.payload")
        ids = struct.pack("<HIHB", msg.robot_id, msg.model_version, msg.chunk_index, msg.is_parity)
        _require(zlib.crc32(ids + msg.payload) == msg.crc32, "model_chunk: CRC32 does not match its ids and payload")
    elif isinstance(msg, RepairRequest):
        _ints(msg, robot_id=(0, U16_MAX), model_version=(0, U32_MAX))
        _require(_strictly_increasing(_array(msg, "missing", "uint16")), "repair_request.missing not increasing")
    elif isinstance(msg, MetricsMessage):
        _ints(msg, role_id=(0, U16_MAX), pid=(0, U32_MAX))
        _require(type(msg.role) is str and bool(_ROLE.fullmatch(msg.role)), "metrics.role")
        _require(type(msg.host) is str and len(msg.host) <= 255, "metrics.host")
        _require(type(msg.counters) is dict and _counters_ok(msg.counters, 0), "metrics.counters")
    elif isinstance(msg, ControlMessage):
        _ints(msg, victims_rescued=(0, U32_MAX), victims_total=(0, U32_MAX))
        _require(isinstance(msg.kind, wire.ControlKind), "control.kind")
        _require(msg.victims_rescued <= msg.victims_total, "control: more rescued than total")
        _require(type(msg.reason) is str and len(msg.reason) <= 256, "control.reason")
        _ints(msg, sender_id=(0, U16_MAX), seq=(1, U32_MAX))
        _require(type(msg.sender_role) is str and bool(_ROLE.fullmatch(msg.sender_role)), "control.sender_role")


def _check_manifest(m: ModelManifest) -> None:
    _ints(m, robot_id=(0, U16_MAX), model_version=(0, U32_MAX), total_bytes=(1, U32_MAX),
          chunk_size=(1, MAX_CHUNK_PAYLOAD), chunk_count=(1, MAX_CHUNKS), fec_k=(0, 255), fec_m=(0, 255))
    _require(isinstance(m.codec, Codec), "model_manifest.codec")
    _floats(m, names=("source_time",))
    _require(type(m.blob_hash) is bytes and len(m.blob_hash) == 16, "model_manifest.blob_hash is not 16 bytes")
    _require(isinstance(m.tensors, tuple) and 1 <= len(m.tensors) <= wire.MAX_TENSORS, "model_manifest.tensors")
    n = 0
    for t in m.tensors:
        _require(bool(_TENSOR_NAME.fullmatch(t.name)) and t.dtype in wire.TENSOR_DTYPES, f"tensor {t!r}")
        _require(len(t.shape) <= wire.MAX_TENSOR_NDIM and all(type(d) is int and 1 <= d <= U32_MAX for d in t.shape),
                 f"tensor {t.name!r} shape {t.shape}")
        n += math.prod(t.shape)
    _require(len({t.name for t in m.tensors}) == len(m.tensors), "model_manifest: tensor names not unique")
    esize = {Codec.fp32: 4, Codec.fp16: 2, Codec.int8: 1}[m.codec]
    _require(m.total_bytes == n * esize, "model_manifest.total_bytes != weights x element size")
    _require(m.chunk_size % esize == 0, "model_manifest.chunk_size not a multiple of the element size")
    _require(m.chunk_count == -(-m.total_bytes // m.chunk_size), "model_manifest.chunk_count")
    scales = _array(m, "scales", "float32")
    _require(len(scales) == (len(m.tensors) if m.codec == Codec.int8 else 0), "model_manifest: scale count")
    _require(bool(np.all(np.isfinite(scales)) and np.all(scales > 0)), "model_manifest.scales not finite and > 0")
    fec = (m.fec_k, m.fec_m)
    _require(fec == (0, 0) or 1 <= m.fec_k < m.fec_m, f"model_manifest: FEC {fec}")
    parity = (-(-m.chunk_count // m.fec_k) * (m.fec_m - m.fec_k)) if m.fec_k else 0
    _require(m.chunk_count + parity <= MAX_CHUNKS, "model_manifest: more chunks than uint16 indices")


#: Fields the wire rounds to float32 (their kind says so), per message type: read from the kinds, so it cannot drift.
_SINGLE_FLOATS = {cls: tuple(f.name for f, kind in zip(fields(cls), cls._KINDS, strict=True)
                             if isinstance(kind, wire._Float) and kind.single)
                  for cls in wire.MESSAGE_TYPES}


def _same_content(cls: type[Message], name: str, sent: Any, again: Any) -> bool:
    """Whether a field's msgpack value and its re-encoded value agree, up to the documented normalisations."""
    if type(sent) in (int, float) and type(again) is float:  # float fields: int accepted, f32 fields rounded
        want = float(np.float32(sent)) if name in _SINGLE_FLOATS.get(cls, ()) else float(sent)
        return want == again
    if cls is StatusMessage and name == "rescued":
        a, b = np.frombuffer(sent, "<u2"), np.frombuffer(again, "<u2")
        return bool(np.array_equal(np.unique(a), b))
    return type(sent) is type(again) and sent == again


def check_accepted(data: bytes, msg: Message) -> None:
    """`msg` (= decode(data)) obeys every invariant, re-encodes to the content it was decoded from, and that
    encoding is a fixed point of decode/encode."""
    check_message(msg)
    again = encode(msg)
    _require(decode(again) == msg, f"{msg.TYPE_NAME}: decode(encode(msg)) != msg")
    _require(encode(decode(again)) == again, f"{msg.TYPE_NAME}: encode/decode is not a fixed point")
    values = {f.name: getattr(msg, f.name) for f in fields(msg)}
    _require(type(msg)(**values) == msg, f"{msg.TYPE_NAME}: the Python-side constructor disagrees with decode")
    sent, back = msgpack.unpackb(bytes(data), raw=False), msgpack.unpackb(again, raw=False)
    _require(sent[:2] == back[:2] and len(sent) == len(back), f"{msg.TYPE_NAME}: envelope changed on re-encode")
    for f, a, b in zip(fields(msg)[: len(sent) - 2], sent[2:], back[2:], strict=True):  # optional tail left out
        _require(_same_content(type(msg), f.name, a, b), f"{msg.TYPE_NAME}.{f.name}: decoded {a!r} re-encodes as {b!r}")


def decode_checked(data: bytes) -> Message | None:
    """decode(data) then `check_accepted`; None for a WireError. Any other exception is a finding and propagates."""
    try:
        msg = decode(data)
    except WireError:
        return None
    check_accepted(data, msg)
    return msg


# --------------------------------------------------------------------------- mutators

#: msgpack type bytes whose meaning changes a length or a width, and boundary bytes.
INTERESTING_BYTES = (
    0x00, 0x01, 0x7F, 0x80, 0x8F, 0x90, 0x9F, 0xA0, 0xBF, 0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6, 0xC7, 0xC8,
    0xC9, 0xCA, 0xCB, 0xCC, 0xCD, 0xCE, 0xCF, 0xD0, 0xD3, 0xD4, 0xD8, 0xD9, 0xDA, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF,
    0xE0, 0xFF,
)  # fmt: skip

#: A declared length far beyond the data (and the decoder's limits), for every length-carrying msgpack type.
HUGE_HEADERS = (
    b"\xc4\xff", b"\xc5\xff\xff", b"\xc6\xff\xff\xff\xff", b"\xc6\x00\x04\x00\x01",  # bin 8/16/32, MAX_BIN + 1
    b"\xd9\xff", b"\xda\xff\xff", b"\xdb\xff\xff\xff\xff",  # str 8/16/32
    b"\xdc\xff\xff", b"\xdd\xff\xff\xff\xff", b"\xdd\x00\x00\x10\x01",  # array 16/32, MAX_ARRAY + 1
    b"\xde\xff\xff", b"\xdf\xff\xff\xff\xff",  # map 16/32
    b"\xc9\xff\xff\xff\xff\x01", b"\xc8\xff\xff\x01",  # ext 32/16
)  # fmt: skip

#: Field values of the wrong type or at and beyond every limit, for tree-level mutation.
WRONG_VALUES: tuple[Any, ...] = (
    None, True, False, 0, -1, 1, 255, 256, U16_MAX, U16_MAX + 1, U32_MAX, U32_MAX + 1, 2**63 - 1, 2**64 - 1,
    -(2**63), 0.0, -0.0, -1.0, 0.5, 1e9, 1e39, float("nan"), float("inf"), float("-inf"), "", "x" * 300,
    "\x00", b"", b"\x00", b"\xff" * 3, b"\x00" * 16, b"\x01\x00" * 5, [], [1, 2], {}, {"a": 1}, [[[]]],
)  # fmt: skip


def mutate_bytes(data: bytes, rnd: random.Random, other: bytes | None = None, rounds: int | None = None) -> bytes:
    """1-4 random byte-level edits: bit flips, interesting bytes, inserts, deletes, truncation, duplicated or
    spliced slices, and huge declared lengths."""
    buf = bytearray(data)
    for _ in range(rounds or rnd.randint(1, 4)):
        op = rnd.randrange(9)
        pos = rnd.randint(0, len(buf))
        if op == 0 and buf and pos < len(buf):
            buf[pos] ^= 1 << rnd.randrange(8)
        elif op == 1 and pos < len(buf):
            buf[pos] = rnd.choice(INTERESTING_BYTES)
        elif op == 2:
            buf.insert(pos, rnd.choice(INTERESTING_BYTES) if rnd.random() < 0.5 else rnd.randrange(256))
        elif op == 3 and pos < len(buf):
            del buf[pos : pos + rnd.randint(1, 4)]
        elif op == 4:
            del buf[pos:]
        elif op == 5 and buf:
            start = rnd.randrange(len(buf))
            buf[pos:pos] = buf[start : start + rnd.randint(1, 8)]
        elif op == 6 and other:
            start = rnd.randrange(len(other))
            buf[pos:] = other[start:]
        elif op == 7:
            buf[pos : pos + rnd.randint(0, 5)] = rnd.choice(HUGE_HEADERS)
        elif op == 8 and pos + 4 <= len(buf):  # an int field at a boundary of its width
            buf[pos : pos + 4] = struct.pack("<I", rnd.choice(_EDGE_U32))
    return bytes(buf)


def mutate_fields(data: bytes, rnd: random.Random) -> bytes:
    """Re-pack a valid message with 1-2 fields (or the envelope) replaced by wrong or boundary values,
    or with a binary field bit-flipped / resized. Input that is not a msgpack array gets `mutate_bytes`."""
    try:
        obj = msgpack.unpackb(data, raw=False)
    except Exception:  # not msgpack at all (msgpack raises many types): mutate it as bytes
        return mutate_bytes(data, rnd)
    if type(obj) is not list or not obj:
        return mutate_bytes(data, rnd)
    for _ in range(rnd.randint(1, 2)):
        i = rnd.randrange(len(obj))
        cur = obj[i]
        if isinstance(cur, bytes) and cur and rnd.random() < 0.5:
            b = bytearray(cur)
            pick = rnd.randrange(3)
            if pick == 0:
                b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
            elif pick == 1:
                del b[rnd.randrange(len(b)) :]
            else:
                b += rnd.randbytes(rnd.randint(1, 4))
            obj[i] = bytes(b)
        elif isinstance(cur, int) and not isinstance(cur, bool) and rnd.random() < 0.5:
            obj[i] = cur + rnd.choice((-1, 1, -(2**16), 2**16, 2**32))
        else:
            obj[i] = rnd.choice(WRONG_VALUES)
    if rnd.random() < 0.1:
        obj = obj[: rnd.randrange(len(obj))] if rnd.random() < 0.5 else [*obj, rnd.choice(WRONG_VALUES)]
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):  # a value msgpack cannot hold at all: send the original
        return data


# --------------------------------------------------------------------------- model uploads


@dataclass
class Upload:
    """One model as a robot sends it: the tensors, its manifest and chunks, and their wire bytes."""

    tensors: dict[str, np.ndarray]
    manifest: ModelManifest
    chunks: list[ModelChunk]
    expected: dict[str, np.ndarray]  # what an exact receiver must rebuild (the codec's rounding included)

    @property
    def messages(self) -> list[bytes]:
        """Manifest, then data chunks, then parity chunks, as wire bytes."""
        return [encode(self.manifest), *(encode(c) for c in self.chunks)]


def random_upload(rnd: random.Random, robot_id: int = 1, model_version: int = 1) -> Upload:
    """A small random model (1-3 tensors, <= 64 weights each), a random codec, chunk size and FEC."""
    codec = rnd.choice(list(Codec))
    tensors: dict[str, np.ndarray] = {}
    for i in range(rnd.randint(1, 3)):
        shape = tuple(rnd.randint(1, 8) for _ in range(rnd.randint(1, 2)))
        values = [rnd.uniform(-2.0, 2.0) for _ in range(math.prod(shape))]
        tensors[f"t{i}"] = np.array(values, dtype=rnd.choice(wire.TENSOR_DTYPES)).reshape(shape)
    chunk_size = codec.element_size * rnd.randint(1, 12)
    fec = (0, 0) if rnd.random() < 0.4 else (k := rnd.randint(1, 4), rnd.randint(k + 1, k + 3))
    manifest, chunks = encode_model(tensors, codec, chunk_size, robot_id, model_version, *fec, source_time=1.0)
    blob = b"".join(c.payload for c in chunks if not c.is_parity)
    expected = unflatten(manifest, decode_blob(manifest, blob))
    return Upload(tensors, manifest, chunks, expected)


def same_model(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    """Same tensor names, shapes, dtypes and bit-identical values."""
    return list(a) == list(b) and all(
        a[n].shape == b[n].shape and a[n].dtype == b[n].dtype and a[n].tobytes() == b[n].tobytes() for n in a
    )


@dataclass
class UploadResult:
    """What one `check_upload` saw."""

    outcomes: list[ChunkOutcome]
    result: str  # "exact" (hash verified), "approximate" (peer mean / fallback used) or "refused"
    report: Any = None
    model: dict[str, np.ndarray] | None = None


def check_upload(
    upload: Upload,
    received: Sequence[bytes | ModelManifest | ModelChunk],
    order: Sequence[str] = RECOVERY_METHODS,
    repair: Sequence[bytes | ModelChunk] | None = None,
    peers: Sequence[np.ndarray] | None = None,
    fallback: np.ndarray | None = None,
) -> UploadResult:
    """Feed `received` (any bytes through `add_bytes`; decoded manifests and chunks through `add_manifest` /
    `add_chunk`) to a receiver of `upload`'s robot and version, then `recover`.

    Checks: add_bytes returns a ChunkOutcome for every input; recover returns or raises ModelRecoveryError
    only; its report adds up (lost = filled + unfilled, one method per lost chunk); a hash-verified model
    is exactly the sent one; a model with approximated chunks is never called hash-verified."""
    m = upload.manifest
    asm = ModelAssembler(m.robot_id, m.model_version)
    outcomes = []
    for item in received:
        if isinstance(item, ModelManifest):
            out = asm.add_manifest(item)
        elif isinstance(item, ModelChunk):
            out = asm.add_chunk(item)
        else:
            out = asm.add_bytes(item)
        _require(isinstance(out, ChunkOutcome), f"add_bytes returned {out!r}")
        outcomes.append(out)
    _require(sum(asm.counts[o.value] for o in ChunkOutcome) + asm.counts["manifest"] >= len(received),
             "an input was not counted")
    if asm.manifest is not None:
        check_message(asm.manifest)
    for store in (asm.data, asm.parity):
        _require(all(type(p) is bytes for p in store.values()), "assembler stores a non-bytes payload")

    def repair_cb(missing: list[int]) -> list[bytes | ModelChunk] | None:
        return list(repair) if repair is not None else None

    lost_before = set(asm.missing()) if asm.manifest is not None else None
    conflicts_before = asm.counts["conflict"]
    try:
        model, report = recover(asm, order=order, peers=peers, fallback=fallback,
                                repair=repair_cb if repair is not None else None)
    except ModelRecoveryError as e:
        rep = e.report
        if rep is not None:
            _require(not rep.hash_verified, "a refused model is marked hash-verified")
            if "hash" in str(e):
                _require(not rep.unfilled, "a hash mismatch with unfilled chunks")
            else:
                _require(bool(rep.unfilled) and rep.lost == sum(rep.filled.values()) + len(rep.unfilled),
                         f"refused, yet the report does not add up: lost {rep.lost}, filled {rep.filled}, "
                         f"unfilled {rep.unfilled}")
        return UploadResult(outcomes, "refused", rep)
    _require(not report.unfilled, "recover returned a model with unfilled chunks")
    _require(report.lost == sum(report.filled.values()) == len(report.filled_by),
             f"report does not add up: lost {report.lost}, filled {report.filled}")
    # a repair reply that conflicts with a held chunk drops it during recover: then it is lost (and filled) too
    relost = set(report.filled_by) - (lost_before or set())
    _require(lost_before is not None and lost_before <= set(report.filled_by)
             and (not relost or asm.counts["conflict"] > conflicts_before), "filled chunks != lost chunks")
    approximated = {i for i, how in report.filled_by.items() if how in ("peer_mean", "fallback")}
    if report.hash_verified:
        _require(not approximated, "hash-verified although chunks were approximated")
        _require(asm.manifest is not None and blob_hash(asm.manifest, _blob(asm)) == asm.manifest.blob_hash,
                 "hash flag is wrong")
        if not same_model(model, upload.expected):
            changed = [f.name for f in fields(m) if not _field_equal(getattr(m, f.name), getattr(asm.manifest, f.name))]
            _require(not changed, f"hash verified a model whose manifest was changed in {changed}: wrong weights")
            _require(False, "hash verified, yet the model differs from the one sent")
        return UploadResult(outcomes, "exact", report, model)
    _require(bool(approximated), "not hash-verified although no chunk was approximated")
    flat = flatten_tensors(model, asm.manifest)
    _require(bool(np.all(np.isfinite(flat))), "the recovered model holds non-finite weights")
    return UploadResult(outcomes, "approximate", report, model)


def _field_equal(a: Any, b: Any) -> bool:
    return bool(np.array_equal(a, b)) if isinstance(a, np.ndarray) else bool(a == b)


def _blob(asm: ModelAssembler) -> bytes:
    assert asm.manifest is not None
    return b"".join(asm.data[i] for i in range(asm.manifest.chunk_count))


def kept_chunks_intact(upload: Upload, result: UploadResult) -> bool:
    """Whether every data chunk that was *not* approximated holds the sent weights (for "approximate" results,
    where no hash covers them)."""
    m = upload.manifest
    assert result.model is not None and result.report is not None
    if list(result.model) != list(upload.expected):
        return False
    got, want = flatten_tensors(result.model, m), flatten_tensors(upload.expected, m)
    for i in range(m.chunk_count):
        if result.report.filled_by.get(i) in ("peer_mean", "fallback"):
            continue
        start, stop = chunk_weight_range(m, i)
        if got[start:stop].tobytes() != want[start:stop].tobytes():
            return False
    return True
