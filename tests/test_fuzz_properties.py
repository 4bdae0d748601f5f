"""Property tests of everything that reads bytes from the network: `common.wire.decode` and the model-chunk
paths (`ModelAssembler.add_bytes` / `add_chunk` / `add_manifest`, `recover`).

tests/test_wire.py already feeds random bytes and mutated *golden* messages to decode and checks that only
WireError comes out; tests/test_chunks.py has hand-written hostile chunks. This file adds what they do not
check: random valid messages of every type (not just the golden ones), and, for every mutant that still
decodes, that it is valid (`common.testing.fuzzing.check_accepted`: every limit of docs/wire.md, re-encodes to the
same content); every prefix of every message type; huge declared lengths inside a valid envelope; inputs of
the wrong Python type; the assembler under random and mutated uploads; and that `recover` never calls a
model hash-verified unless it is, bit for bit, the model that was sent.
"""

from __future__ import annotations

import array
import random
import tracemalloc
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common import wire
from common.chunks import (
    RECOVERY_METHODS,
    ChunkOutcome,
    ModelAssembler,
    ModelRecoveryError,
    decode_blob,
    encode_model,
    flatten_tensors,
    recover,
    unflatten,
)
from common.testing import fuzzing
from common.wire import ModelChunk, ModelManifest, WireError, decode, encode

TYPES = list(wire.MESSAGE_TYPES)
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
RANDOMS = st.randoms(use_true_random=False)


def raises_wire_error(data: Any) -> None:
    with pytest.raises(WireError):
        decode(data)


# --------------------------------------------------------------------------- decode: valid and mutated messages


@FAST
@given(st.sampled_from(TYPES), RANDOMS)
def test_random_valid_messages_of_every_type_round_trip(cls: type[wire.Message], rnd: random.Random) -> None:
    msg = fuzzing.random_message(rnd, cls)
    fuzzing.check_message(msg)
    data = encode(msg)
    assert decode(data) == msg
    fuzzing.check_accepted(data, decode(data))


@pytest.mark.slow
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(TYPES), st.sampled_from(TYPES), RANDOMS)
def test_byte_mutants_are_rejected_or_valid(cls: type[wire.Message], other: type[wire.Message],
                                            rnd: random.Random) -> None:
    """Bit flips, interesting bytes, inserts, deletes, truncation, splices, huge lengths: WireError, or valid."""
    data = encode(fuzzing.random_message(rnd, cls))
    spliced = encode(fuzzing.random_message(rnd, other))
    fuzzing.decode_checked(fuzzing.mutate_bytes(data, rnd, spliced))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(TYPES), RANDOMS)
def test_field_mutants_are_rejected_or_valid(cls: type[wire.Message], rnd: random.Random) -> None:
    """Fields replaced by wrong types and values at and past every limit, binaries flipped or resized."""
    data = encode(fuzzing.random_message(rnd, cls))
    fuzzing.decode_checked(fuzzing.mutate_fields(data, rnd))


@FAST
@given(st.sampled_from(TYPES), RANDOMS)
def test_single_bit_flips_are_rejected_or_valid(cls: type[wire.Message], rnd: random.Random) -> None:
    data = bytearray(encode(fuzzing.random_message(rnd, cls)))
    for _ in range(8):
        pos = rnd.randrange(len(data))
        bit = 1 << rnd.randrange(8)
        data[pos] ^= bit
        fuzzing.decode_checked(bytes(data))
        data[pos] ^= bit


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(TYPES), RANDOMS)
def test_every_prefix_of_every_type_is_rejected(cls: type[wire.Message], rnd: random.Random) -> None:
    data = encode(fuzzing.random_message(rnd, cls))
    for n in range(len(data)):
        raises_wire_error(data[:n])
    raises_wire_error(data + data[:1])  # trailing bytes


# --------------------------------------------------------------------------- decode: huge lengths, wrong types

