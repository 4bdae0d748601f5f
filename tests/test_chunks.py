"""Model blobs: codecs, chunk weight ranges, FEC, peer-mean / fallback / retransmit recovery, hostile chunks."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import struct
from pathlib import Path

import numpy as np
import pytest

from common.chunks import (
    ChunkOutcome,
    ModelAssembler,
    ModelRecoveryError,
    blob_hash,
    chunk_byte_length,
    chunk_finite,
    chunk_value_check,
    chunk_weight_range,
    decode_blob,
    encode_model,
    flatten_tensors,
    recover,
    unflatten,
    weight_rmse,
)
from common.wire import ModelChunk, ModelManifest, decode, encode

MLP_SHAPES = {"W1": (256, 13), "b1": (256,), "W2": (256, 256), "b2": (256,), "W3": (256, 256), "b3": (256,),
              "W4": (8, 256), "b4": (8,)}


def model(seed: int = 0, shapes: dict | None = None, scale: float = 0.1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shapes = shapes or {"w1": (7, 5), "b1": (7,), "w2": (3, 7), "b2": (3,)}  # 35 + 7 + 21 + 3 = 66 weights
    return {n: (rng.standard_normal(s) * scale).astype(np.float32) for n, s in shapes.items()}


def assemble(manifest, chunks, drop=(), robot_id=1, version=1) -> ModelAssembler:
    asm = ModelAssembler(robot_id, version, manifest)
    for c in chunks:
        if c.chunk_index not in drop:
            assert asm.add_chunk(c) == ChunkOutcome.accepted
    return asm


# --------------------------------------------------------------------------- codecs and layout


def test_fp32_round_trip_is_exact_and_keeps_shapes() -> None:
    t = model()
    manifest, chunks = encode_model(t, "fp32", 64, robot_id=1, model_version=1)
    out, report = recover(assemble(manifest, chunks))
    assert list(out) == list(t) and report.hash_verified and report.lost == 0
    for name in t:
        assert out[name].dtype == np.float32 and out[name].shape == t[name].shape
        np.testing.assert_array_equal(out[name], t[name])


def test_fp16_error_bound() -> None:
    t = model(scale=3.0)
    manifest, chunks = encode_model(t, "fp16", 64, 1, 1)
    out, _ = recover(assemble(manifest, chunks))
    flat, ref = flatten_tensors(out), flatten_tensors(t)
    assert np.all(np.abs(flat - ref) <= np.abs(ref) * 2.0**-11 + 2.0**-24)
    assert manifest.total_bytes == 2 * 66


def test_int8_error_bound_per_tensor_scale() -> None:
    t = model()
    t["b2"] = t["b2"] * 100  # a tensor with a very different range keeps its own scale
    manifest, chunks = encode_model(t, "int8", 16, 1, 1)
    out, _ = recover(assemble(manifest, chunks))
    for spec, scale in zip(manifest.tensors, manifest.scales, strict=True):
        assert scale == pytest.approx(np.abs(t[spec.name]).max() / 127, rel=1e-6)
        assert np.abs(out[spec.name] - t[spec.name]).max() <= scale / 2 * (1 + 1e-5)
    assert manifest.total_bytes == 66 and manifest.chunk_count == 5


def test_int8_all_zero_tensor() -> None:
    t = {"z": np.zeros(10, np.float32), "w": np.ones(3, np.float32)}
    manifest, chunks = encode_model(t, "int8", 8, 1, 1)
    out, _ = recover(assemble(manifest, chunks))
    np.testing.assert_array_equal(out["z"], 0)
    np.testing.assert_array_equal(out["w"], 1)


def test_other_dtypes_decode_back_to_their_dtype() -> None:
    t = {"a": np.arange(6, dtype=np.float64).reshape(2, 3), "b": np.ones(2, np.float16)}
    manifest, chunks = encode_model(t, "fp32", 8, 1, 1)
    out, _ = recover(assemble(manifest, chunks))
    assert out["a"].dtype == np.float64 and out["b"].dtype == np.float16
    np.testing.assert_array_equal(out["a"], t["a"])


@pytest.mark.parametrize(("codec", "chunk_size"), [("fp32", 12), ("fp16", 10), ("int8", 7), ("fp32", 1024)])
def test_each_chunk_is_a_fixed_weight_range(codec: str, chunk_size: int) -> None:
    t = model()
    manifest, chunks = encode_model(t, codec, chunk_size, 1, 1)
    full = decode_blob(manifest, b"".join(c.payload for c in chunks))
    expected_stop = 0
    for c in chunks:
        start, stop = chunk_weight_range(manifest, c.chunk_index)
        assert start == expected_stop and stop > start  # contiguous, no overlap, no split element
        assert len(c.payload) == (stop - start) * manifest.codec.element_size
        expected_stop = stop
        # the range decodes from this chunk alone: stitch it into zeros and compare
        blob = bytearray(manifest.total_bytes)
        offset = c.chunk_index * chunk_size
        blob[offset : offset + len(c.payload)] = c.payload
        np.testing.assert_array_equal(decode_blob(manifest, bytes(blob))[start:stop], full[start:stop])
    assert expected_stop == manifest.n_elements
    with pytest.raises(IndexError):
        chunk_weight_range(manifest, manifest.chunk_count)


def test_bad_arguments() -> None:
    t = model()
    with pytest.raises(ValueError, match="multiple"):
        encode_model(t, "fp32", 10, 1, 1)
    with pytest.raises(ValueError, match="FEC"):
        encode_model(t, "fp32", 16, 1, 1, fec_k=4, fec_m=4)
    with pytest.raises(ValueError, match="non-finite"):
        encode_model({"x": np.array([np.nan], np.float32)}, "fp32", 16, 1, 1)
    with pytest.raises(ValueError, match="fp16 range"):
        encode_model({"x": np.array([1e6], np.float32)}, "fp16", 16, 1, 1)
    with pytest.raises(ValueError, match="dtype"):
        encode_model({"x": np.arange(3)}, "fp32", 16, 1, 1)
    with pytest.raises(KeyError):
        encode_model(t, "fp8", 16, 1, 1)


def test_wire_round_trip_of_manifest_and_chunks() -> None:
    manifest, chunks = encode_model(model(), "int8", 16, 3, 9, fec_k=2, fec_m=3, source_time=5.0)
    assert decode(encode(manifest)) == manifest
    assert all(decode(encode(c)) == c for c in chunks)
    assert [c.is_parity for c in chunks] == [False] * 5 + [True] * 3


# --------------------------------------------------------------------------- FEC


def test_fec_recovers_up_to_m_minus_k_losses_per_group_exactly() -> None:
    t = model()
    k, m = 3, 5
    manifest, chunks = encode_model(t, "fp32", 16, 1, 1, fec_k=k, fec_m=m)  # 17 data chunks: 6 groups, last padded
    assert manifest.chunk_count == 17 and manifest.parity_count == 12
    groups = [[g * k + j for j in range(k) if g * k + j < 17] + [17 + g * 2, 18 + g * 2] for g in range(6)]
    for g, members in enumerate(groups):
        for lost in itertools.chain.from_iterable(itertools.combinations(members, r) for r in (1, 2)):
            out, report = recover(assemble(manifest, chunks, drop=lost), order=["fec"])
            lost_data = [i for i in lost if i < 17]
            assert report.filled["fec"] == len(lost_data) == report.lost, (g, lost)
            assert report.hash_verified
            np.testing.assert_array_equal(flatten_tensors(out), flatten_tensors(t))


def test_fec_does_not_recover_beyond_its_parity() -> None:
    t = model()
    manifest, chunks = encode_model(t, "fp32", 16, 1, 1, fec_k=3, fec_m=5)
    drop = {0, 1, 17}  # three of group 0's five blocks; group 1 loses one and still decodes
    with pytest.raises(ModelRecoveryError) as err:
        recover(assemble(manifest, chunks, drop=drop | {4}), order=["fec"])
    assert err.value.report.unfilled == [0, 1] and err.value.report.filled["fec"] == 1


def test_fec_partial_last_group() -> None:
    # 2 data chunks in the last group of k=4: the two virtual zero blocks count towards k
    t = {"w": np.arange(24, dtype=np.float32)}
    manifest, chunks = encode_model(t, "fp32", 16, 1, 1, fec_k=4, fec_m=5)  # 6 chunks, last one 16 bytes
    assert manifest.chunk_count == 6 and manifest.parity_count == 2
    out, report = recover(assemble(manifest, chunks, drop={5}), order=["fec"])
    assert report.filled["fec"] == 1 and report.hash_verified
    np.testing.assert_array_equal(out["w"], t["w"])


# --------------------------------------------------------------------------- peer mean, fallback, retransmit, order


def test_peer_mean_fills_exactly_the_lost_ranges() -> None:
    t = model(0)
    peers = [flatten_tensors(model(s)) for s in (1, 2, 3)]
    manifest, chunks = encode_model(t, "fp32", 16, 1, 1)
    lost = {1, 5}
    out, report = recover(assemble(manifest, chunks, drop=lost), peers=peers)
    flat, ref = flatten_tensors(out), flatten_tensors(t)
    mask = np.zeros(manifest.n_elements, bool)
    for i in lost:
        start, stop = chunk_weight_range(manifest, i)
        mask[start:stop] = True
        np.testing.assert_allclose(flat[start:stop], np.mean(peers, axis=0)[start:stop], rtol=1e-6)
    np.testing.assert_array_equal(flat[~mask], ref[~mask])
    assert report.filled == {"retransmit": 0, "fec": 0, "peer_mean": 2, "fallback": 0}
    assert report.lost == 2 and not report.hash_verified and report.peers_used == 3
    assert report.to_dict()["filled"]["peer_mean"] == 2


def test_peers_of_the_wrong_size_are_ignored_then_fallback() -> None:
    t = model(0)
    manifest, chunks = encode_model(t, "int8", 16, 1, 1)
    initial = flatten_tensors(model(9))
    out, report = recover(assemble(manifest, chunks, drop={0}), peers=[np.zeros(5)], fallback=initial)
    start, stop = chunk_weight_range(manifest, 0)
    np.testing.assert_allclose(flatten_tensors(out)[start:stop], initial[start:stop], rtol=1e-6)
    assert report.filled["fallback"] == 1 and report.peers_used == 0


def test_retransmit_callback_gets_the_missing_indices() -> None:
    t = model()
    manifest, chunks = encode_model(t, "fp16", 16, 1, 1)
    asked = []

    def repair(missing: list[int]) -> list:
        asked.append(missing)
        return [encode(chunks[missing[0]]), chunks[missing[1]]]  # raw bytes or decoded chunks; only two of three

    asm = assemble(manifest, chunks, drop={0, 3, 6})
    out, report = recover(asm, order=["retransmit", "fallback"], repair=repair, fallback=flatten_tensors(t))
    assert asked == [[0, 3, 6]]
    assert report.filled["retransmit"] == 2 and report.filled["fallback"] == 1


def test_retransmit_returning_none_falls_through() -> None:
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1)
    with pytest.raises(ModelRecoveryError, match="could not be filled") as err:
        recover(assemble(manifest, chunks, drop={2}), order=["retransmit"], repair=lambda missing: None)
    assert err.value.report.unfilled == [2] and err.value.report.lost == 1


def test_order_is_respected() -> None:
    t = model()
    manifest, chunks = encode_model(t, "fp32", 16, 1, 1, fec_k=4, fec_m=6)
    peers = [flatten_tensors(model(1))]
    _, first_fec = recover(assemble(manifest, chunks, drop={0}), order=["fec", "peer_mean"], peers=peers)
    _, first_peer = recover(assemble(manifest, chunks, drop={0}), order=["peer_mean", "fec"], peers=peers)
    assert first_fec.filled["fec"] == 1 and first_fec.hash_verified
    assert first_peer.filled["peer_mean"] == 1 and not first_peer.hash_verified
    with pytest.raises(ValueError, match="unknown"):
        recover(assemble(manifest, chunks), order=["magic"])


def test_no_method_no_model() -> None:
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1)
    with pytest.raises(ModelRecoveryError) as err:
        recover(assemble(manifest, chunks, drop={3, 4}), order=["fec", "peer_mean", "fallback"])
    assert err.value.report.unfilled == [3, 4]
    with pytest.raises(ModelRecoveryError, match="manifest"):
        recover(ModelAssembler(1, 1))


# --------------------------------------------------------------------------- hostile and disordered chunks


def test_duplicates_reordered_stale_unknown_and_bad_crc_are_counted() -> None:
    t = model()
    manifest, chunks = encode_model(t, "fp32", 16, 1, 2)
    _, old = encode_model(model(5), "fp32", 16, 1, 1)
    _, newer = encode_model(model(5), "fp32", 16, 1, 3)
    _, other = encode_model(model(5), "fp32", 16, 7, 2)
    asm = ModelAssembler(1, 2)
    wire = [encode(c) for c in chunks]
    flipped = bytearray(wire[4])
    flipped[-1] ^= 0x40
    stream = [*wire[::-1], wire[0], wire[0], encode(old[0]), encode(newer[1]), encode(other[2]), bytes(flipped),
              b"\x00garbage", encode(manifest)]
    outcomes = [asm.add_bytes(b) for b in stream]
    assert outcomes[-1] == ChunkOutcome.accepted  # the manifest, after its chunks (buffered)
    assert outcomes[len(wire)] == ChunkOutcome.duplicate
    assert asm.counts["buffered"] == len(wire) and asm.counts["accepted"] == len(wire)
    assert asm.counts["duplicate"] == 2 and asm.counts["stale"] == 1 and asm.counts["newer"] == 1
    assert asm.counts["unknown_robot"] == 1 and asm.counts["crc_failure"] == 1 and asm.counts["malformed"] == 1
    out, report = recover(asm)
    assert report.hash_verified and report.counts["crc_failure"] == 1
    np.testing.assert_array_equal(flatten_tensors(out), flatten_tensors(t))


def test_out_of_range_bad_length_conflict_and_parity_flag() -> None:
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1, fec_k=4, fec_m=5)  # 17 data + 5 parity
    asm = assemble(manifest, chunks)
    assert asm.add_chunk(ModelChunk.make(1, 1, 22, b"x" * 16, True)) == ChunkOutcome.out_of_range
    assert asm.add_chunk(ModelChunk.make(1, 1, 3, b"x" * 16, True)) == ChunkOutcome.out_of_range
    assert asm.add_chunk(ModelChunk.make(1, 1, 17, b"x" * 16, False)) == ChunkOutcome.out_of_range
    assert asm.add_chunk(ModelChunk.make(1, 1, 16, b"x" * 16)) == ChunkOutcome.bad_length  # last chunk is 8 bytes
    assert asm.add_chunk(ModelChunk.make(1, 1, 2, b"x" * 16)) == ChunkOutcome.conflict
    assert 2 not in asm.data and asm.missing() == [2]  # neither copy is trusted
    assert asm.add_manifest(manifest) == ChunkOutcome.duplicate
    _, recovered = recover(asm)
    assert recovered.hash_verified and recovered.filled_by == {2: "fec"}  # rebuilt from the group's parity


def test_conflicting_copies_are_both_dropped_then_a_retransmission_is_taken() -> None:
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1)
    fake = ModelChunk.make(1, 1, 3, chunks[2].payload)  # chunk 2's bytes with a valid CRC for index 3
    asm = ModelAssembler(1, 1, max_buffered_bytes=64)
    assert [asm.add_chunk(c) for c in (chunks[3], fake, chunks[3])] == [
        ChunkOutcome.buffered, ChunkOutcome.conflict, ChunkOutcome.buffered]  # before the manifest: buffer freed
    assert asm.add_chunk(fake) == ChunkOutcome.conflict and asm._buffered_bytes == 0
    asm.add_manifest(manifest)
    for c in chunks:
        asm.add_chunk(c if c.chunk_index != 3 else fake)
    assert asm.add_chunk(chunks[3]) == ChunkOutcome.conflict and asm.missing() == [3]
    _, report = recover(asm, repair=lambda missing: [chunks[i] for i in missing])
    assert report.hash_verified and report.filled_by == {3: "retransmit"} and report.counts["conflict"] == 3


def test_a_repair_reply_that_conflicts_drops_the_held_chunk_too() -> None:
    """A conflict during recovery makes the held chunk lost as well: refilled (FEC here) or refused, never zeros."""
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1, fec_k=4, fec_m=6)
    asm = assemble(manifest, chunks, drop={0})
    forged = ModelChunk.make(1, 1, 1, chunks[2].payload)
    _, report = recover(asm, order=("retransmit", "fec"), repair=lambda missing: [forged])
    assert report.hash_verified and report.lost == 2 and report.filled_by == {0: "fec", 1: "fec"}
    asm = assemble(manifest, chunks[:manifest.chunk_count], drop={0})  # no parity: chunk 1 cannot come back
    with pytest.raises(ModelRecoveryError, match="2 of") as err:
        recover(asm, order=("retransmit", "fec"), repair=lambda missing: [forged])
    assert err.value.report.unfilled == [0, 1] and err.value.report.lost == 2


def test_blob_hash_covers_the_decoding_metadata() -> None:
    """Codec, every tensor's name, dtype and shape, and the int8 scales are hashed with the blob (docs/wire.md §3)."""
    m = ModelManifest(robot_id=2, model_version=1, codec="int8", tensors=[("w", (2, 3), "float32"),
                      ("b", (2,), "float32")], scales=[0.5, 0.25], total_bytes=8, chunk_size=4, chunk_count=2,
                      blob_hash=bytes(range(16)), fec_k=2, fec_m=3, source_time=1700000000.5)  # tests/test_wire.py
    blob = bytes(range(8))
    meta = (struct.pack("<BH", 2, 2) + b"\x01w\x07float32\x02" + struct.pack("<2I", 2, 3)
            + b"\x01b\x07float32\x01" + struct.pack("<I", 2) + struct.pack("<H2f", 2, 0.5, 0.25))
    want = hashlib.blake2b(meta + blob, digest_size=16).digest()
    assert blob_hash(m, blob) == want and want.hex() == "1a0125579d0b1d35ed2840ccec3b7c3e"
    docs = (Path(__file__).resolve().parent.parent / "docs" / "wire.md").read_text()
    assert want.hex() in docs and " ".join(f"{b:02x}" for b in meta) in docs
    variants = [
        {"scales": [0.5, 0.25000003]},
        {"tensors": [("v", (2, 3), "float32"), ("b", (2,), "float32")]},
        {"tensors": [("w", (2, 3), "float64"), ("b", (2,), "float32")]},
        {"tensors": [("w", (3, 2), "float32"), ("b", (2,), "float32")]},
        {"tensors": [("w", (6,), "float32"), ("b", (2,), "float32")]},
        {"tensors": [("b", (2,), "float32"), ("w", (2, 3), "float32")], "scales": [0.25, 0.5]},
        {"codec": "fp32", "scales": [], "total_bytes": 32, "chunk_count": 8},
    ]
    for change in variants:
        assert blob_hash(dataclasses.replace(m, **change), blob) != want, change
    assert blob_hash(dataclasses.replace(m, source_time=0.0, fec_k=0, fec_m=0, robot_id=9), blob) == want


