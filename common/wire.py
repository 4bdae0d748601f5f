"""Every message that crosses Zenoh in bjot, and the one decoder for bytes from the network.

On the wire a message is one msgpack array ``[FORMAT_VERSION, type_code, field_1, ..., field_n]``
(no map keys); numbers that come in arrays travel as packed little-endian binary (msgpack bin).
`docs/wire.md` gives every field's order, type, unit and limit for third-party decoders.

Python-side each message is a frozen dataclass, validated when built, so an invalid message can
neither be encoded nor decoded. `encode(msg)` gives the bytes; `decode(data)` is the one entry
point for network bytes and raises `WireError` (a `ValueError`) and nothing else.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any, ClassVar, NamedTuple, TypeVar, overload

import msgpack
import numpy as np

# zlib-ng's crc32 is zlib's CRC-32 (the same values; tests check against the standard library's), several times
# faster (docs/history.md): it is computed per chunk on both ends.
from zlib_ng.zlib_ng import crc32

FORMAT_VERSION = 1

#: Limits a decoder enforces before it looks at any field (a message larger than these is malformed).
MAX_MESSAGE_BYTES = 1 << 20
MAX_BIN_BYTES = 262_144
MAX_STR_CHARS = 4096
MAX_ARRAY_LEN = 4096
MAX_MAP_LEN = 4096
#: Model chunk payloads stay well under one 64 KiB UDP datagram (docs/contract.md §11).
MAX_CHUNK_PAYLOAD = 61_440
#: Chunk indices (data then parity) are uint16 on the wire.
MAX_CHUNKS = 65_536
MAX_COUNTERS_DEPTH = 10
MAX_TENSORS = 256
MAX_TENSOR_NDIM = 8
MAX_CELLS = 65_536

U8_MAX = 0xFF
U16_MAX = 0xFFFF
U32_MAX = 0xFFFF_FFFF
U64_MAX = 0xFFFF_FFFF_FFFF_FFFF
I64_MIN = -(1 << 63)


class WireError(ValueError):
    """A message is malformed: not msgpack, wrong version or type, wrong fields, values out of range."""


class OldFormatError(WireError):
    """A message in an earlier layout of its type (a peer running an older bjot): names what changed."""


class ChunkCrcError(WireError):
    """A model chunk's header and payload do not match its CRC32; carries the (untrusted) ids so receivers can
    count it."""

    def __init__(self, robot_id: int, model_version: int, chunk_index: int, is_parity: bool) -> None:
        super().__init__(f"model chunk {chunk_index} of robot {robot_id} v{model_version}: CRC32 mismatch")
        self.robot_id = robot_id
        self.model_version = model_version
        self.chunk_index = chunk_index
        self.is_parity = is_parity


# --------------------------------------------------------------------------- enums (uint on the wire)
# Member names are lower case so they equal the strings used in configs and docs: Codec["int8"].


class RobotState(IntEnum):
    idle = 0
    moving = 1
    rescuing = 2
    charging = 3
    done = 4
    out_of_energy = 5
    stuck = 6


class EventKind(IntEnum):
    arrived = 0
    rescued = 1
    charged = 2
    stuck = 3
    unreachable = 4
    sequence_done = 5
    model_sent = 6


class RefusalReason(IntEnum):
    """Why a robot refused a victim (EventMessage.reason of an `unreachable` event; `none` otherwise)."""

    none = 0
    beyond_reach = 1  # no full battery does it from its nearest station (a proof: known map is a lower bound)
    charge_bound = 2  # robot.max_charges_per_task charging trips spent on it
    step_bound = 3  # robot.max_steps_per_target moves spent on it
    no_path = 4  # no path on the robot's sensed map, or no chain of station hops to it


#: KnowledgeMessage.expedition's states, by code: set out (before its point of no return), committed (past it: the
#: fleet's other expeditions to that station wait for its outcome), stranded on it (robot/expedition.py).
EXPEDITION_STATES = ("out", "committed", "stranded")


class ControlKind(IntEnum):
    stop = 0
    mission_complete = 1
    phase = 2  # the lead AP's phase, for the launcher: reason names it, victims_rescued/_total carry done/total


class Codec(IntEnum):
    fp32 = 0
    fp16 = 1
    int8 = 2

    @property
    def element_size(self) -> int:
        """Bytes per weight in the blob."""
        return _CODEC_SIZE[self]


_CODEC_SIZE = {Codec.fp32: 4, Codec.fp16: 2, Codec.int8: 1}
TENSOR_DTYPES = ("float16", "float32", "float64")


class TensorSpec(NamedTuple):
    """One tensor of a model blob: its name, shape and original dtype (the dtype it decodes back to)."""

    name: str
    shape: tuple[int, ...]
    dtype: str


# --------------------------------------------------------------------------- field kinds
# A kind validates one field three ways: `py` coerces a Python-side value (lenient: numpy scalars,
# lists), `wire` checks a decoded msgpack value strictly (exact msgpack types) and `pack` encodes it.


def _packb(value: Any, single_float: bool = False) -> bytes:
    # packb builds a fresh Packer per call: module-level Packers are not safe across Zenoh callback threads.
    return msgpack.packb(value, use_bin_type=True, use_single_float=single_float)


def _fail(name: str, what: str) -> WireError:
    return WireError(f"{name}: {what}")


class _Kind:
    def py(self, v: Any, name: str) -> Any:
        raise NotImplementedError

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> Any:
        return self.py(v, name)

    def pack(self, v: Any, msg: Message) -> bytes:
        return _packb(v)


@dataclass(frozen=True)
class _Int(_Kind):
    lo: int
    hi: int

    def py(self, v: Any, name: str) -> int:
        if type(v) is int and self.lo <= v <= self.hi:  # the common case, without the generic checks
            return v
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise _fail(name, f"expected an integer, got {type(v).__name__}")
        v = int(v)
        if not self.lo <= v <= self.hi:
            raise _fail(name, f"{v} outside [{self.lo}, {self.hi}]")
        return v

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> int:
        if type(v) is int and self.lo <= v <= self.hi:  # the common case in one test (decoded per model chunk)
            return v
        if type(v) is not int:
            raise _fail(name, f"expected a msgpack int, got {type(v).__name__}")
        return self.py(v, name)


@dataclass(frozen=True)
class _Float(_Kind):
    lo: float | None = 0.0
    hi: float | None = None
    single: bool = False

    def py(self, v: Any, name: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            raise _fail(name, f"expected a number, got {type(v).__name__}")
        f = float(v)
        if self.single:
            with np.errstate(over="ignore"):
                f = float(np.float32(f))
        if not math.isfinite(f):
            raise _fail(name, f"{f} is not finite")
        if (self.lo is not None and f < self.lo) or (self.hi is not None and f > self.hi):
            raise _fail(name, f"{f} outside [{self.lo}, {self.hi}]")
        return f

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> float:
        if type(v) not in (int, float):
            raise _fail(name, f"expected a msgpack float, got {type(v).__name__}")
        return self.py(v, name)

    def pack(self, v: float, msg: Message) -> bytes:
        return _packb(v, single_float=self.single)


class _Bool(_Kind):
    def py(self, v: Any, name: str) -> bool:
        if not isinstance(v, bool | np.bool_):
            raise _fail(name, f"expected a bool, got {type(v).__name__}")
        return bool(v)

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> bool:
        if type(v) is not bool:
            raise _fail(name, f"expected a msgpack bool, got {type(v).__name__}")
        return v


@dataclass(frozen=True)
class _Str(_Kind):
    max_chars: int
    pattern: str | None = None

    def py(self, v: Any, name: str) -> str:
        if not isinstance(v, str):
            raise _fail(name, f"expected a str, got {type(v).__name__}")
        v = str(v)
        if len(v) > self.max_chars:
            raise _fail(name, f"longer than {self.max_chars} characters")
        if self.pattern is not None and not re.fullmatch(self.pattern, v):
            raise _fail(name, f"{v!r} does not match {self.pattern}")
        try:
            v.encode("utf-8")
        except UnicodeEncodeError:
            raise _fail(name, "not encodable as UTF-8") from None
        return v


@dataclass(frozen=True)
class _Bytes(_Kind):
    min_len: int = 0
    max_len: int = MAX_BIN_BYTES

    def py(self, v: Any, name: str) -> bytes:
        if type(v) is bytes and self.min_len <= len(v) <= self.max_len:  # the common case: no copy, no checks
            return v
        if not isinstance(v, bytes | bytearray | memoryview):
            raise _fail(name, f"expected bytes, got {type(v).__name__}")
        v = bytes(v)
        if not self.min_len <= len(v) <= self.max_len:
            raise _fail(name, f"{len(v)} bytes, expected {self.min_len}..{self.max_len}")
        return v

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> bytes:
        if type(v) is bytes and self.min_len <= len(v) <= self.max_len:  # the common case in one test
            return v
        if type(v) is not bytes:
            raise _fail(name, f"expected msgpack bin, got {type(v).__name__}")
        return self.py(v, name)


@dataclass(frozen=True)
class _Enum(_Kind):
    cls: type[IntEnum]

    def py(self, v: Any, name: str) -> IntEnum:
        if isinstance(v, self.cls):
            return v
        try:
            if isinstance(v, str):
                return self.cls[v]
            if isinstance(v, int | np.integer) and not isinstance(v, bool):
                return self.cls(int(v))
        except (KeyError, ValueError):
            pass
        raise _fail(name, f"{v!r} is not a {self.cls.__name__} ({', '.join(m.name for m in self.cls)})")

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> IntEnum:
        if type(v) is not int:
            raise _fail(name, f"expected a msgpack int, got {type(v).__name__}")
        return self.py(v, name)

    def pack(self, v: IntEnum, msg: Message) -> bytes:
        return _packb(int(v))


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class _Array(_Kind):
    """A numpy array packed as little-endian binary; `cols` > 1 gives an (N, cols) array."""

    dtype: str
    cols: int = 1
    max_items: int = U16_MAX
    positive: bool = False

    def _empty(self) -> np.ndarray:
        return _frozen(np.empty((0, self.cols) if self.cols > 1 else (0,), dtype=self.dtype))

    def py(self, v: Any, name: str) -> np.ndarray:
        target = np.dtype(self.dtype)
        try:
            arr = np.asarray(v)
        except (ValueError, TypeError):
            raise _fail(name, "not an array") from None
        if arr.size == 0:
            return self._empty()
        want = (1,) if self.cols == 1 else (2,)
        if (arr.ndim,) != want or (self.cols > 1 and arr.shape[1] != self.cols):
            shape = "(N,)" if self.cols == 1 else f"(N, {self.cols})"
            raise _fail(name, f"shape {arr.shape}, expected {shape}")
        if len(arr) > self.max_items:
            raise _fail(name, f"{len(arr)} items, at most {self.max_items}")
        if target.kind in "iu":
            if arr.dtype.kind not in "iu":
                raise _fail(name, f"expected integers, got dtype {arr.dtype}")
            info = np.iinfo(target)
            lo, hi = int(arr.min()), int(arr.max())
            if lo < info.min or hi > info.max:
                raise _fail(name, f"values [{lo}, {hi}] outside {target} range")
            if self.positive and lo <= 0:
                raise _fail(name, "values must be > 0")
        else:
            if arr.dtype.kind not in "iuf":
                raise _fail(name, f"expected numbers, got dtype {arr.dtype}")
            with np.errstate(over="ignore", invalid="ignore"):
                cast = arr.astype(target)
            if not np.all(np.isfinite(cast)):
                raise _fail(name, "values must be finite")
            if self.positive and not np.all(cast > 0):
                raise _fail(name, "values must be > 0")
            arr = cast
        if arr.dtype == target and not arr.flags.writeable and arr.flags.c_contiguous:
            return arr
        return _frozen(np.array(arr, dtype=target, order="C"))

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> np.ndarray:
        if type(v) is not bytes:
            raise _fail(name, f"expected msgpack bin, got {type(v).__name__}")
        le = np.dtype(self.dtype).newbyteorder("<")
        step = le.itemsize * self.cols
        if len(v) % step:
            raise _fail(name, f"{len(v)} bytes is not a multiple of {step}")
        arr = np.frombuffer(v, dtype=le)
        if self.cols > 1:
            arr = arr.reshape(-1, self.cols)
        return self.py(arr.astype(self.dtype, copy=False), name)

    def pack(self, v: np.ndarray, msg: Message) -> bytes:
        le = np.dtype(self.dtype).newbyteorder("<")
        return _packb(np.ascontiguousarray(v, dtype=le).tobytes())


# --- cells as delta varints (knowledge message)


def _varint_encode(values: np.ndarray) -> bytes:
    """Unsigned LEB128 of each value (values < 2**35), vectorised."""
    v = values.astype(np.uint64)
    if v.size == 0:
        return b""
    nbytes = np.ones(v.size, dtype=np.int64)
    for k in range(1, 5):
        nbytes += v >= (np.uint64(1) << np.uint64(7 * k))
    shifts = (np.arange(5, dtype=np.uint64) * np.uint64(7))[None, :]
    groups = ((v[:, None] >> shifts) & np.uint64(0x7F)).astype(np.uint8)
    more = np.arange(5)[None, :] < (nbytes[:, None] - 1)
    groups |= (more * 0x80).astype(np.uint8)
    keep = np.arange(5)[None, :] < nbytes[:, None]
    return groups[keep].tobytes()


def _varint_decode(data: bytes, name: str, max_items: int) -> np.ndarray:
    a = np.frombuffer(data, dtype=np.uint8)
    if a.size == 0:
        return np.empty(0, dtype=np.uint64)
    if a[-1] & 0x80:
        raise _fail(name, "truncated varint")
    ends = np.flatnonzero(a < 0x80)
    if ends.size > max_items:
        raise _fail(name, f"{ends.size} cells, at most {max_items}")
    starts = np.concatenate(([0], ends[:-1] + 1))
    lens = ends - starts + 1
    if lens.max() > 5:
        raise _fail(name, "varint longer than 5 bytes")
    if np.any((lens > 1) & (a[ends] == 0)):
        raise _fail(name, "non-minimal varint")
    pos = (np.arange(a.size) - np.repeat(starts, lens)).astype(np.uint64)
    contrib = (a & 0x7F).astype(np.uint64) << (pos * np.uint64(7))
    vals = np.zeros(ends.size, dtype=np.uint64)
    np.add.at(vals, np.repeat(np.arange(ends.size), lens), contrib)
    return vals


@dataclass(frozen=True)
class _Cells(_Array):
    """(N, 2) uint16 (x, y) cells; on the wire, row-major linear indices as delta varints (needs width/height)."""

    dtype: str = "uint16"
    cols: int = 2
    max_items: int = MAX_CELLS

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> np.ndarray:
        if type(v) is not bytes:
            raise _fail(name, f"expected msgpack bin, got {type(v).__name__}")
        gaps = _varint_decode(v, name, self.max_items)
        if gaps.size == 0:
            return self._empty()
        # gap_i = idx_i - idx_{i-1} - 1, so indices are strictly increasing by construction
        idx = np.cumsum(gaps) + np.arange(gaps.size, dtype=np.uint64)
        width, height = prior["width"], prior["height"]
        if int(idx[-1]) >= width * height:
            raise _fail(name, f"cell index {int(idx[-1])} outside the {width}x{height} grid")
        return _frozen(np.stack([idx % width, idx // width], axis=1).astype(np.uint16))

    def pack(self, v: np.ndarray, msg: Message) -> bytes:
        idx = v[:, 1].astype(np.uint64) * np.uint64(msg.width) + v[:, 0].astype(np.uint64)
        gaps = np.diff(idx, prepend=np.uint64(0)) - np.uint64(1)
        if idx.size:
            gaps[0] = idx[0]
        return _packb(_varint_encode(gaps))


# --- model tensors and metrics counters

_NAME = r"[A-Za-z0-9_.:/\-]{1,64}"


class _Tensors(_Kind):
    def py(self, v: Any, name: str) -> tuple[TensorSpec, ...]:
        if isinstance(v, str | bytes) or not isinstance(v, list | tuple):
            raise _fail(name, "expected a list of (name, shape, dtype)")
        if not 1 <= len(v) <= MAX_TENSORS:
            raise _fail(name, f"{len(v)} tensors, expected 1..{MAX_TENSORS}")
        out = []
        for i, t in enumerate(v):
            where = f"{name}[{i}]"
            if not isinstance(t, list | tuple) or len(t) != 3:
                raise _fail(where, "expected (name, shape, dtype)")
            tname = _Str(64, _NAME).py(t[0], where + ".name")
            shape = t[1]
            if isinstance(shape, np.ndarray):
                shape = shape.tolist()
            if not isinstance(shape, list | tuple) or len(shape) > MAX_TENSOR_NDIM:
                raise _fail(where, f"shape must be a tuple of at most {MAX_TENSOR_NDIM} dims")
            dims = tuple(_Int(1, U32_MAX).py(d, where + ".shape") for d in shape)
            dtype = _Str(16).py(t[2], where + ".dtype")
            if dtype not in TENSOR_DTYPES:
                raise _fail(where, f"dtype {dtype!r} not one of {TENSOR_DTYPES}")
            out.append(TensorSpec(tname, dims, dtype))
        if len({t.name for t in out}) != len(out):
            raise _fail(name, "tensor names are not unique")
        return tuple(out)

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> tuple[TensorSpec, ...]:
        if type(v) is not list:
            raise _fail(name, "expected a msgpack array")
        specs = []
        for i, t in enumerate(v):
            if type(t) is not list or len(t) != 3 or type(t[0]) is not str or type(t[1]) is not str:
                raise _fail(f"{name}[{i}]", "expected [name str, dtype str, shape bin]")
            shape = _Array("uint32", max_items=MAX_TENSOR_NDIM).wire(t[2], f"{name}[{i}].shape", prior)
            specs.append((t[0], shape.tolist(), t[1]))
        return self.py(specs, name)

    def pack(self, v: tuple[TensorSpec, ...], msg: Message) -> bytes:
        return _packb([[t.name, t.dtype, np.asarray(t.shape, dtype="<u4").tobytes()] for t in v])


def _counter_value(v: Any, name: str, depth: int, strict: bool) -> Any:
    if v is None or type(v) is bool:
        return v
    if not strict and isinstance(v, np.bool_):
        return bool(v)
    if type(v) is int or (not strict and isinstance(v, int | np.integer) and not isinstance(v, bool)):
        v = int(v)
        if not I64_MIN <= v <= U64_MAX:
            raise _fail(name, "integer outside the msgpack range")
        return v
    if type(v) is float or (not strict and isinstance(v, np.floating | float)):
        v = float(v)
        if not math.isfinite(v):
            raise _fail(name, f"{v} is not finite")
        return v
    if type(v) is str or (not strict and isinstance(v, str)):
        return _Str(MAX_STR_CHARS).py(v, name)
    if isinstance(v, dict | list) or (not strict and isinstance(v, tuple)):
        if depth >= MAX_COUNTERS_DEPTH:
            raise _fail(name, f"nested deeper than {MAX_COUNTERS_DEPTH}")
        if isinstance(v, dict):
            if len(v) > MAX_MAP_LEN:
                raise _fail(name, f"more than {MAX_MAP_LEN} keys")
            out = {}
            for k, x in v.items():
                if type(k) is not str and (strict or not isinstance(k, str)):
                    raise _fail(name, f"key {k!r} is not a str")
                key = _Str(128).py(k, name + ".key")
                out[key] = _counter_value(x, f"{name}.{key}", depth + 1, strict)
            return out
        if len(v) > MAX_ARRAY_LEN:
            raise _fail(name, f"more than {MAX_ARRAY_LEN} items")
        return [_counter_value(x, f"{name}[{i}]", depth + 1, strict) for i, x in enumerate(v)]
    raise _fail(name, f"{type(v).__name__} is not int, float, str, bool, None, map or list")


class _Counters(_Kind):
    def py(self, v: Any, name: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise _fail(name, "expected a map")
        return _counter_value(v, name, 0, strict=False)

    def wire(self, v: Any, name: str, prior: dict[str, Any]) -> dict[str, Any]:
        if type(v) is not dict:
            raise _fail(name, "expected a msgpack map")
        return _counter_value(v, name, 0, strict=True)


U8 = _Int(0, U8_MAX)
U16 = _Int(0, U16_MAX)
U32 = _Int(0, U32_MAX)
ID = U16
VERSION = U32
SEQ = U32
ENERGY = _Float(0.0, 1e9, single=True)
SECONDS = _Float(0.0)
#: a signing time, Unix seconds (f64): 0.0 (unset) up to the year 2286
SIGNED_AT = _Float(0.0, 1e10)
LENGTH = _Float(0.0)
U16_ARRAY = _Array("uint16")
POINTS = _Array("uint16", cols=2)


# --------------------------------------------------------------------------- messages


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}
_DECODE_PLAN: dict[type, tuple[tuple[str, _Kind, str], ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    # Cached: dataclasses.fields() is slow per call (docs/history.md), and messages are encoded and decoded per
    # model chunk.
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = tuple(f.name for f in fields(cls))
    return names


_TAIL_DEFAULTS: dict[type, tuple[Any, ...]] = {}


def _tail_defaults(cls: type[Message]) -> tuple[Any, ...]:
    """The defaults of a class's optional trailing fields, in wire order (docs/wire.md §1): what a field left out
    decodes to, and the value at which the encoder leaves it out."""
    out = _TAIL_DEFAULTS.get(cls)
    if out is None:
        tail = fields(cls)[len(cls._KINDS) - cls._OPTIONAL_TAIL:] if cls._OPTIONAL_TAIL else ()
        # an array field's default (empty) is an empty bin on the wire
        out = _TAIL_DEFAULTS[cls] = tuple(b"" if f.default == () else f.default for f in tail)
    return out


def _at_default(value: Any, default: Any) -> bool:
    """Whether an optional field holds its default (a float 0.0 is not the bytes b"", nor True 1.0; an array's
    default is empty)."""
    if isinstance(value, np.ndarray):
        return value.size == 0
    return type(value) is type(default) and value == default


def _empty_on_wire(raw: Any, default: Any) -> bool:
    """Whether a decoded trailing value is its field's default (a float field's 0 sent as an int too)."""
    return type(raw) in (bytes, int, float) and raw == default


def _decode_plan(cls: type[Message]) -> tuple[tuple[str, _Kind, str], ...]:
    """(field name, kind, name for errors) per field, built once per class: decoding runs per model chunk."""
    plan = _DECODE_PLAN.get(cls)
    if plan is None:
        plan = _DECODE_PLAN[cls] = tuple(
            (f, kind, f"{cls.TYPE_NAME}.{f}") for f, kind in zip(_field_names(cls), cls._KINDS, strict=True))
    return plan


#: An Ed25519 signature's length; a signature field is empty (unsigned) or exactly this long.
SIGNATURE_BYTES = 64
#: A chunk digest's length in a manifest's chunk_digests (blake2b-128 of the chunk's payload); so a manifest carries
#: digests for at most MAX_BIN_BYTES / 16 = 16,384 chunks.
CHUNK_DIGEST_BYTES = 16
MAX_DIGESTED_CHUNKS = MAX_BIN_BYTES // CHUNK_DIGEST_BYTES


def _check_signature(what: str, signature: bytes) -> None:
    if len(signature) not in (0, SIGNATURE_BYTES):
        raise WireError(f"{what}.signature: {len(signature)} bytes, expected 0 or {SIGNATURE_BYTES}")


@dataclass(frozen=True, eq=False)
class Message:
    """Base of every wire message; subclasses list their fields in wire order and one kind per field."""

    TYPE_CODE: ClassVar[int] = 0
    TYPE_NAME: ClassVar[str] = ""
    _KINDS: ClassVar[tuple[_Kind, ...]] = ()
    #: How many trailing fields are optional: left out on the wire while they hold their default (empty bytes), so
    #: a message that does not use them keeps its earlier layout byte for byte (docs/wire.md §1).
    _OPTIONAL_TAIL: ClassVar[int] = 0

    def __post_init__(self) -> None:
        for fname, kind in zip(_field_names(type(self)), self._KINDS, strict=True):
            object.__setattr__(self, fname, kind.py(getattr(self, fname), fname))
        self._check()

    def _check(self) -> None:
        """Cross-field validation; raises WireError."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if not (a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # messages hold mutable-looking arrays


