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
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import wire
from common.chunks import (
    RECOVERY_METHODS,
    ChunkOutcome,
    ModelAssembler,
    ModelRecoveryError,
    flatten_tensors,
    recover,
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


# --------------------------------------------------------------------------- the two gaps the fuzzers found (fixed)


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
