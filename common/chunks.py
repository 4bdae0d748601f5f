"""Model blobs over lossy links: codecs, chunks of fixed weight ranges, FEC parity, reassembly and recovery.

A model's tensors are flattened in order into one weight vector and encoded (fp32, fp16, or int8 with a
per-tensor symmetric scale) into a blob; the blob is cut into `chunk_size`-byte chunks, so chunk i always
holds weights [i * chunk_size / element_size, ...) and a lost chunk is a known range of lost weights
(docs/contract.md §4, §5). Optional systematic zfec parity is added per group of fec_k data chunks. Pure logic: the
transport hands chunks in and gives a retransmission callback; docs/wire.md has the blob layout.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import zfec

from common.names import RECOVERY_METHODS
from common.wire import (
    CHUNK_DIGEST_BYTES,
    CHUNK_HEAD_BYTES,
    TENSOR_DTYPES,
    ChunkCrcError,
    Codec,
    ModelChunk,
    ModelManifest,
    TensorSpec,
    WireError,
    chunk_crc_seeds,
    crc32,
    decode,
)

BLOB_HASH_BYTES = 16
_WIRE_DTYPE = {Codec.fp32: np.dtype("<f4"), Codec.fp16: np.dtype("<f2"), Codec.int8: np.dtype("i1")}
_FP16_MAX = float(np.finfo(np.float16).max)
INT8_LEVELS = 127


class ModelRecoveryError(ValueError):
    """A model cannot be rebuilt without guessing: chunks no method could fill, a missing manifest, a bad hash."""

    def __init__(self, message: str, report: RecoveryReport | None = None) -> None:
        super().__init__(message)
        self.report = report


def blob_hash(manifest: ModelManifest, blob: bytes) -> bytes:
    """The manifest's blob_hash: blake2b-128 over what decodes the blob (codec, tensor specs, scales), then the
    blob, so that a manifest changed on the way fails verification like a changed blob (layout: docs/wire.md §3).

    Every variable-length part is length-prefixed, so two different (metadata, blob) pairs never hash the same
    byte string. `manifest.blob_hash` itself is not read."""
    h = hashlib.blake2b(digest_size=BLOB_HASH_BYTES)
    h.update(struct.pack("<BH", manifest.codec, len(manifest.tensors)))
    for t in manifest.tensors:
        name, dtype = t.name.encode(), t.dtype.encode()
        h.update(struct.pack(f"<B{len(name)}sB{len(dtype)}sB{len(t.shape)}I", len(name), name, len(dtype), dtype,
                             len(t.shape), *t.shape))
    scales = np.asarray(manifest.scales, dtype="<f4")
    h.update(struct.pack("<H", len(scales)) + scales.tobytes())
    h.update(blob)
    return h.digest()


def chunk_digest(payload: bytes | memoryview) -> bytes:
    """A chunk's digest in a manifest's `chunk_digests` (docs/wire.md §3): blake2b-128 of its payload alone (its
    place in the list says which chunk it is, and the signed manifest says which robot and version)."""
    return hashlib.blake2b(payload, digest_size=CHUNK_DIGEST_BYTES).digest()


def chunk_digests(chunks: Sequence[ModelChunk]) -> bytes:
    """The `chunk_digests` field for a model's chunks: every chunk's digest, in index order (data, then parity)."""
    ordered = sorted(chunks, key=lambda c: c.chunk_index)
    if [c.chunk_index for c in ordered] != list(range(len(ordered))):
        raise ValueError("chunk_digests needs every chunk of the model, indices 0..n-1")
    return b"".join(chunk_digest(c.payload) for c in ordered)


# --------------------------------------------------------------------------- codecs and layout


def flatten_tensors(tensors: Mapping[str, np.ndarray], manifest: ModelManifest | None = None) -> np.ndarray:
    """One float64 vector of every tensor in order (the manifest's order when given)."""
    names = [t.name for t in manifest.tensors] if manifest is not None else list(tensors)
    parts = [np.asarray(tensors[n], dtype=np.float64).reshape(-1) for n in names]
    return np.concatenate(parts) if parts else np.empty(0, dtype=np.float64)


def unflatten(manifest: ModelManifest, flat: np.ndarray) -> dict[str, np.ndarray]:
    """Split a flattened weight vector back into the manifest's tensors, shapes and dtypes."""
    if flat.shape != (manifest.n_elements,):
        raise ValueError(f"flat weights have shape {flat.shape}, the manifest needs ({manifest.n_elements},)")
    out, start = {}, 0
    for t in manifest.tensors:
        n = math.prod(t.shape)
        out[t.name] = flat[start : start + n].reshape(t.shape).astype(t.dtype)
        start += n
    return out


def _element_scales(manifest: ModelManifest) -> np.ndarray:
    sizes = [math.prod(t.shape) for t in manifest.tensors]
    return np.repeat(manifest.scales.astype(np.float32), sizes)


def decode_blob(manifest: ModelManifest, blob: bytes) -> np.ndarray:
    """Flattened float32 weights of a whole blob."""
    if len(blob) != manifest.total_bytes:
        raise ValueError(f"blob of {len(blob)} bytes, the manifest says {manifest.total_bytes}")
    raw = np.frombuffer(blob, dtype=_WIRE_DTYPE[manifest.codec])
    if manifest.codec == Codec.int8:
        return raw.astype(np.float32) * _element_scales(manifest)
    return raw.astype(np.float32)


def chunk_weight_range(manifest: ModelManifest, index: int) -> tuple[int, int]:
    """The flattened-weight indices [start, stop) that data chunk `index` carries."""
    if not 0 <= index < manifest.chunk_count:
        raise IndexError(f"data chunk {index} outside 0..{manifest.chunk_count - 1}")
    per_chunk = manifest.chunk_size // manifest.codec.element_size
    return index * per_chunk, min(manifest.n_elements, (index + 1) * per_chunk)


def chunk_byte_length(manifest: ModelManifest, index: int) -> int:
    """Payload bytes of chunk `index` (data chunks are not padded; parity chunks are chunk_size)."""
    if index >= manifest.chunk_count:
        return manifest.chunk_size
    return min(manifest.chunk_size, manifest.total_bytes - index * manifest.chunk_size)


def chunk_weights(manifest: ModelManifest, index: int, payload: bytes) -> np.ndarray:
    """The float32 weights a data chunk's payload decodes to (as `decode_blob` decodes them in the blob)."""
    start, stop = chunk_weight_range(manifest, index)
    raw = np.frombuffer(payload, dtype=_WIRE_DTYPE[manifest.codec]).astype(np.float32)
    if raw.size != stop - start:
        raise ValueError(f"chunk {index}: {raw.size} weights, its range holds {stop - start}")
    if manifest.codec == Codec.int8:
        scales = np.empty(raw.size, dtype=np.float32)
        for lo, hi, _, scale in _tensor_segments(manifest, start, stop):
            scales[lo - start : hi - start] = scale
        with np.errstate(over="ignore"):
            return raw * scales
    return raw


def _tensor_segments(manifest: ModelManifest, start: int, stop: int) -> Iterable[tuple[int, int, str, float]]:
    """(lo, hi, dtype, int8 scale or 1.0) of each tensor's part of the flattened weights [start, stop)."""
    pos = 0
    scales = manifest.scales if manifest.codec == Codec.int8 else ()
    for i, t in enumerate(manifest.tensors):
        n = math.prod(t.shape)
        lo, hi = max(pos, start), min(pos + n, stop)
        if lo < hi:
            yield lo, hi, t.dtype, float(scales[i]) if len(scales) else 1.0
        pos += n
        if pos >= stop:
            return


def weights_finite(manifest: ModelManifest, values: np.ndarray, start: int = 0) -> bool:
    """Whether flattened weights `values` (weight indices start, start + 1, ...) stay finite as the recovered
    model holds them: as float32 (what a blob decodes to) and then as each tensor's dtype (float16 overflows
    past 65,504).

    A model that was sent always does (`encode_model` refuses non-finite tensors and fp16 overflow), so a
    weight that does not is damage, never a weight: a data chunk that decodes to one is not kept
    (`ChunkOutcome.bad_value`, also for a chunk FEC rebuilds), and a peer or fallback vector holding one is
    not used at all by `recover`."""
    v = np.asarray(values).reshape(-1)
    with np.errstate(over="ignore", invalid="ignore"):
        v32 = v.astype(np.float32)
        if not np.all(np.isfinite(v32)):
            return False
        for lo, hi, dtype, _ in _tensor_segments(manifest, start, start + v.size):
            if np.finfo(dtype).max < np.finfo(np.float32).max and not np.all(
                np.isfinite(v32[lo - start : hi - start].astype(dtype))
            ):
                return False
    return True


def chunk_finite(manifest: ModelManifest, index: int, payload: bytes) -> bool:
    """Whether data chunk `index`'s payload decodes to weights that are finite in the model (`weights_finite`)."""
    return weights_finite(manifest, chunk_weights(manifest, index, payload), chunk_weight_range(manifest, index)[0])


ChunkValueCheck = Callable[[ModelManifest, int, bytes], bool]


def _f32_finite(manifest: ModelManifest, index: int, payload: bytes) -> bool:
    # A float32 is inf or NaN only when its exponent is all ones, so its top byte (little-endian: sign and
    # the exponent's 7 high bits) is 0x7F or 0xFF. Two memchr scans clear almost every chunk (an int operand:
    # `b"\x7f" in top` takes the substring search, 3x slower); one that has such a byte (|weight| >= 2**127,
    # or damage) gets the exact check.
    top = payload[3::4]
    return (0x7F not in top and 0xFF not in top) or chunk_finite(manifest, index, payload)


def _f16_finite(manifest: ModelManifest, index: int, payload: bytes) -> bool:
    # A finite fp16 stays finite as float32 and as every tensor dtype (float16, 32, 64).
    return bool(np.isfinite(np.frombuffer(payload, dtype=_WIRE_DTYPE[Codec.fp16])).all())


def _always_finite(manifest: ModelManifest, index: int, payload: bytes) -> bool:
    return True


def chunk_value_check(manifest: ModelManifest) -> ChunkValueCheck:
    """`check(manifest, index, payload)`, the same answer as `chunk_finite` for a data chunk of
    the right length, worked out once per manifest so that the receiver's per-chunk cost stays small (a fraction
    of the numpy calls' cost, docs/history.md):

    - fp32 with no float16 tensor: a scan of the payload's exponent bytes;
    - fp16: one isfinite (a finite fp16 is finite in every tensor dtype);
    - int8 where every tensor's largest possible weight, 128 x scale, is finite as float32 (and at most
      65,504 for a float16 tensor): always finite, whatever the payload;
    - anything else: `chunk_finite` itself."""
    dtypes = {t.dtype for t in manifest.tensors}
    if manifest.codec == Codec.fp32 and "float16" not in dtypes:
        check = _f32_finite
    elif manifest.codec == Codec.fp16:
        check = _f16_finite
    elif manifest.codec == Codec.int8 and _int8_always_finite(manifest):
        check = _always_finite
    else:
        check = chunk_finite
    return check


BlobCheck = Callable[[np.ndarray], bool]


def blob_value_check(manifest: ModelManifest) -> BlobCheck | None:
    """`check(buffer)` over a whole blob buffer (uint8) at once: True when every weight in it passes
    `chunk_value_check`'s test, where that test depends on the bytes alone (fp32 without a float16 tensor, fp16,
    int8 that is always finite); None where it does not (then each chunk is checked by itself)."""
    dtypes = {t.dtype for t in manifest.tensors}
    if (manifest.codec == Codec.fp32 and "float16" not in dtypes) or manifest.codec == Codec.fp16:
        return functools.partial(_all_finite, _WIRE_DTYPE[manifest.codec])
    if manifest.codec == Codec.int8 and _int8_always_finite(manifest):
        return _always_finite_blob
    return None


def _all_finite(dtype: np.dtype, buffer: np.ndarray) -> bool:
    return bool(np.isfinite(buffer.view(dtype)).all())


def _always_finite_blob(buffer: np.ndarray) -> bool:
    return True


def _int8_always_finite(manifest: ModelManifest) -> bool:
    with np.errstate(over="ignore"):
        peaks = np.float32(128) * manifest.scales.astype(np.float32)  # |int8| <= 128; the product is monotone
    for t, peak in zip(manifest.tensors, peaks, strict=True):
        if not np.isfinite(peak) or (t.dtype == "float16" and peak > _FP16_MAX):
            return False
    return True


def _quantise(tensors: Mapping[str, np.ndarray], codec: Codec) -> tuple[list[TensorSpec], np.ndarray, bytes]:
    specs, scales, parts = [], [], []
    for name, value in tensors.items():
        arr = np.asarray(value)
        if arr.dtype.name not in TENSOR_DTYPES:
            raise ValueError(f"tensor {name!r}: dtype {arr.dtype} is not one of {TENSOR_DTYPES}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"tensor {name!r} holds non-finite values")
        specs.append(TensorSpec(name, tuple(int(d) for d in arr.shape), arr.dtype.name))
        flat = arr.astype(np.float32).reshape(-1)
        if codec == Codec.int8:
            peak = float(np.max(np.abs(flat))) if flat.size else 0.0
            # A subnormal peak / 127 can round to 0 in float32: the smallest positive scale then (scales are > 0).
            tiny = float(np.finfo(np.float32).smallest_subnormal)
            scale = np.float32(max(peak / INT8_LEVELS, tiny)) if peak > 0 else np.float32(1.0)
            scales.append(scale)
            parts.append(np.clip(np.rint(flat / scale), -INT8_LEVELS, INT8_LEVELS).astype(np.int8).tobytes())
        else:
            if codec == Codec.fp16 and flat.size and float(np.max(np.abs(flat))) > _FP16_MAX:
                raise ValueError(f"tensor {name!r} exceeds the fp16 range ({_FP16_MAX}); use fp32 or int8")
            parts.append(flat.astype(_WIRE_DTYPE[codec]).tobytes())
    return specs, np.asarray(scales, dtype=np.float32), b"".join(parts)


def _parity_blocks(blocks: list[bytes], k: int, m: int, chunk_size: int) -> list[bytes]:
    """m-k parity blocks per group of k data blocks (each zero-padded to chunk_size; the last group too)."""
    encoder = zfec.Encoder(k, m)
    parity: list[bytes] = []
    for g in range(0, len(blocks), k):
        group = [b.ljust(chunk_size, b"\x00") for b in blocks[g : g + k]]
        group += [bytes(chunk_size)] * (k - len(group))
        parity += encoder.encode(tuple(group), tuple(range(k, m)))
    return parity


def encode_model(
    tensors: Mapping[str, np.ndarray],
    codec: Codec | str,
    chunk_size: int,
    robot_id: int,
    model_version: int,
    fec_k: int = 0,
    fec_m: int = 0,
    source_time: float | None = None,
) -> tuple[ModelManifest, list[ModelChunk]]:
    """Encode a model into its manifest and chunks: data chunks 0..n-1, then parity chunks n..n+p-1."""
    codec = Codec[codec] if isinstance(codec, str) else Codec(codec)
    if chunk_size % codec.element_size:
        raise ValueError(f"chunk_size {chunk_size} is not a multiple of the {codec.name} element size")
    if (fec_k, fec_m) != (0, 0) and not 1 <= fec_k < fec_m <= 255:
        raise ValueError(f"FEC needs 1 <= fec_k < fec_m <= 255 (or both 0), got k={fec_k}, m={fec_m}")
    specs, scales, blob = _quantise(tensors, codec)
    if not blob:
        raise ValueError("a model needs at least one weight")
    blocks = [blob[i : i + chunk_size] for i in range(0, len(blob), chunk_size)]
    manifest = ModelManifest(  # validated before its metadata is hashed (tensor names, shapes)
        robot_id=robot_id,
        model_version=model_version,
        codec=codec,
        tensors=specs,
        scales=scales,
        total_bytes=len(blob),
        chunk_size=chunk_size,
        chunk_count=len(blocks),
        blob_hash=bytes(BLOB_HASH_BYTES),
        fec_k=fec_k,
        fec_m=fec_m,
        source_time=time.time() if source_time is None else source_time,
    )
    manifest = dataclasses.replace(manifest, blob_hash=blob_hash(manifest, blob))
    chunks = [ModelChunk.make(robot_id, model_version, i, b) for i, b in enumerate(blocks)]
    if fec_k:
        parity = _parity_blocks(blocks, fec_k, fec_m, chunk_size)
        chunks += [ModelChunk.make(robot_id, model_version, len(blocks) + j, p, True) for j, p in enumerate(parity)]
    return manifest, chunks


# --------------------------------------------------------------------------- reassembly


class ChunkOutcome(StrEnum):
    """What the assembler did with one message; each outcome is counted in `ModelAssembler.counts`."""

    accepted = "accepted"
    duplicate = "duplicate"
    conflict = "conflict"  # same index, different (CRC-valid) payload: both dropped, the index is missing again
    buffered = "buffered"  # arrived before the manifest
    buffer_full = "buffer_full"
    digest_mismatch = "digest_mismatch"  # not the chunk the signed manifest lists: a forgery, never filed
    out_of_range = "out_of_range"
    bad_length = "bad_length"
    bad_value = "bad_value"  # a CRC-valid data chunk whose weights decode to NaN/inf: no sender makes one, not kept
    stale = "stale"  # an older model version of this robot
    newer = "newer"  # a newer model version: the caller should open a new assembler
    unknown_robot = "unknown_robot"
    crc_failure = "crc_failure"
    malformed = "malformed"
    unexpected = "unexpected"  # a valid message that is neither a manifest nor a chunk


class ChunkStore(MutableMapping[int, bytes]):
    """A model's data chunks by index: a mapping of chunk index to payload (bytes), each held in the bytes it
    came in. On the receiver's fast path that is the received message itself, its payload after the chunk's
    head (`ModelAssembler.file_fixed`): a chunk's payload is not copied when it arrives, only once, when the
    blob is joined at the end (`blob`, kept until the store changes: the weights check and the hash read the
    same join). Bytes, not a memoryview per chunk: bytes are not tracked by the garbage collector, and
    thousands of views per model made it run. Memory follows the chunks that arrived, not what a manifest
    declares (up to 4 GB). Empty until `allocate`."""

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.state = bytearray()  # per data chunk: 1 held, 0 not
        self.held = 0
        self.parts: list[bytes | None] = []  # per data chunk: the bytes its payload is in, where held
        self.heads = bytearray()  # per data chunk: where in parts[i] its payload starts (0, or a chunk's head)
        self._chunk_size = 1
        self._total = 0
        self._blob: bytes | None = None  # the last join, while nothing changed

    def allocate(self, manifest: ModelManifest) -> None:
        """Lay the store out for `manifest`."""
        self._reset()
        self.state = bytearray(manifest.chunk_count)
        self.parts = [None] * manifest.chunk_count
        self.heads = bytearray(manifest.chunk_count)
        self._chunk_size, self._total = manifest.chunk_size, manifest.total_bytes

    def release(self) -> None:
        """Empty the store (what it held is let go)."""
        self._reset()

    def chunk_length(self, index: int) -> int:
        """Payload bytes of data chunk `index`."""
        return min(self._chunk_size, self._total - index * self._chunk_size)

    def __contains__(self, index: object) -> bool:
        return type(index) is int and 0 <= index < len(self.state) and self.state[index] == 1

    def __getitem__(self, index: int) -> bytes:
        if index not in self:
            raise KeyError(index)
        part, head = self.parts[index], self.heads[index]
        return part[head:] if head else part  # type: ignore[index,return-value]  # held: not None

    def __setitem__(self, index: int, payload: bytes) -> None:
        if type(index) is not int or not 0 <= index < len(self.state):
            raise KeyError(index)
        n = self.chunk_length(index)
        if len(payload) != n:
            raise ValueError(f"chunk {index}: {len(payload)} bytes, its place in the blob holds {n}")
        self.hold(index, bytes(payload), 0)

    def hold(self, index: int, data: bytes, head: int) -> None:
        """Hold data chunk `index` (in range, of its right length: the caller checked) as the payload that starts
        at `head` in `data`, without a copy."""
        self.parts[index], self.heads[index] = data, head
        if not self.state[index]:
            self.held += 1
        self.state[index] = 1
        self._blob = None

    def __delitem__(self, index: int) -> None:
        if index not in self:
            raise KeyError(index)
        self.parts[index] = None
        self.state[index] = 0
        self.held -= 1
        self._blob = None

    def __len__(self) -> int:
        return self.held

    def __iter__(self) -> Iterator[int]:
        return (i for i, s in enumerate(self.state) if s)

    def view(self, index: int) -> memoryview:
        """Held chunk `index`'s payload, without a copy."""
        return memoryview(self.parts[index])[self.heads[index]:]  # type: ignore[arg-type]  # held: not None

    def blob(self) -> bytes:
        """The whole blob, zeros where a chunk is missing."""
        if self._blob is None:
            zeros = bytes(self._chunk_size)
            self._blob = b"".join(self.view(i) if self.state[i] else zeros[: self.chunk_length(i)]
                                  for i in range(len(self.parts)))
        return self._blob


class ModelAssembler:
    """Receiver side of one model upload (one robot, one version): collects, checks and counts chunks."""

    def __init__(
        self,
        robot_id: int,
        model_version: int,
        manifest: ModelManifest | None = None,
        max_buffered_bytes: int = 16 << 20,
        keep_candidates: bool = False,
    ) -> None:
        self.robot_id = robot_id
        self.model_version = model_version
        self.manifest: ModelManifest | None = None
        #: per chunk index, the digest the manifest lists (None: a manifest without digests, or none yet); a chunk
        #: whose payload differs is never filed, so a forged chunk can neither displace a genuine one nor conflict
        self._digests: list[bytes] | None = None
        #: before the manifest, keep every distinct copy of an index (a secured mission, whose manifest will list
        #: the digests): the first copy may be the forgery, and the manifest picks the genuine one
        self._keep_candidates = keep_candidates
        self._candidates: dict[int, list[ModelChunk]] = {}
        self._data = ChunkStore()
        self._unchecked: list[int] = []  # chunks file_fixed filed whose weights are not checked yet
        self._blob_ok: BlobCheck | None = None  # set from the manifest
        self._crc_seeds: list[int] = []  # per data chunk, from the manifest: its CRC is crc32(payload, seed)
        self.parity: dict[int, bytes] = {}
        self.counts: Counter[str] = Counter()
        self._buffer: dict[int, ModelChunk] = {}
        self._buffered_bytes = 0
        self._max_buffered_bytes = max_buffered_bytes
        self._value_ok: ChunkValueCheck = chunk_finite  # set from the manifest
        self._indices = 0  # data and parity chunks the manifest announces
        # From the manifest, for add_chunk's fast path: data chunks, the full chunks' length, the last one's.
        self._n_data = 0
        self._chunk_size = 0
        self._last_len = 0
        if manifest is not None:
            self.add_manifest(manifest)

    def _count(self, outcome: ChunkOutcome) -> ChunkOutcome:
        self.counts[outcome._value_] += 1  # not .value: an enum property is slow per chunk (docs/history.md)
        return outcome

    def _identity(self, robot_id: int, model_version: int) -> ChunkOutcome | None:
        if robot_id != self.robot_id:
            return ChunkOutcome.unknown_robot
        if model_version < self.model_version:
            return ChunkOutcome.stale
        if model_version > self.model_version:
            return ChunkOutcome.newer
        return None

    def add_manifest(self, manifest: ModelManifest) -> ChunkOutcome:
        """Take the manifest (once), then replay the chunks that came before it."""
        wrong = self._identity(manifest.robot_id, manifest.model_version)
        if wrong is not None:
            return self._count(wrong)
        if self.manifest is not None:
            return self._count(ChunkOutcome.duplicate if manifest == self.manifest else ChunkOutcome.conflict)
        self.manifest = manifest
        self._data.allocate(manifest)
        self._value_ok = chunk_value_check(manifest)
        self._blob_ok = blob_value_check(manifest)
        self._crc_seeds = chunk_crc_seeds(self.robot_id, self.model_version, manifest.chunk_count)
        self._indices = manifest.chunk_count + manifest.parity_count
        self._n_data, self._chunk_size = manifest.chunk_count, manifest.chunk_size
        self._last_len = chunk_byte_length(manifest, manifest.chunk_count - 1)
        d = manifest.chunk_digests
        self._digests = [d[i : i + CHUNK_DIGEST_BYTES] for i in range(0, len(d), CHUNK_DIGEST_BYTES)] if d else None
        self.counts["manifest"] += 1
        buffered, self._buffer, self._buffered_bytes = self._buffer, {}, 0
        candidates, self._candidates = self._candidates, {}
        for chunk in buffered.values():
            self.add_chunk(chunk)
        for copies in candidates.values():
            for chunk in copies:
                self.add_chunk(chunk)
        return ChunkOutcome.accepted

    def _digest_ok(self, index: int, payload: bytes | memoryview) -> bool:
        digests = self._digests
        return digests is None or chunk_digest(payload) == digests[index]

    @property
    def data(self) -> ChunkStore:
        """The data chunks held, by index (every one's weights checked)."""
        if self._unchecked:
            self._check_unchecked()
        return self._data

    def release(self) -> None:
        """Done with this model (it was rebuilt or given up): what it holds is let go. Nothing of
        what it held may be read any more."""
        self._data.release()
        self._unchecked, self._n_data = [], 0  # the fast paths decline from now on
        self._candidates = {}

    def add_chunk(self, chunk: ModelChunk) -> ChunkOutcome:
        """Check one (CRC-valid, decoded) chunk against the manifest and keep it; returns what happened."""
        # The usual case first, in one test: a new data chunk of this model, of its right length, whose weights
        # are finite. Anything else takes the checks below, which count what went wrong.
        index, payload = chunk.chunk_index, chunk.payload
        if (index < self._n_data and chunk.robot_id == self.robot_id and chunk.model_version == self.model_version
                and not chunk.is_parity and not self._data.state[index]
                and len(payload) == (self._chunk_size if index != self._n_data - 1 else self._last_len)
                and self._value_ok(self.manifest, index, payload)  # type: ignore[arg-type]  # _n_data > 0: it is set
                and (self._digests is None or self._digest_ok(index, payload))):
            self._data[index] = payload
            self.counts["accepted"] += 1
            return ChunkOutcome.accepted
        return self._add_chunk_checked(chunk)

    def file_fixed(self, index: int, crc: int, message: bytes, n: int) -> int:
        """File data chunk `index` straight from `message`, a chunk in wire's fixed layout whose head the caller
        read and found to be a data chunk of this model, crc32 `crc`, the rest of the message its payload of `n`
        bytes (the receiver's fast path, `common.wire.FIXED_CHUNK_HEAD`). Returns 0 when it is not a new chunk of
        its right length whose CRC matches: nothing was done or counted, and the caller takes the general path
        (decode, then add_chunk, which says and counts what it is); 1 when it was filed; 2 when that made every
        data chunk arrive (`complete`). The store keeps `message` itself (bytes): nothing is copied.

        Its weights are checked later, with those of every chunk filed so, at once (a numpy pass over their
        bytes, `_check_unchecked`): when the model is finished (`missing`, `data`: before recover reads
        anything), or when add_chunk gets another copy of it. Only then is it counted: accepted, or bad_value and
        dropped (the index is missing, and recovered as a lost chunk), as add_chunk would have counted it."""
        store = self._data
        if index >= self._n_data or store.state[index] or n != (
                self._chunk_size if index != self._n_data - 1 else self._last_len):
            return 0
        if crc32(memoryview(message)[CHUNK_HEAD_BYTES:], self._crc_seeds[index]) != crc:
            return 0
        if self._digests is not None and not self._digest_ok(index, memoryview(message)[CHUNK_HEAD_BYTES:]):
            return 0  # the general path counts it (digest_mismatch)
        store.hold(index, message, CHUNK_HEAD_BYTES)
        self._unchecked.append(index)
        return 2 if store.held == self._n_data else 1

    def _check_unchecked(self) -> None:
        # The weights of the chunks file_fixed filed, at once: over the whole blob when every chunk is in (the
        # join is kept for recover's hash and decoding: no extra copy), else over a join of theirs alone; one by
        # one where that finds a weight that fails, or where the codec's check depends on more than the bytes
        # (blob_value_check). Every chunk size is a multiple of the weights' size, so any join is aligned.
        indices, self._unchecked = self._unchecked, []
        store = self._data
        blob_ok = self._blob_ok
        if blob_ok is not None:
            joined = store.blob() if store.held == self._n_data else b"".join(store.view(i) for i in indices)
            if blob_ok(np.frombuffer(joined, dtype=np.uint8)):
                self.counts["accepted"] += len(indices)
                return
        bad = 0
        for i in indices:
            if not self._value_ok(self.manifest, i, store[i]):  # type: ignore[arg-type]
                del store[i]  # the index is missing again: retransmitted or rebuilt like a lost chunk
                bad += 1
        if len(indices) > bad:  # no zero entry: the counts must be those add_chunk would have made
            self.counts["accepted"] += len(indices) - bad
        if bad:
            self.counts[ChunkOutcome.bad_value._value_] += bad

    def _add_chunk_checked(self, chunk: ModelChunk) -> ChunkOutcome:
        wrong = self._identity(chunk.robot_id, chunk.model_version)
        if wrong is not None:
            return self._count(wrong)
        m = self.manifest
        if m is None and self._keep_candidates:
            copies = self._candidates.setdefault(chunk.chunk_index, [])
            if any((c.is_parity, c.payload) == (chunk.is_parity, chunk.payload) for c in copies):
                return self._count(ChunkOutcome.duplicate)
            if self._buffered_bytes + len(chunk.payload) > self._max_buffered_bytes:
                return self._count(ChunkOutcome.buffer_full)
            copies.append(chunk)
            self._buffered_bytes += len(chunk.payload)
            return self._count(ChunkOutcome.buffered)
        if m is None:
            held = self._buffer.get(chunk.chunk_index)
            if held is not None:
                if (held.is_parity, held.payload) == (chunk.is_parity, chunk.payload):
                    return self._count(ChunkOutcome.duplicate)
                del self._buffer[chunk.chunk_index]  # a conflict: keep neither (see below)
                self._buffered_bytes -= len(held.payload)
                return self._count(ChunkOutcome.conflict)
            if self._buffered_bytes + len(chunk.payload) > self._max_buffered_bytes:
                return self._count(ChunkOutcome.buffer_full)
            self._buffer[chunk.chunk_index] = chunk
            self._buffered_bytes += len(chunk.payload)
            return self._count(ChunkOutcome.buffered)
        index, payload = chunk.chunk_index, chunk.payload
        if index >= self._indices or chunk.is_parity != (index >= m.chunk_count):
            return self._count(ChunkOutcome.out_of_range)
        if len(payload) != chunk_byte_length(m, index):
            return self._count(ChunkOutcome.bad_length)
        if self._digests is not None and not self._digest_ok(index, payload):
            return self._count(ChunkOutcome.digest_mismatch)
        if not chunk.is_parity and not self._value_ok(m, index, payload):
            # A forgery or a buggy sender (the CRC only catches accidents): a held copy is kept, the index is
            # otherwise still missing and is retransmitted or rebuilt like a lost one.
            return self._count(ChunkOutcome.bad_value)
        if not chunk.is_parity and index in self._unchecked:
            self._check_unchecked()  # a copy file_fixed holds unchecked is checked before it is compared
        store = self.parity if chunk.is_parity else self._data
        if index in store:
            if store[index] == payload:
                return self._count(ChunkOutcome.duplicate)
            # Two CRC-valid copies disagree and nothing says which is right (the first may be the forgery):
            # keep neither, so the index is missing and recovery fetches or rebuilds it. A later copy is taken
            # anew (a retransmission); a repeated conflict drops it again.
            del store[index]
            return self._count(ChunkOutcome.conflict)
        store[index] = payload
        return self._count(ChunkOutcome.accepted)

    def count_crc_failure(self, error: ChunkCrcError | None = None) -> ChunkOutcome:
        """Count a chunk that decode() rejected for its CRC (the transport calls this)."""
        return self._count(ChunkOutcome.crc_failure)

    def add_bytes(self, data: bytes) -> ChunkOutcome:
        """Decode one network message (manifest or chunk) and take it; malformed input is counted, never raised."""
        try:
            msg = decode(data)
        except ChunkCrcError as err:
            return self.count_crc_failure(err)
        except WireError:
            return self._count(ChunkOutcome.malformed)
        if isinstance(msg, ModelManifest):
            return self.add_manifest(msg)
        if isinstance(msg, ModelChunk):
            return self.add_chunk(msg)
        return self._count(ChunkOutcome.unexpected)

    def missing(self) -> list[int]:
        """Data chunk indices not received yet (needs the manifest)."""
        if self.manifest is None:
            raise ModelRecoveryError(f"robot {self.robot_id} v{self.model_version}: no manifest yet")
        return np.flatnonzero(np.frombuffer(self.data.state, dtype=np.uint8) == 0).tolist()

    @property
    def complete(self) -> bool:
        """Every data chunk has arrived: the model can be finished (`recover`). The weights of chunks that
        file_fixed filed are checked then; one that fails makes its index missing again."""
        return self.manifest is not None and self._data.held == self._n_data


# --------------------------------------------------------------------------- recovery


@dataclass
class RecoveryReport:
    """How one model was rebuilt: chunks lost and how each was filled (docs/contract.md §5, report.json `models`)."""

    robot_id: int
    model_version: int
    codec: str
    bytes: int
    chunks: int
    parity_chunks: int
    lost: int = 0
    filled: dict[str, int] = field(default_factory=lambda: dict.fromkeys(RECOVERY_METHODS, 0))
    filled_by: dict[int, str] = field(default_factory=dict)
    unfilled: list[int] = field(default_factory=list)
    hash_verified: bool = False
    peers_used: int = 0
    weight_rmse: float | None = None
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def exact(self) -> bool:
        """The rebuilt blob is byte-identical to the sent one (its hash was checked)."""
        return self.hash_verified

    def to_dict(self) -> dict[str, object]:
        """The report.json `models` entry."""
        return {
            "robot": self.robot_id,
            "version": self.model_version,
            "codec": self.codec,
            "bytes": self.bytes,
            "chunks": self.chunks,
            "parity_chunks": self.parity_chunks,
            "lost": self.lost,
            "filled": dict(self.filled),
            "unfilled": len(self.unfilled),
            "hash_verified": self.hash_verified,
            "weight_rmse": self.weight_rmse,
            "counts": dict(self.counts),
        }


RepairCallback = Callable[[list[int]], Iterable[ModelChunk | bytes] | None]


def _fec_fill(assembler: ModelAssembler, missing: set[int]) -> dict[int, bytes]:
    """Data chunks that parity rebuilds exactly: a group with at least k of its m blocks decodes."""
    m = assembler.manifest
    assert m is not None
    k, n, cs = m.fec_k, m.fec_m, m.chunk_size
    decoder = zfec.Decoder(k, n)
    rebuilt: dict[int, bytes] = {}
    for g in sorted({i // k for i in missing}):
        blocks, nums = [], []
        for j in range(k):
            i = g * k + j
            if i >= m.chunk_count:  # padding of the last group: known zeros, never sent
                blocks.append(bytes(cs))
                nums.append(j)
            elif i in assembler.data:
                blocks.append(assembler.data[i].ljust(cs, b"\x00"))
                nums.append(j)
        for j in range(n - k):
            p = m.chunk_count + g * (n - k) + j
            if p in assembler.parity and len(blocks) < k:
                blocks.append(assembler.parity[p])
                nums.append(k + j)
        if len(blocks) < k:
            continue
        primary = decoder.decode(tuple(blocks[:k]), tuple(nums[:k]))
        for j, block in enumerate(primary):
            i = g * k + j
            if i in missing:
                rebuilt[i] = bytes(block[: chunk_byte_length(m, i)])
    return rebuilt


def _usable(vectors: Sequence[np.ndarray] | None, manifest: ModelManifest) -> list[np.ndarray]:
    """The peer (or fallback) vectors recover may use. A vector of the wrong length, or holding any weight that
    is not finite in the model (`weights_finite`: NaN, inf, or past float32 / a float16 tensor's range), is a
    broken model: it is ignored as a whole, for every chunk, and not counted in `peers_used`."""
    out = []
    for v in vectors or ():
        arr = np.asarray(v, dtype=np.float64).reshape(-1)
        if arr.shape == (manifest.n_elements,) and weights_finite(manifest, arr):
            out.append(arr)
    return out


def recover(
    assembler: ModelAssembler,
    order: Sequence[str] = RECOVERY_METHODS,
    peers: Sequence[np.ndarray] | None = None,
    fallback: np.ndarray | None = None,
    repair: RepairCallback | None = None,
) -> tuple[dict[str, np.ndarray], RecoveryReport]:
    """Rebuild the model, filling missing data chunks by the methods in `order`; raises ModelRecoveryError
    (with `.report`) if any chunk stays unfilled or an exact blob fails its hash. Never guesses silently."""
    unknown = [name for name in order if name not in RECOVERY_METHODS]
    if unknown:
        raise ValueError(f"unknown recovery methods {unknown}; choose from {RECOVERY_METHODS}")
    m = assembler.manifest
    if m is None:
        raise ModelRecoveryError(f"robot {assembler.robot_id} v{assembler.model_version}: the manifest never arrived")
    report = RecoveryReport(
        assembler.robot_id, assembler.model_version, m.codec.name, m.total_bytes, m.chunk_count, m.parity_count
    )
    missing = set(assembler.missing())
    report.lost = len(missing)
    approx: dict[int, np.ndarray] = {}  # chunk index -> filled float weights of its range
    peer_vectors = _usable(peers, m)
    fallback_vectors = _usable([fallback] if fallback is not None else None, m)

    def mark(index: int, method: str) -> None:
        missing.discard(index)
        report.filled[method] += 1
        report.filled_by[index] = method

    def lost_again() -> None:
        # A repair reply that conflicts with a held (or FEC-rebuilt) chunk drops it (ModelAssembler.add_chunk):
        # that chunk is lost now too, never silently left as zeros in the blob.
        for i in range(m.chunk_count):
            if i in assembler.data or i in missing or i in approx:
                continue
            how = report.filled_by.pop(i, None)
            if how is None:
                report.lost += 1
            else:
                report.filled[how] -= 1
            missing.add(i)

    for method in order:
        if not missing:
            break
        if method == "retransmit" and repair is not None:
            conflicts = assembler.counts["conflict"]
            for item in repair(sorted(missing)) or ():
                if isinstance(item, ModelChunk):
                    assembler.add_chunk(item)
                else:
                    assembler.add_bytes(item)
            if assembler.counts["conflict"] != conflicts:
                lost_again()
            for i in sorted(missing & assembler.data.keys()):
                mark(i, method)
        elif method == "fec" and m.fec_k:
            for i, payload in _fec_fill(assembler, missing).items():
                if not chunk_finite(m, i, payload):
                    assembler.counts[ChunkOutcome.bad_value.value] += 1  # rebuilt from a forged block: still lost
                    continue
                assembler.data[i] = payload
                mark(i, method)
        elif method in ("peer_mean", "fallback"):
            vectors = peer_vectors if method == "peer_mean" else fallback_vectors
            if not vectors:
                continue
            if method == "peer_mean":
                report.peers_used = len(vectors)
            for i in sorted(missing):
                start, stop = chunk_weight_range(m, i)
                approx[i] = np.mean([v[start:stop] for v in vectors], axis=0)
                mark(i, method)
    report.counts = dict(assembler.counts)
    if missing:
        report.unfilled = sorted(missing)
        raise ModelRecoveryError(
            f"robot {m.robot_id} v{m.model_version}: {len(missing)} of {m.chunk_count} chunks could not be filled "
            f"by {list(order)}",
            report,
        )
    blob = assembler.data.blob()
    if not approx:
        if blob_hash(m, blob) != m.blob_hash:
            raise ModelRecoveryError(f"robot {m.robot_id} v{m.model_version}: blob hash mismatch", report)
        report.hash_verified = True
    flat = decode_blob(m, blob)
    for i, values in approx.items():
        start, stop = chunk_weight_range(m, i)
        flat[start:stop] = values
    return unflatten(m, flat), report


def weight_rmse(
    recovered: Mapping[str, np.ndarray] | np.ndarray, original: Mapping[str, np.ndarray] | np.ndarray
) -> float:
    """Root-mean-square error over every weight (dicts are flattened in `original`'s order)."""
    if isinstance(original, Mapping):
        names = list(original)
        a = flatten_tensors({n: recovered[n] for n in names})  # type: ignore[index]
        b = flatten_tensors(original)
    else:
        a = np.asarray(recovered, dtype=np.float64).reshape(-1)
        b = np.asarray(original, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"cannot compare {a.shape[0]} weights with {b.shape[0]}")
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else 0.0