@dataclass(frozen=True, eq=False)
class PoiMessage(Message):
    """The scanner's PoI set: victims are ids 0..V-1, stations V..V+S-1, by order."""

    TYPE_CODE: ClassVar[int] = 1
    TYPE_NAME: ClassVar[str] = "poi"
    version: int
    width: int
    height: int
    victims: np.ndarray
    stations: np.ndarray
    #: the scanner's Ed25519 signature over the set and its key (common/signing.py; docs/wire.md §5). Optional: left
    #: out (empty) in a plain mission, which keeps the 5-field layout
    signature: bytes = b""
    _KINDS: ClassVar = (VERSION, _Int(1, U16_MAX), _Int(1, U16_MAX), POINTS, POINTS, _Bytes(0, SIGNATURE_BYTES))
    _OPTIONAL_TAIL: ClassVar[int] = 1

    def _check(self) -> None:
        _check_signature("poi", self.signature)
        if len(self.victims) + len(self.stations) > U16_MAX:
            raise WireError(f"poi: {len(self.victims) + len(self.stations)} PoIs, at most {U16_MAX}")
        for name in ("victims", "stations"):
            pts = getattr(self, name)
            if len(pts) and (int(pts[:, 0].max()) >= self.width or int(pts[:, 1].max()) >= self.height):
                raise WireError(f"poi.{name}: a coordinate is outside the {self.width}x{self.height} map")

    @property
    def targets(self) -> np.ndarray:
        """(V+S, 2) positions indexed by target id."""
        return np.concatenate([self.victims, self.stations]).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class TasksMessage(Message):
    """An AP's task sequence for one robot (target ids index the PoI set)."""

    TYPE_CODE: ClassVar[int] = 2
    TYPE_NAME: ClassVar[str] = "tasks"
    robot_id: int
    ap_id: int
    allocation_version: int
    targets: np.ndarray
    _KINDS: ClassVar = (ID, U8, VERSION, U16_ARRAY)