def test_valid_crc_but_wrong_content_fails_the_hash() -> None:
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1)
    asm = ModelAssembler(1, 1, manifest)
    for c in chunks:
        payload = chunks[1].payload if c.chunk_index == 0 else c.payload  # chunk 0 replaced by a copy of chunk 1
        asm.add_chunk(ModelChunk.make(1, 1, c.chunk_index, payload))
    with pytest.raises(ModelRecoveryError, match="hash"):
        recover(asm)


def test_buffer_before_manifest_is_bounded() -> None:
    manifest, chunks = encode_model(model(), "fp32", 16, 1, 1)
    asm = ModelAssembler(1, 1, max_buffered_bytes=40)
    outcomes = [asm.add_chunk(c) for c in chunks[:4]]
    assert outcomes == [ChunkOutcome.buffered] * 2 + [ChunkOutcome.buffer_full] * 2
    asm.add_manifest(manifest)
    assert asm.missing() == list(range(2, manifest.chunk_count)) and not asm.complete
    with pytest.raises(ModelRecoveryError, match="manifest"):
        ModelAssembler(1, 1).missing()


def test_manifest_for_another_robot_or_conflicting() -> None:
    manifest, _ = encode_model(model(), "fp32", 16, 1, 1)
    other, _ = encode_model(model(1), "fp32", 16, 1, 1)
    asm = ModelAssembler(2, 1)
    assert asm.add_manifest(manifest) == ChunkOutcome.unknown_robot and asm.manifest is None
    asm = ModelAssembler(1, 1, manifest)
    assert asm.add_manifest(other) == ChunkOutcome.conflict and asm.manifest is manifest
    assert asm.add_bytes(encode(other)) == ChunkOutcome.conflict