LIMIT_BREAKERS = [
    msgpack.packb(b"\x00" * (wire.MAX_BIN_BYTES + 1), use_bin_type=True),
    msgpack.packb("x" * (wire.MAX_STR_CHARS * 4 + 1)),
    msgpack.packb([0] * (wire.MAX_ARRAY_LEN + 1)),
    msgpack.packb({str(i): 0 for i in range(wire.MAX_MAP_LEN + 1)}),
    msgpack.packb(msgpack.ExtType(1, b"x")),
    b"\x91" * 2000 + b"\x00",  # nested arrays deeper than any message
]


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.TYPE_NAME)
def test_huge_declared_lengths_in_every_field(cls: type[wire.Message]) -> None:
    """Each field in turn replaced by a header that declares far more data than follows (or more than the
    decoder's limits allow, with the data present): WireError, quickly, without allocating the declared size."""
    msg = fuzzing.random_message(random.Random(cls.TYPE_CODE), cls)
    obj = msgpack.unpackb(encode(msg))
    header = bytes([0x90 | len(obj)])
    parts = [msgpack.packb(v, use_bin_type=True) for v in obj]
    tracemalloc.start()
    try:
        for i in range(len(parts)):
            for bad in (*fuzzing.HUGE_HEADERS, *LIMIT_BREAKERS):
                raises_wire_error(header + b"".join(parts[:i]) + bad + b"".join(parts[i + 1 :]))
                raises_wire_error(header + b"".join(parts[:i]) + bad)  # declared, then the data ends
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, f"decoding hostile lengths allocated {peak / 1e6:.1f} MB"


def test_over_limit_message_with_a_valid_prefix() -> None:
    data = encode(fuzzing.random_message(random.Random(1), wire.TasksMessage))
    raises_wire_error(data + b"\x00" * wire.MAX_MESSAGE_BYTES)


@pytest.mark.parametrize(
    "data",
    [0, 1.5, True, "\x97\x01", ["\x97"], (1, 2), {1: 2}, object(), np.zeros(4, dtype=np.uint8), array.array("B", b"ab"),
     bytes, msgpack.ExtType(1, b"x")],
    ids=lambda d: type(d).__name__,
)
def test_inputs_of_the_wrong_python_type(data: Any) -> None:
    raises_wire_error(data)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.TYPE_NAME)