@dataclass(frozen=True, eq=False)
class StatusMessage(Message):
    """A robot's periodic status; `rescued` repeats every victim it rescued, so lost events do no harm."""

    TYPE_CODE: ClassVar[int] = 3
    TYPE_NAME: ClassVar[str] = "status"
    robot_id: int
    seq: int
    x: int
    y: int
    battery: float
    state: RobotState
    task_index: int
    allocation_version: int  # -1 = no allocation received yet
    steps: int
    energy_used: float
    rescued: np.ndarray = ()  # type: ignore[assignment]
    #: the robot's Ed25519 signature over the other fields and the key it is published on (common/signing.py;
    #: docs/wire.md §5). Optional: left out (empty) in a plain mission, which keeps the 11-field layout
    signature: bytes = b""
    #: when the robot signed it (its wall clock, Unix seconds; docs/wire.md §5): receivers of a secured mission
    #: refuse a report signed too long ago or from an earlier robot process (a replay). Optional: 0.0 is left out
    signed_at: float = 0.0
    _KINDS: ClassVar = (
        ID, SEQ, U16, U16, ENERGY, _Enum(RobotState), U32, _Int(-1, U32_MAX), U32, _Float(0.0), U16_ARRAY,
        _Bytes(0, SIGNATURE_BYTES), SIGNED_AT,
    )
    _OPTIONAL_TAIL: ClassVar[int] = 2

    def _check(self) -> None:
        _check_signature("status", self.signature)
        if np.any(np.diff(self.rescued.astype(np.int64)) <= 0):  # kept sorted and unique, in any input order
            object.__setattr__(self, "rescued", _frozen(np.unique(self.rescued)))