F32_MAX = float(np.finfo(np.float32).max)


@pytest.mark.parametrize(("codec", "tensors", "some_bad"), [
    ("fp32", model(1), True),
    ("fp32", {"a": np.full(300, 3e38, np.float32), "b": np.ones(300, np.float32)}, True),  # top byte 0x7F: exact
    ("fp32", {"h": np.ones(400, np.float16), "f": np.ones(200, np.float32)}, True),  # a float16 tensor: exact
    ("fp16", {"h": np.ones(400, np.float16), "d": np.ones(300, np.float64)}, True),
    ("int8", model(2), False),  # no int8 byte times these scales leaves float32
    ("int8", {"big": np.array([0.995 * F32_MAX, -1.0] * 300, np.float32)}, True),  # 128 x scale: inf
    ("int8", {"h": np.array([65504, 1] * 300, np.float16), "f": np.ones(64, np.float32)}, True),  # -128: past fp16
])
def test_the_per_manifest_value_check_agrees_with_chunk_finite(codec: str, tensors: dict, some_bad: bool) -> None:
    """`chunk_value_check` (the receiver's per-chunk test) answers as `chunk_finite` for every payload: the sent
    chunks, random bit patterns (NaN, inf, huge values) and every int8 byte, -128 included."""
    manifest, chunks = encode_model(tensors, codec, 256, 1, 1)
    check = chunk_value_check(manifest)
    rng = np.random.default_rng(7)
    cases = [(c.chunk_index, c.payload) for c in chunks]
    for i in range(manifest.chunk_count):
        n = chunk_byte_length(manifest, i)
        cases += [(i, rng.integers(0, 256, n, dtype=np.uint8).tobytes()) for _ in range(20)]
        cases += [(i, bytes([b]) * n) for b in (0x7F, 0x80, 0xFF, 0x7C, 0xFC)]
    verdicts = [check(manifest, i, p) for i, p in cases]
    assert verdicts == [chunk_finite(manifest, i, p) for i, p in cases]
    assert all(verdicts[: len(chunks)]), "every chunk a sender makes is finite"
    assert all(verdicts) is not some_bad