def test_odd_buffers_decode_the_same_or_raise_wire_error(cls: type[wire.Message]) -> None:
    data = encode(fuzzing.random_message(random.Random(7), cls))
    words = np.frombuffer(data.ljust(-(-len(data) // 4) * 4, b"\x00"), dtype=np.uint32)
    for buf in (memoryview(bytearray(data)), memoryview(data)[0:], memoryview(words), memoryview(np.frombuffer(
            data * 2, dtype=np.uint8)[::2])):
        try:
            msg = decode(buf)
        except WireError:
            continue
        fuzzing.check_accepted(bytes(buf), msg)


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.TYPE_NAME)
def test_expected_type_mismatch_is_a_wire_error(cls: type[wire.Message]) -> None:
    data = encode(fuzzing.random_message(random.Random(3), cls))
    for other in TYPES:
        if other is cls:
            assert isinstance(decode(data, other), cls)
        else:
            with pytest.raises(WireError, match="expected"):
                decode(data, other)


# --------------------------------------------------------------------------- the assembler


@FAST
@given(st.lists(st.binary(max_size=64), max_size=20), RANDOMS)
def test_add_bytes_counts_anything_and_never_raises(junk: list[bytes], rnd: random.Random) -> None:
    upload = fuzzing.random_upload(rnd)
    others = [encode(fuzzing.random_message(rnd)) for _ in range(3)]  # other types, other robots
    stream = [*upload.messages, *junk, *others]
    stream += [fuzzing.mutate_bytes(rnd.choice(stream), rnd) for _ in range(5)]
    rnd.shuffle(stream)
    result = fuzzing.check_upload(upload, stream, order=("retransmit", "fec"))
    assert result.result in ("exact", "refused")


def _mutate_upload(upload: fuzzing.Upload, rnd: random.Random, n: int, with_manifest: bool) -> list[bytes]:
    """The upload's messages with n of them damaged (never the manifest unless asked), some dropped, some
    repeated, shuffled. A 'forged' chunk has a fresh CRC over a wrong payload: CRC cannot catch it."""
    msgs = upload.messages
    first = 0 if with_manifest else 1
    for _ in range(n):
        i = rnd.randrange(first, len(msgs))
        kind = rnd.randrange(4)
        if kind == 0 or i == 0:
            msgs[i] = fuzzing.mutate_bytes(msgs[i], rnd)
        elif kind == 1:
            msgs[i] = fuzzing.mutate_fields(msgs[i], rnd)
        else:
            c = upload.chunks[i - 1]
            payload = bytearray(c.payload)
            payload[rnd.randrange(len(payload))] ^= 1 << rnd.randrange(8)
            msgs[i] = encode(ModelChunk.make(c.robot_id, c.model_version, c.chunk_index, bytes(payload), c.is_parity))
    msgs = [m for m in msgs if rnd.random() > 0.15] + [rnd.choice(msgs) for _ in range(rnd.randint(0, 3))]
    rnd.shuffle(msgs)
    return msgs


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(RANDOMS, st.integers(1, 3), st.sampled_from([("fec",), ("retransmit",), ("retransmit", "fec")]))
def test_exact_recovery_never_accepts_wrong_bytes(rnd: random.Random, n: int, order: tuple[str, ...]) -> None:
    """Mutated, forged, lost, duplicated and reordered chunks (data and parity), FEC and retransmission with
    a repair source that may be damaged too: the model is bit-identical to the sent one, or refused."""
    upload = fuzzing.random_upload(rnd)
    received = _mutate_upload(upload, rnd, n, with_manifest=False)
    repair = _mutate_upload(upload, rnd, 1, with_manifest=False)[1:] if rnd.random() < 0.7 else upload.messages[1:]
    result = fuzzing.check_upload(upload, received, order=order, repair=repair)
    assert result.result in ("exact", "refused")


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(RANDOMS, st.integers(1, 3), st.permutations(RECOVERY_METHODS))
# Was "non-finite-kept-chunk" (fixed): a forged fp32 chunk decoding to NaN was kept while peer mean filled others.
@example(random.Random(379), 2, ["fec", "peer_mean", "retransmit", "fallback"])
def test_approximate_recovery_is_never_called_verified(rnd: random.Random, n: int, order: list[str]) -> None:
    upload = fuzzing.random_upload(rnd)
    flat = flatten_tensors(upload.expected, upload.manifest)
    peers = [flat + rnd.uniform(-0.1, 0.1), flat[:-1], np.full_like(flat, np.nan)]  # wrong size and NaN: ignored
    received = _mutate_upload(upload, rnd, n, with_manifest=False)
    fuzzing.check_upload(upload, received, order=order, repair=upload.messages[1:], peers=peers,
                         fallback=np.zeros_like(flat))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(RANDOMS, st.permutations(RECOVERY_METHODS))
def test_mutated_manifests_raise_only_typed_errors(rnd: random.Random, order: list[str]) -> None:
    """A damaged manifest: refused, or a model, never an untyped exception; a model called hash-verified is the
    one sent (the blob hash covers the manifest's decoding metadata)."""
    upload = fuzzing.random_upload(rnd)
    msgs = upload.messages
    msgs[0] = fuzzing.mutate_bytes(msgs[0], rnd) if rnd.random() < 0.5 else fuzzing.mutate_fields(msgs[0], rnd)
    flat = flatten_tensors(upload.expected, upload.manifest)
    fuzzing.check_upload(upload, msgs, order=order, repair=upload.messages[1:], peers=[flat])


def test_a_manifest_declaring_4_gb_allocates_nothing() -> None:
    """A valid manifest may declare 65,536 chunks of 60 KiB (4 GB): the assembler and recover must not size
    anything by it before the chunks are there."""
    n = 61_440 * 65_536 - 7  # the last chunk is 61,433 bytes
    huge = ModelManifest(robot_id=1, model_version=1, codec="int8", tensors=[("w", (n,), "float32")], scales=[1.0],
                         total_bytes=n, chunk_size=61_440, chunk_count=65_536, blob_hash=bytes(16), fec_k=0, fec_m=0,
                         source_time=0.0)
    tracemalloc.start()
    try:
        asm = ModelAssembler(1, 1)
        assert asm.add_bytes(encode(huge)) == ChunkOutcome.accepted
        assert asm.add_chunk(ModelChunk.make(1, 1, 3, b"\x01" * 61_440)) == ChunkOutcome.accepted
        assert asm.add_chunk(ModelChunk.make(1, 1, 65_535, b"\x01" * 61_440)) == ChunkOutcome.bad_length
        for order in (("retransmit", "fec"), RECOVERY_METHODS):
            with pytest.raises(ModelRecoveryError):
                recover(asm, order=order, peers=[np.zeros(10)], repair=lambda missing: [b"junk"])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 32 << 20, f"a 4 GB manifest made the receiver allocate {peak / 1e6:.0f} MB"


def test_recover_checks_its_order_argument() -> None:
    upload = fuzzing.random_upload(random.Random(5))
    asm = ModelAssembler(1, 1, upload.manifest)
    with pytest.raises(ValueError, match="unknown recovery"):
        recover(asm, order=["guess"])


# --------------------------------------------------------------------------- the gaps the fuzzers found (fixed)


def test_a_changed_scale_fails_hash_verification() -> None:
    """Was "manifest-not-hashed": the blob hash now covers the scales and tensor specs, so a flipped scale bit
    (the manifest still decodes) is a hash mismatch, not wrong weights reported as exact."""
    rnd = random.Random(11)
    while (upload := fuzzing.random_upload(rnd)).manifest.codec != wire.Codec.int8:
        pass
    obj = msgpack.unpackb(upload.messages[0])
    scales = bytearray(obj[6])
    scales[0] ^= 0x08  # a low mantissa bit of the first tensor's scale
    obj[6] = bytes(scales)
    messages = [msgpack.packb(obj, use_bin_type=True), *upload.messages[1:]]
    result = fuzzing.check_upload(upload, messages, order=("fec",))
    assert result.result == "refused" and result.report.lost == 0  # every chunk there: refused for the hash
    asm = ModelAssembler(1, 1)
    for data in messages:
        asm.add_bytes(data)
    with pytest.raises(ModelRecoveryError, match="hash mismatch"):
        recover(asm, order=("fec",))


def test_a_relabelled_chunk_is_not_kept_under_peer_mean() -> None:
    """Was "chunk-crc-excludes-header": a chunk relabelled to another index now fails its CRC; and one forged
    with a fresh CRC for that index conflicts with the real copy, so both are dropped and peer-filled."""
    rnd = random.Random(4)
    while (upload := fuzzing.random_upload(rnd)).manifest.chunk_count < 4 or upload.manifest.fec_k:
        pass
    msgs = upload.messages
    last = upload.manifest.chunk_count - 1
    obj = msgpack.unpackb(msgs[1])  # data chunk 0 ...
    obj[4] = last - 1  # ... claims to be chunk last-1 (same length as chunk 0 unless it is the short last chunk)
    relabelled = msgpack.packb(obj, use_bin_type=True)
    received = [msgs[0], relabelled, *msgs[2:]]  # chunk 0 "lost", the fake arrives before the real last-1
    flat = flatten_tensors(upload.expected, upload.manifest)
    result = fuzzing.check_upload(upload, received, order=("peer_mean",), peers=[flat + 0.5])
    assert result.result == "approximate" and result.report.counts.get("crc_failure") == 1
    assert result.report.filled_by == {0: "peer_mean"} and "conflict" not in result.report.counts
    assert fuzzing.kept_chunks_intact(upload, result), "chunk last-1 holds chunk 0's weights"

    forged = ModelChunk.make(1, 1, last - 1, upload.chunks[0].payload)  # a valid CRC: only the conflict tells
    result = fuzzing.check_upload(upload, [msgs[0], encode(forged), *msgs[2:]], order=("peer_mean",),
                                  peers=[flat + 0.5])
    assert result.result == "approximate" and result.report.counts.get("conflict") == 1
    assert result.report.filled_by == {0: "peer_mean", last - 1: "peer_mean"}
    assert fuzzing.kept_chunks_intact(upload, result)


def _upload(tensors: dict[str, np.ndarray], codec: str, size: int, fec: tuple[int, int] = (0, 0)) -> fuzzing.Upload:
    manifest, chunks = encode_model(tensors, codec, size, 1, 1, *fec, source_time=1.0)
    blob = b"".join(c.payload for c in chunks if not c.is_parity)
    return fuzzing.Upload(tensors, manifest, chunks, unflatten(manifest, decode_blob(manifest, blob)))


def _nan_forgery(upload: fuzzing.Upload, index: int) -> ModelChunk:
    """Data chunk `index` with its first weight's exponent bits all set (NaN or inf) and a fresh, valid CRC."""
    m, c = upload.manifest, upload.chunks[index]
    payload = bytearray(c.payload)
    if m.codec == wire.Codec.fp32:
        payload[3] |= 0x7F
        payload[2] |= 0x80
    else:
        payload[1] |= 0x7C
    return ModelChunk.make(c.robot_id, c.model_version, index, bytes(payload))


@pytest.mark.parametrize("codec", [wire.Codec.fp32, wire.Codec.fp16], ids=lambda c: c.name)
def test_a_chunk_decoding_to_nan_is_not_kept_under_peer_mean(codec: wire.Codec) -> None:
    """Was "non-finite-kept-chunk" (hypothesis: n=2, order fec, peer_mean, retransmit, fallback): a CRC-valid
    chunk whose weights decode to NaN/inf was kept while peer mean filled a lost chunk, so no hash was checked
    and the "approximate" model held NaN. No sender encodes such a weight: the chunk is `bad_value`, not
    kept, and is filled like a lost one; a wrong-size and a NaN peer are ignored as a whole."""
    rnd = random.Random(2)
    while (m := (upload := fuzzing.random_upload(rnd)).manifest).codec != codec or m.chunk_count < 3 or m.fec_k:
        pass
    msgs = upload.messages
    flat = flatten_tensors(upload.expected, upload.manifest)
    peers = [flat + 0.05, flat[:-1], np.full_like(flat, np.nan)]
    received = [msgs[0], encode(_nan_forgery(upload, 1)), *msgs[3:]]  # chunk 0 lost, chunk 1 forged
    result = fuzzing.check_upload(upload, received, order=["fec", "peer_mean", "retransmit", "fallback"],
                                  repair=msgs[1:], peers=peers, fallback=np.zeros_like(flat))
    assert result.result == "approximate" and result.report.counts.get("bad_value") == 1
    assert result.report.filled_by == {0: "peer_mean", 1: "peer_mean"} and result.report.peers_used == 1
    assert fuzzing.kept_chunks_intact(upload, result)
    # With retransmission first the real chunk 1 is taken (no conflict with the forgery: it was never held).
    result = fuzzing.check_upload(upload, received, order=RECOVERY_METHODS, repair=msgs[1:], peers=peers)
    assert result.result == "exact" and result.report.filled_by == {0: "retransmit", 1: "retransmit"}
    # A forged copy after the real one: the real one stays.
    asm = ModelAssembler(1, 1, upload.manifest)
    assert asm.add_chunk(upload.chunks[1]) == ChunkOutcome.accepted
    assert asm.add_chunk(_nan_forgery(upload, 1)) == ChunkOutcome.bad_value and asm.data[1] == upload.chunks[1].payload


def test_peers_and_fallback_out_of_the_models_range_are_ignored() -> None:
    """A peer is used whole or not at all: one with a weight that is not finite as the model holds it (NaN, inf,
    past float32, past float16 in a float16 tensor) is ignored for every chunk, like a wrong-size one."""
    tensors = {"a": np.linspace(-1, 1, 8, dtype=np.float16), "b": np.linspace(-1, 1, 8, dtype=np.float32)}
    upload = _upload(tensors, "fp32", 16)  # 4 chunks of 4 weights
    flat = flatten_tensors(tensors, upload.manifest)
    past16, past32, inf = flat.copy(), flat.copy(), flat.copy()
    past16[7] = 1e5  # finite as float32, inf as the float16 tensor "a"
    past32[12] = 1e39  # finite as float64, inf as float32
    inf[0] = np.inf
    received = [upload.messages[0], *upload.messages[2:]]  # chunk 0 (weights 0-3 of "a") lost
    for bad in (past16, past32, inf):
        result = fuzzing.check_upload(upload, received, order=("peer_mean", "fallback"), peers=[bad, flat + 0.25],
                                      fallback=bad)
        assert result.result == "approximate" and result.report.peers_used == 1
        np.testing.assert_allclose(result.model["a"][:4], (flat[:4] + 0.25).astype(np.float16))
        refused = fuzzing.check_upload(upload, received, order=("peer_mean", "fallback"), peers=[bad], fallback=bad)
        assert refused.result == "refused" and refused.report.peers_used == 0


def test_a_chunk_fec_rebuilds_as_nan_is_not_kept() -> None:
    """A forged parity chunk (valid CRC) makes FEC rebuild a NaN chunk: it stays lost for the next method."""
    tensors = {"w": np.linspace(-1.5, 1.5, 6, dtype=np.float32)}
    upload = _upload(tensors, "fp32", 8, fec=(1, 2))
    manifest, chunks = upload.manifest, upload.chunks
    parity = next(c for c in chunks if c.is_parity and c.chunk_index == manifest.chunk_count)  # k=1: a copy of 0
    nan = ModelChunk.make(1, 1, parity.chunk_index, np.full(2, np.nan, dtype="<f4").tobytes(), True)
    received = [upload.messages[0], *upload.messages[2:1 + manifest.chunk_count], encode(nan)]  # chunk 0 lost
    flat = flatten_tensors(tensors, manifest)
    result = fuzzing.check_upload(upload, received, order=("fec", "peer_mean"), peers=[flat + 0.5])
    assert result.result == "approximate" and result.report.counts.get("bad_value") == 1
    assert result.report.filled_by == {0: "peer_mean"}


@pytest.mark.parametrize("peak", [1e-44, 1.4e-45, 1e-40])
def test_a_subnormal_peak_gets_a_positive_int8_scale(peak: float) -> None:
    """Found by test_add_bytes_counts_anything_and_never_raises (HypothesisRandom draws subnormal uniforms):
    int8's scale peak / 127 rounded to 0 in float32, and the manifest (scales > 0) could not be built."""
    tensors = {"w": np.array([peak, -peak / 2, 0.0], dtype=np.float32)}
    upload = _upload(tensors, "int8", 3)
    assert upload.manifest.scales[0] > 0
    result = fuzzing.check_upload(upload, upload.messages, order=())
    assert result.result == "exact" and np.all(np.abs(result.model["w"] - tensors["w"]) <= peak)


def _file_from_bytes(asm: ModelAssembler, data: bytes) -> None:
    """As the AP's fast path: a data chunk of this model in wire's fixed layout through file_fixed, anything it
    declines (and everything else) through add_bytes."""
    head = wire.parse_fixed_data_chunk(data)
    if head is not None:
        rid, ver, index, crc, n = head
        if (rid, ver) == (asm.robot_id, asm.model_version) and asm.file_fixed(index, crc, data, n):
            return
    asm.add_bytes(data)


def _recovered(asm: ModelAssembler, order: list[str], repair: list[bytes], peers: list[np.ndarray]) -> tuple:
    try:
        model, report = recover(asm, order=order, repair=lambda missing: list(repair), peers=peers)
    except ModelRecoveryError as e:
        return "refused", e.report.to_dict() if e.report is not None else None, None
    return "rebuilt", report.to_dict(), {k: v.tobytes() for k, v in model.items()}


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(RANDOMS, st.integers(1, 3), st.permutations(RECOVERY_METHODS))
def test_chunks_filed_from_their_bytes_end_as_decoded_ones(rnd: random.Random, n: int, order: list[str]) -> None:
    """Mutated, forged (NaN weights too), lost, repeated and reordered chunks: filed as the AP files them from
    their bytes (file_fixed, then add_bytes for what it declines), the model is recovered to the same bytes with
    the same report and counts as when every message goes through add_bytes."""
    upload = fuzzing.random_upload(rnd)
    received = _mutate_upload(upload, rnd, n, with_manifest=False)
    if upload.manifest.codec == wire.Codec.fp32 and upload.manifest.chunk_count > 1 and rnd.random() < 0.5:
        c = upload.chunks[rnd.randrange(upload.manifest.chunk_count)]
        payload = bytearray(c.payload)
        payload[3] |= 0x7F  # a NaN or inf weight under a valid CRC
        payload[2] |= 0x80
        received.insert(rnd.randrange(len(received) + 1), encode(ModelChunk.make(1, 1, c.chunk_index, bytes(payload))))
    flat = flatten_tensors(upload.expected, upload.manifest)
    results = []
    for fast in (True, False):
        asm = ModelAssembler(1, 1)
        for data in received:
            if fast:
                _file_from_bytes(asm, data)
            else:
                asm.add_bytes(data)
        results.append(_recovered(asm, order, upload.messages[1:], [flat + 0.01]))
    assert results[0] == results[1]