@dataclass(frozen=True, eq=False)
class EventMessage(Message):
    """Something happened to a robot (arrived, rescued, ...) at (x, y)."""

    TYPE_CODE: ClassVar[int] = 4
    TYPE_NAME: ClassVar[str] = "event"
    robot_id: int
    seq: int
    kind: EventKind
    target_id: int
    x: int
    y: int
    battery: float
    steps: int
    path_length: float
    time_s: float
    reason: RefusalReason = RefusalReason.none
    need: float = 0.0  # energy the robot computed it needed (refusals)
    home: float = 0.0  # the robot's way home it computed (refusals; 65535 = none known)
    #: the robot's signature, as a status's (docs/wire.md §5); optional: left out in a plain mission
    signature: bytes = b""
    #: when the robot signed it, as a status's (docs/wire.md §5); optional: 0.0 is left out
    signed_at: float = 0.0
    _KINDS: ClassVar = (ID, SEQ, _Enum(EventKind), _Int(-1, U16_MAX - 1), U16, U16, ENERGY, U32, LENGTH, SECONDS,
                        _Enum(RefusalReason), ENERGY, LENGTH, _Bytes(0, SIGNATURE_BYTES), SIGNED_AT)
    _OPTIONAL_TAIL: ClassVar[int] = 2

    def _check(self) -> None:
        _check_signature("event", self.signature)