def test_unflatten_and_rmse_helpers() -> None:
    t = model()
    manifest, _ = encode_model(t, "fp32", 16, 1, 1)
    back = unflatten(manifest, flatten_tensors(t, manifest))
    assert weight_rmse(back, t) == 0.0
    shifted = {n: v + 0.5 for n, v in t.items()}
    assert weight_rmse(shifted, t) == pytest.approx(0.5)
    assert weight_rmse(np.ones(4), np.zeros(4)) == 1.0
    with pytest.raises(ValueError):
        unflatten(manifest, np.zeros(3))
    with pytest.raises(ValueError):
        weight_rmse(np.ones(4), np.zeros(5))


# --------------------------------------------------------------------------- the CCQ network


@pytest.mark.parametrize(("codec", "chunks_expected", "max_wire_bytes"),
                         [("fp32", 537, 565_000), ("fp16", 269, 285_000), ("int8", 135, 150_000)])
def test_ccq_mlp_sizes(codec: str, chunks_expected: int, max_wire_bytes: int) -> None:
    t = model(0, MLP_SHAPES, scale=0.05)
    manifest, chunks = encode_model(t, codec, 1024, 1, 1)
    assert manifest.n_elements == 137_224 and manifest.chunk_count == chunks_expected
    on_wire = len(encode(manifest)) + sum(len(encode(c)) for c in chunks)
    assert on_wire <= max_wire_bytes
    rng = np.random.default_rng(1)
    lost = set(rng.choice(chunks_expected, chunks_expected // 5, replace=False).tolist())  # 20 % loss
    peers = [flatten_tensors(model(s, MLP_SHAPES, scale=0.05)) for s in (1, 2)]
    out, report = recover(assemble(manifest, chunks, drop=lost), peers=peers)
    assert report.filled["peer_mean"] == len(lost) == report.lost
    assert weight_rmse(out, t) < 0.05