@dataclass(frozen=True, eq=False)
class KnowledgeMessage(Message):
    """Cells a robot newly sensed: obstacles, and optionally free cells; kept sorted row-major, unique."""

    TYPE_CODE: ClassVar[int] = 5
    TYPE_NAME: ClassVar[str] = "knowledge"
    robot_id: int
    seq: int
    width: int
    height: int
    obstacles: np.ndarray
    free: np.ndarray = None  # type: ignore[assignment]  # None means no free cells
    #: the robot's expedition (a one-way hop to a far station), for the fleet: [station target id, state]
    #: (`EXPEDITION_STATES`: 0 set out, 1 committed past its point of no return, 2 stranded on it), or empty (none).
    #: Optional: left out while empty, which keeps the 6-field layout (docs/wire.md §2, `knowledge`)
    expedition: np.ndarray = ()  # type: ignore[assignment]
    _KINDS: ClassVar = (ID, SEQ, _Int(1, U16_MAX), _Int(1, U16_MAX), _Cells(), _Cells(), _Array("uint16", max_items=2))
    _OPTIONAL_TAIL: ClassVar[int] = 1

    def _check(self) -> None:
        if len(self.expedition) not in (0, 2):
            raise WireError(f"knowledge.expedition: {len(self.expedition)} values, expected 0 or 2 (station, state)")
        if len(self.expedition) and int(self.expedition[1]) >= len(EXPEDITION_STATES):
            raise WireError(f"knowledge.expedition: state {int(self.expedition[1])}, expected 0.."
                            f"{len(EXPEDITION_STATES) - 1} ({', '.join(EXPEDITION_STATES)})")
        for name in ("obstacles", "free"):
            cells = getattr(self, name)
            if not len(cells):
                continue
            if int(cells[:, 0].max()) >= self.width or int(cells[:, 1].max()) >= self.height:
                raise WireError(f"knowledge.{name}: a cell is outside the {self.width}x{self.height} grid")
            # canonical order (row-major, unique) so that the delta encoding is defined and round-trips
            idx = np.unique(cells[:, 1].astype(np.int64) * self.width + cells[:, 0])
            canon = np.stack([idx % self.width, idx // self.width], axis=1).astype(np.uint16)
            if not np.array_equal(canon, cells):
                object.__setattr__(self, name, _frozen(canon))

    def __post_init__(self) -> None:
        if self.free is None:
            object.__setattr__(self, "free", ())
        super().__post_init__()


@dataclass(frozen=True, eq=False)
class PlanMessage(Message):
    """The lead AP's allocation: robot i is in group groups[i], its targets are targets[offsets[i]:offsets[i+1]]."""

    TYPE_CODE: ClassVar[int] = 6
    TYPE_NAME: ClassVar[str] = "plan"
    ap_id: int
    allocation_version: int
    algorithm: str
    groups: np.ndarray
    targets: np.ndarray
    offsets: np.ndarray
    _KINDS: ClassVar = (U8, VERSION, _Str(32, r"[A-Za-z0-9_.\-]{1,32}"), _Array("uint8"), U16_ARRAY, U16_ARRAY)

    def _check(self) -> None:
        off = self.offsets.astype(np.int64)
        if len(off) != len(self.groups) + 1:
            raise WireError(f"plan.offsets: {len(off)} entries, expected robots + 1 = {len(self.groups) + 1}")
        if off[0] != 0 or off[-1] != len(self.targets) or np.any(np.diff(off) < 0):
            raise WireError("plan.offsets: must start at 0, never decrease and end at len(targets)")

    @classmethod
    def from_sequences(
        cls, ap_id: int, allocation_version: int, algorithm: str, groups: Any, sequences: list[Any]
    ) -> PlanMessage:
        """Build a plan from one target sequence per robot."""
        seqs = [np.asarray(s, dtype=np.int64).reshape(-1) for s in sequences]
        offsets = np.concatenate([[0], np.cumsum([len(s) for s in seqs], dtype=np.int64)])
        flat = np.concatenate(seqs) if seqs else np.empty(0, dtype=np.int64)
        return cls(ap_id, allocation_version, algorithm, groups, flat, offsets)

    def sequence(self, robot_id: int) -> np.ndarray:
        """Target ids of one robot."""
        return self.targets[int(self.offsets[robot_id]) : int(self.offsets[robot_id + 1])]

    def sequences(self) -> list[np.ndarray]:
        """Target ids of every robot, by robot id."""
        return [self.sequence(i) for i in range(len(self.groups))]


@dataclass(frozen=True, eq=False)
class ModelManifest(Message):
    """Describes one model blob: tensors, codec, chunking, FEC and the blob's blake2b-128 hash."""

    TYPE_CODE: ClassVar[int] = 7
    TYPE_NAME: ClassVar[str] = "model_manifest"
    robot_id: int
    model_version: int
    codec: Codec
    tensors: tuple[TensorSpec, ...]
    scales: np.ndarray
    total_bytes: int
    chunk_size: int
    chunk_count: int
    blob_hash: bytes
    fec_k: int
    fec_m: int
    source_time: float
    #: the robot's Ed25519 signature (common/signing.py; docs/wire.md §5), empty in a plain mission
    signature: bytes = b""
    #: CHUNK_DIGEST_BYTES per chunk, data then parity (common/chunks.py `chunk_digest`; docs/wire.md §2.7): what a
    #: signed manifest vouches for chunk by chunk, so that a forged chunk is never filed. Optional: left out (and
    #: empty) in a plain mission's manifest, which keeps its earlier 13-field layout
    chunk_digests: bytes = b""
    _KINDS: ClassVar = (
        ID,
        VERSION,
        _Enum(Codec),
        _Tensors(),
        _Array("float32", max_items=MAX_TENSORS, positive=True),
        _Int(1, U32_MAX),
        _Int(1, MAX_CHUNK_PAYLOAD),
        _Int(1, MAX_CHUNKS),
        _Bytes(16, 16),
        U8,
        U8,
        SECONDS,
        _Bytes(0, SIGNATURE_BYTES),
        _Bytes(0, MAX_BIN_BYTES),
    )
    _OPTIONAL_TAIL: ClassVar[int] = 1
    _OLD_LAYOUTS: ClassVar[dict[int, str]] = {12: "a manifest without its signature field (bjot before signed "
                                                  "manifests; upgrade the sender)"}

    def _check(self) -> None:
        _check_signature("model_manifest", self.signature)
        esize = self.codec.element_size
        if self.total_bytes != self.n_elements * esize:
            raise WireError(f"model_manifest: total_bytes {self.total_bytes} != {self.n_elements} weights x {esize}")
        if self.chunk_size % esize:
            raise WireError(f"model_manifest: chunk_size {self.chunk_size} not a multiple of {esize}")
        if self.chunk_count != -(-self.total_bytes // self.chunk_size):
            raise WireError(f"model_manifest: chunk_count {self.chunk_count} != ceil(total_bytes / chunk_size)")
        want_scales = len(self.tensors) if self.codec == Codec.int8 else 0
        if len(self.scales) != want_scales:
            raise WireError(f"model_manifest: {len(self.scales)} scales, expected {want_scales}")
        if (self.fec_k, self.fec_m) != (0, 0) and not 1 <= self.fec_k < self.fec_m:
            raise WireError(f"model_manifest: FEC k={self.fec_k}, m={self.fec_m} needs 1 <= k < m (or both 0)")
        if self.chunk_count + self.parity_count > MAX_CHUNKS:
            raise WireError(f"model_manifest: {self.chunk_count + self.parity_count} chunks, at most {MAX_CHUNKS}")
        if self.chunk_digests and len(self.chunk_digests) != CHUNK_DIGEST_BYTES * (self.chunk_count +
                                                                                  self.parity_count):
            raise WireError(f"model_manifest: chunk_digests of {len(self.chunk_digests)} bytes, expected 0 or "
                            f"{CHUNK_DIGEST_BYTES} x {self.chunk_count + self.parity_count} chunks")

    @property
    def n_elements(self) -> int:
        """Flattened weights in the blob."""
        return sum(math.prod(t.shape) for t in self.tensors)

    @property
    def fec_groups(self) -> int:
        """FEC groups of fec_k data chunks (0 without FEC)."""
        return -(-self.chunk_count // self.fec_k) if self.fec_k else 0

    @property
    def parity_count(self) -> int:
        """Parity chunks (indices chunk_count .. chunk_count + parity_count - 1)."""
        return self.fec_groups * (self.fec_m - self.fec_k)


#: What a chunk's CRC32 covers before its payload: robot_id u16, model_version u32, chunk_index u16, is_parity u8
#: (0 or 1), little-endian, no padding (docs/wire.md §2.8). The ids are covered so that a chunk relabelled to
#: another robot, version, index or kind fails its CRC instead of being filed under the wrong identity.
_CHUNK_CRC_HEADER = struct.Struct("<HIHB")


def chunk_crc32(robot_id: int, model_version: int, chunk_index: int, is_parity: bool, payload: bytes) -> int:
    """The CRC-32 (zlib / IEEE 802.3) a model chunk carries: over its 9-byte id header, then its payload."""
    try:
        header = _CHUNK_CRC_HEADER.pack(robot_id, model_version, chunk_index, int(is_parity))
    except struct.error:  # an id out of range (only via make(): decode and the constructor check them first)
        raise WireError(f"model_chunk: ids {robot_id}, {model_version}, {chunk_index} out of range") from None
    return crc32(payload, crc32(header))


def _crc_of_index_byte(shift: int) -> np.ndarray:
    return np.array([crc32(_CHUNK_CRC_HEADER.pack(0, 0, b << shift, 0)) for b in range(256)], dtype=np.uint32)


# chunk_crc_seeds' tables: the CRC of the id header with only the chunk index's low (high) byte set.
_SEED_LO, _SEED_HI = _crc_of_index_byte(0), _crc_of_index_byte(8)


def chunk_crc_seeds(robot_id: int, model_version: int, count: int) -> list[int]:
    """The id-header part of `chunk_crc32` for data chunks 0..count-1 of one model: chunk i's CRC is
    `crc32(payload, seeds[i])`. Worked out for all of them at once: for inputs of one length a CRC is affine
    (crc(a ^ b ^ c) = crc(a) ^ crc(b) ^ crc(c)), and a header is the XOR of its ids part, its index's low byte
    and its index's high byte; so a receiver computes no header CRC per chunk."""
    index = np.arange(count, dtype=np.uint32)
    base = np.uint32(crc32(_CHUNK_CRC_HEADER.pack(robot_id, model_version, 0, 0)))
    return (base ^ _SEED_LO[index & 0xFF] ^ _SEED_HI[index >> 8]).tolist()


@dataclass(frozen=True, eq=False)
class ModelChunk(Message):
    """One chunk of a model blob (data, or FEC parity when is_parity); crc32 covers its ids and payload."""

    TYPE_CODE: ClassVar[int] = 8
    TYPE_NAME: ClassVar[str] = "model_chunk"
    robot_id: int
    model_version: int
    chunk_index: int
    is_parity: bool
    crc32: int
    payload: bytes
    _KINDS: ClassVar = (ID, VERSION, _Int(0, MAX_CHUNKS - 1), _Bool(), U32, _Bytes(1, MAX_CHUNK_PAYLOAD))

    def _check(self) -> None:
        if chunk_crc32(self.robot_id, self.model_version, self.chunk_index, self.is_parity, self.payload) != self.crc32:
            raise ChunkCrcError(self.robot_id, self.model_version, self.chunk_index, self.is_parity)

    @classmethod
    def make(
        cls, robot_id: int, model_version: int, chunk_index: int, payload: bytes, is_parity: bool = False
    ) -> ModelChunk:
        """A chunk with its CRC32 computed."""
        return cls(robot_id, model_version, chunk_index, is_parity,
                   chunk_crc32(robot_id, model_version, chunk_index, is_parity, payload), payload)


@dataclass(frozen=True, eq=False)
class RepairRequest(Message):
    """An AP asks a robot for chunks again; indices are strictly increasing."""

    TYPE_CODE: ClassVar[int] = 9
    TYPE_NAME: ClassVar[str] = "repair_request"
    robot_id: int
    model_version: int
    missing: np.ndarray
    _KINDS: ClassVar = (ID, VERSION, U16_ARRAY)

    def _check(self) -> None:
        if np.any(np.diff(self.missing.astype(np.int64)) <= 0):
            raise WireError("repair_request.missing: indices must be strictly increasing")


@dataclass(frozen=True, eq=False)
class MetricsMessage(Message):
    """A process's final counters for the launcher."""

    TYPE_CODE: ClassVar[int] = 10
    TYPE_NAME: ClassVar[str] = "metrics"
    role: str
    role_id: int
    pid: int
    host: str
    counters: dict[str, Any]
    _KINDS: ClassVar = (_Str(16, r"[a-z_]{1,16}"), U16, U32, _Str(255), _Counters())


@dataclass(frozen=True, eq=False)
class ControlMessage(Message):
    """Mission control from the lead AP or the launcher: stop, mission complete, or the lead AP's phase (kind
    phase: `reason` names it, e.g. "walking; mhdqn pre-training"; `victims_rescued` / `victims_total` are the
    phase's progress, done / total in its own unit, 0 / 0 when it has none).

    `sender_role` / `sender_id` / `seq` tell a repeat from a new message: a sender numbers each new control message
    it makes (1, 2, ...) and sends a repeat with the same seq (docs/wire.md §2.11)."""

    TYPE_CODE: ClassVar[int] = 11
    TYPE_NAME: ClassVar[str] = "control"
    kind: ControlKind
    victims_rescued: int
    victims_total: int
    reason: str
    sender_role: str
    sender_id: int
    seq: int
    #: a signed stop: the sender's wall time at signing (Unix seconds) and its Ed25519 signature (common/signing.py,
    #: docs/wire.md §5); 0.0 and empty when unsigned (plain missions, and every kind but a secured mission's stop)
    signed_at: float = 0.0
    signature: bytes = b""
    _KINDS: ClassVar = (_Enum(ControlKind), U32, U32, _Str(256), _Str(16, r"[a-z_]{1,16}"), U16, _Int(1, U32_MAX),
                        SECONDS, _Bytes(0, SIGNATURE_BYTES))
    #: Field counts of earlier layouts of this message, and what changed since: a decoder names them (OldFormatError).
    _OLD_LAYOUTS: ClassVar[dict[int, str]] = {4: "a control message without sender_role, sender_id and seq "
                                                 "(bjot before the control sequence; upgrade the sender)",
                                              7: "a control message without signed_at and signature (bjot before "
                                                 "signed stops; upgrade the sender)"}

    def _check(self) -> None:
        _check_signature("control", self.signature)
        if self.victims_rescued > self.victims_total:
            raise WireError(f"control: victims_rescued {self.victims_rescued} > victims_total {self.victims_total}")


MESSAGE_TYPES: tuple[type[Message], ...] = (
    PoiMessage,
    TasksMessage,
    StatusMessage,
    EventMessage,
    KnowledgeMessage,
    PlanMessage,
    ModelManifest,
    ModelChunk,
    RepairRequest,
    MetricsMessage,
    ControlMessage,
)
_BY_CODE = {cls.TYPE_CODE: cls for cls in MESSAGE_TYPES}


# --------------------------------------------------------------------------- entry points


def encode(msg: Message) -> bytes:
    """The wire bytes of a message."""
    if type(msg) is ModelChunk:  # fixed widths (docs/wire.md §2.8), so that a receiver reads them in one unpack
        head = _CHUNK_HEAD.pack(*_CHUNK_START, msg.robot_id, 0xCE, msg.model_version, 0xCD, msg.chunk_index,
                                _TRUE if msg.is_parity else _FALSE, 0xCE, msg.crc32, 0xC5, len(msg.payload))
        return head + msg.payload
    if not isinstance(msg, Message) or type(msg) not in _BY_CODE.values():
        raise TypeError(f"not a bjot wire message: {type(msg).__name__}")
    names, kinds = _field_names(type(msg)), msg._KINDS
    used = len(kinds)
    defaults = _tail_defaults(type(msg)) if msg._OPTIONAL_TAIL else ()
    for default in reversed(defaults):  # optional trailing fields at their defaults are left out, from the end
        if not _at_default(getattr(msg, names[used - 1]), default):
            break
        used -= 1
    n = 2 + used
    head = bytes([0x90 | n]) if n <= 15 else b"\xdc" + n.to_bytes(2, "big")  # fixarray, else array 16
    parts = [head, _packb(FORMAT_VERSION), _packb(msg.TYPE_CODE)]
    parts += [kind.pack(getattr(msg, f), msg) for f, kind in zip(names[:used], kinds[:used], strict=True)]
    return b"".join(parts)


M = TypeVar("M", bound=Message)


@overload
def decode(data: bytes | bytearray | memoryview) -> Message: ...
@overload
def decode(data: bytes | bytearray | memoryview, expected: type[M]) -> M: ...


def decode(data: bytes | bytearray | memoryview, expected: type[Message] | None = None) -> Message:
    """Turn bytes from the network into a validated message, or raise WireError (and nothing else)."""
    if type(data) is not bytes and not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    if type(data) is bytes and data[:4] == _CHUNK_START and (expected is None or expected is ModelChunk):
        chunk = _decode_chunk_fixed(data)  # a chunk as bjot writes it: every field at its fixed offset
        if chunk is not None:
            return chunk
    if len(data) <= _CHUNK_MAX_BYTES and data[:3] == _CHUNK_PREFIX and (expected is None or expected is ModelChunk):
        # Looks like a model chunk (an array of 8 starting version 1, type 8): unpacked without the limits, which
        # cost a third of the unpacking and bound nothing more in so few bytes; a chunk of any other shape is
        # unpacked again below, with them, and its error is the generic path's.
        try:
            chunk = _decode_chunk_fast(_unpackb(data))
        except ChunkCrcError:
            raise
        except Exception:  # not a well-formed chunk after all: the generic path says what is wrong
            chunk = None
        if chunk is not None:
            return chunk
    try:
        obj = _unpackb(data, **_UNPACK_LIMITS)
    except Exception as exc:  # msgpack raises ValueError, FormatError, StackError, ExtraData, TypeError, ...
        raise WireError(f"not a valid msgpack message: {type(exc).__name__}: {exc}") from None
    try:
        return _decode_fields(obj, expected)
    except WireError:
        raise
    except Exception as exc:  # a validation gap must still surface as WireError, never crash the receiver
        raise WireError(f"malformed message: {type(exc).__name__}: {exc}") from None


_unpackb = msgpack.unpackb
_UNPACK_LIMITS: dict[str, Any] = {
    "raw": False, "strict_map_key": True, "use_list": True, "max_bin_len": MAX_BIN_BYTES,
    "max_str_len": MAX_STR_CHARS * 4, "max_array_len": MAX_ARRAY_LEN, "max_map_len": MAX_MAP_LEN, "max_ext_len": 0,
}


def _decode_fields(obj: Any, expected: type[Message] | None) -> Message:
    if type(obj) is not list or len(obj) < 2:
        raise WireError("top level must be an array [version, type, fields...]")
    version, code = obj[0], obj[1]
    if type(version) is not int or version != FORMAT_VERSION:
        raise WireError(f"format version {version!r}, expected {FORMAT_VERSION}")
    cls = _BY_CODE.get(code) if type(code) is int else None
    if cls is None:
        raise WireError(f"unknown message type {code!r}")
    if expected is not None and cls is not expected:
        raise WireError(f"got a {cls.TYPE_NAME} message, expected {expected.TYPE_NAME}")
    raw = obj[2:]
    if cls._OPTIONAL_TAIL:
        first = len(cls._KINDS) - cls._OPTIONAL_TAIL
        if first < len(raw) <= len(cls._KINDS) and _empty_on_wire(raw[-1], _tail_defaults(cls)[len(raw) - 1 - first]):
            # one message, one encoding: an optional field at its default is left out, never sent empty
            raise WireError(f"{cls.TYPE_NAME}: its last field is empty; an empty optional field is left out")
        if first <= len(raw) < len(cls._KINDS):
            # optional trailing fields left out: their defaults
            raw = raw + list(_tail_defaults(cls)[len(raw) - first:])
    if len(raw) != len(cls._KINDS):
        old = getattr(cls, "_OLD_LAYOUTS", {}).get(len(raw))
        if old is not None:
            raise OldFormatError(f"{cls.TYPE_NAME}: {len(raw)} fields, expected {len(cls._KINDS)}: {old}")
        raise WireError(f"{cls.TYPE_NAME}: {len(raw)} fields, expected {len(cls._KINDS)}")
    prior: dict[str, Any] = {}
    for (fname, kind, label), value in zip(_decode_plan(cls), raw, strict=True):
        prior[fname] = kind.wire(value, label, prior)
    # Every kind's wire() already returns what its py() would (checked strictly), so the message is built
    # without the constructor's second pass over the fields (the frozen dataclass's __dict__ is filled in one
    # call); the cross-field check still runs.
    msg = object.__new__(cls)
    msg.__dict__.update(prior)
    msg._check()
    return msg


_CHUNK_ITEMS = 2 + len(ModelChunk._KINDS)
#: How every model chunk starts: a fixarray of 8, format version 1 and type 8 (positive fixints).
_CHUNK_PREFIX = bytes([0x90 | _CHUNK_ITEMS, FORMAT_VERSION, ModelChunk.TYPE_CODE])
#: A chunk's largest encoding: the prefix, 4 uint fields (at most 5 bytes each), a bool, a bin32 header, payload.
_CHUNK_MAX_BYTES = 3 + 4 * 5 + 1 + 5 + MAX_CHUNK_PAYLOAD
_RID, _VER, _INDEX, _, _CRC, _PAYLOAD = ModelChunk._KINDS
# The limits of ModelChunk's kinds, as plain ints (the fast path reads them per chunk).
_RID_HI, _VER_HI, _INDEX_HI, _CRC_HI, _PAYLOAD_MIN, _PAYLOAD_MAX = (_RID.hi, _VER.hi, _INDEX.hi, _CRC.hi,
                                                                    _PAYLOAD.min_len, _PAYLOAD.max_len)
assert _RID.lo == _VER.lo == _INDEX.lo == _CRC.lo == 0  # the fast path tests `0 <= v` for each
_crc_header = _CHUNK_CRC_HEADER.pack
_new = object.__new__

#: A model chunk as `encode` writes it: every integer in its full width (msgpack allows any width; decoders need
#: no change), so its 23-byte head has one layout: fixarray 8, version 1 and type 8 (fixints), then uint16 robot_id
#: (0xcd), uint32 model_version (0xce), uint16 chunk_index (0xcd), bool is_parity (0xc2 / 0xc3), uint32 crc32
#: (0xce), bin16 payload (0xc5, its length), the payload.
_CHUNK_HEAD = struct.Struct(">BBBBHBIBHBBIBH")
_CHUNK_HEAD_SIZE = _CHUNK_HEAD.size
_CHUNK_START = bytes([0x90 | 8, FORMAT_VERSION, ModelChunk.TYPE_CODE, 0xCD])  # then robot_id
_FALSE, _TRUE = 0xC2, 0xC3
_chunk_head = _CHUNK_HEAD.unpack_from

#: The fixed layout's head as a receiver that files chunks from their bytes reads it, in one unpack (ten values):
#: FIXED_CHUNK_START (its first four bytes), robot_id, 0xce, model_version, 0xcd, chunk_index, FIXED_DATA_FLAGS
#: (is_parity false and crc32's marker, as one uint16), crc32, 0xc5, payload length; the payload follows at
#: CHUNK_HEAD_BYTES. Bytes whose head reads so, whose length is CHUNK_HEAD_BYTES + that payload length, and
#: whose CRC matches are the data chunk `decode` makes of them (docs/wire.md §2.8).
FIXED_CHUNK_HEAD = struct.Struct(">IHBIBHHIBH")
FIXED_CHUNK_START = int.from_bytes(_CHUNK_START, "big")
FIXED_DATA_FLAGS = _FALSE << 8 | 0xCE
CHUNK_HEAD_BYTES = _CHUNK_HEAD_SIZE
assert FIXED_CHUNK_HEAD.size == CHUNK_HEAD_BYTES
_fixed_head = FIXED_CHUNK_HEAD.unpack_from


def parse_fixed_data_chunk(data: bytes) -> tuple[int, int, int, int, int] | None:
    """(robot_id, model_version, chunk_index, crc32, payload length) of a data chunk in encode's fixed layout, its
    payload at CHUNK_HEAD_BYTES to the end; None for anything else (a parity chunk, another encoding, another
    message). The CRC is not checked here: the caller checks it where the payload goes (ModelAssembler.file_fixed),
    and a chunk it declines is decoded, which says what is wrong with it."""
    try:
        start, rid, m_ver, ver, m_index, index, flags, crc, m_bin, n = _fixed_head(data)
    except struct.error:  # shorter than a chunk's head
        return None
    if (start != FIXED_CHUNK_START or flags != FIXED_DATA_FLAGS or m_ver != 0xCE or m_index != 0xCD or m_bin != 0xC5
            or n != len(data) - _CHUNK_HEAD_SIZE or not _PAYLOAD_MIN <= n <= _PAYLOAD_MAX):
        return None
    return rid, ver, index, crc, n


def _decode_chunk_fixed(data: bytes) -> ModelChunk | None:
    """A chunk in encode's fixed layout (its first four bytes already checked), or None for anything else (then
    the msgpack paths decide). Bytes that match the layout are exactly the msgpack array it describes, and each
    width is its field's range (uint16 ids and index, uint32 version and CRC): what is left to check is the
    markers, the bool, the payload's length (the rest of the message) and the CRC."""
    if len(data) <= _CHUNK_HEAD_SIZE:
        return None
    _, _, _, _, rid, m_ver, ver, m_index, index, parity, m_crc, crc, m_bin, n = _chunk_head(data)
    if (m_ver == 0xCE and m_index == 0xCD and m_crc == 0xCE and m_bin == 0xC5 and (parity == _FALSE or parity == _TRUE)
            and len(data) - _CHUNK_HEAD_SIZE == n and _PAYLOAD_MIN <= n <= _PAYLOAD_MAX):
        return _checked_chunk(rid, ver, index, parity == _TRUE, crc, data[_CHUNK_HEAD_SIZE:])
    return None


def _checked_chunk(rid: int, ver: int, index: int, is_parity: bool, crc: int, payload: bytes) -> ModelChunk:
    """The chunk of fields a fast path has range-checked, once its CRC matches (ChunkCrcError if not)."""
    if crc32(payload, crc32(_crc_header(rid, ver, index, is_parity))) != crc:
        raise ChunkCrcError(rid, ver, index, is_parity)
    msg = _new(ModelChunk)
    msg.__dict__.update(robot_id=rid, model_version=ver, chunk_index=index, is_parity=is_parity, crc32=crc,
                        payload=payload)
    return msg


def _decode_chunk_fast(obj: Any) -> ModelChunk | None:
    """A model chunk in another encoding than encode's fixed layout (msgpack's smallest widths: another writer),
    `obj` being what msgpack made of bytes that start as a chunk does, whose fields are all of the ordinary shape,
    checked in one expression against the limits of ModelChunk's own kinds (the same tests their wire() make),
    its CRC checked inline; or None: the generic per-field checks then run and raise the precise WireError."""
    if type(obj) is not list or len(obj) != _CHUNK_ITEMS:
        return None
    _, _, rid, ver, index, parity, crc, payload = obj  # the prefix said: version 1, type 8
    if (type(rid) is int and 0 <= rid <= _RID_HI and type(ver) is int and 0 <= ver <= _VER_HI
            and type(index) is int and 0 <= index <= _INDEX_HI and type(parity) is bool
            and type(crc) is int and 0 <= crc <= _CRC_HI
            and type(payload) is bytes and _PAYLOAD_MIN <= len(payload) <= _PAYLOAD_MAX):
        return _checked_chunk(rid, ver, index, parity, crc, payload)
    return None


def message_type_name(msg: Message | type[Message]) -> str:
    """The byte-accounting type name (poi, tasks, status, ...)."""
    return msg.TYPE_NAME
