"""Issue 24, a bounded, checked model path: forged manifests and models, written from docs/wire.md §2.7-2.8 with
plain msgpack where the forgery is in the framing, reach a real ModelReceiver over the in-process fake bus with
the CCQ network as its reference (what an AP is given). A manifest declaring 4 GB, or tensors that are not the CCQ
network's, opens nothing (no allocation, no KeyError); a version far ahead of the clock cannot make the robot's
real uploads stale; a model with absurd weights and a valid hash is quarantined, never held for peer means or
fallbacks, and never handed on to joint training."""

from __future__ import annotations

import struct
import time
import zlib

import msgpack
import numpy as np
import pytest

from common import wire
from common.chunks import encode_model
from common.config import load_config
from common.testing.fakebus import FakeNetwork
from edge.ap import initial_model
from edge.model_checks import MAX_MODEL_BYTES, check_model_message, check_weights, weight_limit
from edge.model_receiver import ModelReceiver

CFG = load_config(overrides=["mission='mc1'", "robots=3"])
REFERENCE = initial_model(CFG)


def manifest_bytes(rid: int, ver: int, tensors: list[tuple[str, str, list[int]]], total: int, chunk: int) -> bytes:
    """docs/wire.md §2.7, fp32 (codec 0), no FEC: [1, 7, robot, version, codec, tensors, scales, total_bytes,
    chunk_size, chunk_count, blob_hash, fec_k, fec_m, source_time]."""
    specs = [[n, d, struct.pack(f"<{len(s)}I", *s)] for n, d, s in tensors]
    return msgpack.packb([1, 7, rid, ver, 0, specs, b"", total, chunk, -(-total // chunk), bytes(16), 0, 0,
                          time.time(), b""], use_bin_type=True)


def chunk_bytes(rid: int, ver: int, index: int, payload: bytes) -> bytes:
    """docs/wire.md §2.8: the CRC over the little-endian ids and the payload."""
    crc = zlib.crc32(struct.pack("<HIHB", rid, ver, index, 0) + payload)
    return msgpack.packb([1, 8, rid, ver, index, False, crc, payload], use_bin_type=True)


@pytest.fixture
def setup():  # noqa: ANN201
    assert REFERENCE is not None, "the CCQ checkpoint ships with the repository"
    net = FakeNetwork()
    ap, attacker = net.bus(CFG, "ap"), net.bus(CFG, "robot", 2)
    rx = ModelReceiver(ap, CFG.model, initial=REFERENCE, settle_s=0.0)
    rx.subscribe()
    return rx, attacker


def put(bus, key: str, data: bytes) -> None:  # noqa: ANN001
    bus.publish(key, wire.decode(data))


def test_a_manifest_declaring_4_gb_opens_nothing(setup) -> None:  # noqa: ANN001
    rx, attacker = setup
    ver = int(time.time())
    total = 65_535 * 61_440  # 4.0 GB: about the most the wire allows (65,536 chunks of 60 KiB)
    shape = [total // 4]
    put(attacker, attacker.keys.model_manifest(2, ver), manifest_bytes(2, ver, [("w", "float32", shape)],
                                                                          total, 61_440))
    assert rx.open_models == [] and rx.counts["tensors_mismatch"] == 1
    # without a reference network (an A* mission's AP) the hard cap holds
    assert check_model_message(wire.decode(manifest_bytes(2, ver, [("w", "float32", shape)], total, 61_440)),
                               None) == "too_large"
    assert MAX_MODEL_BYTES < total


def test_tensors_that_are_not_the_ccq_networks_are_refused_not_a_key_error(setup) -> None:  # noqa: ANN001
    rx, attacker = setup
    ver = int(time.time())
    put(attacker, attacker.keys.model_manifest(2, ver), manifest_bytes(2, ver, [("w", "float32", [2, 3])], 24, 24))
    put(attacker, attacker.keys.model_chunk(2, ver, 0), chunk_bytes(2, ver, 0, bytes(24)))
    assert rx.counts["tensors_mismatch"] == 1
    rx.poll(time.monotonic() + 10)  # the chunk opened a slot with no manifest: it fails cleanly, no KeyError
    # right names, one shape wrong
    shapes = [(n, "float32", list(t.shape)) for n, t in REFERENCE.items()]
    shapes[0] = (shapes[0][0], "float32", [shapes[0][2][0] + 1, *shapes[0][2][1:]])
    total = sum(int(np.prod(s)) for _, _, s in shapes) * 4
    put(attacker, attacker.keys.model_manifest(2, ver + 1), manifest_bytes(2, ver + 1, shapes, total, 1024))
    assert rx.counts["shape_mismatch"] == 1


def test_a_version_far_ahead_cannot_make_the_real_uploads_stale(setup) -> None:  # noqa: ANN001
    rx, attacker = setup
    put(attacker, attacker.keys.model_chunk(2, 2**32 - 1, 0), chunk_bytes(2, 2**32 - 1, 0, bytes(4)))
    assert rx.counts["version_ahead"] == 1 and rx.open_models == []
    real = {k: v.copy() for k, v in REFERENCE.items()}
    ver = int(time.time())
    manifest, chunks = encode_model(real, "int8", 1024, 2, ver)
    attacker.publish(attacker.keys.model_manifest(2, ver), manifest)
    for c in chunks:
        attacker.publish(attacker.keys.model_chunk(2, ver, c.chunk_index), c)
    [model] = rx.poll()
    assert model.version == ver and model.exact and rx.counts["stale"] == 0


def test_a_model_of_absurd_weights_with_a_valid_hash_is_quarantined(setup) -> None:  # noqa: ANN001
    rx, attacker = setup
    ver = int(time.time())
    forged = {k: np.full_like(v, 3.0) for k, v in REFERENCE.items()}  # the poisoned model
    manifest, chunks = encode_model(forged, "fp32", 1024, 2, ver)
    attacker.publish(attacker.keys.model_manifest(2, ver), manifest)
    for c in chunks:
        attacker.publish(attacker.keys.model_chunk(2, ver, c.chunk_index), c)
    assert rx.poll() == []  # not rebuilt: nothing for the AP's joint training
    assert rx.held(2) is None and rx.peers(0) == []  # nor a peer mean or a fallback from it
    [failure] = rx.failures
    assert failure["error"].startswith("quarantined: tensor") and failure["robot"] == 2
    # the robot's genuine fine-tuned model (small moves around the reference), numbered below the forgery (it
    # was made first): kept, not "stale"
    rng = np.random.default_rng(1)
    tuned = {k: (v + rng.normal(0, 0.01, v.shape)).astype(np.float32) for k, v in REFERENCE.items()}
    manifest, chunks = encode_model(tuned, "fp32", 1024, 2, ver - 1)
    attacker.publish(attacker.keys.model_manifest(2, ver - 1), manifest)
    for c in chunks:
        attacker.publish(attacker.keys.model_chunk(2, ver - 1, c.chunk_index), c)
    [model] = rx.poll()
    assert model.exact and model.version == ver - 1 and rx.counts["stale"] == 0


def test_weight_checks_in_numbers() -> None:
    assert all(weight_limit(v) < 3.0 for v in REFERENCE.values())
    assert check_weights(REFERENCE, REFERENCE) is None
    bad = dict(REFERENCE)
    name = next(iter(bad))
    bad[name] = bad[name].copy()
    bad[name].flat[0] = np.inf
    assert "non-finite" in check_weights(bad, REFERENCE)
    assert "non-finite" in check_weights(bad, None)  # no reference: finiteness still holds


def test_a_finishing_that_blocks_does_not_stall_the_loop() -> None:
    """A model whose finishing waits on a query the robot never answers: the AP's loop waits at most the bound
    per tick and goes on; the result comes with a later tick, on the loop's thread."""
    import threading

    from edge.model_checks import OffLoop

    release = threading.Event()
    calls = []

    def blocking() -> list[str]:
        calls.append(1)
        release.wait(30)
        return ["model"]

    off = OffLoop("test")
    t0 = time.monotonic()
    assert off.take(blocking, wait_s=0.05) is None
    assert off.take(blocking, wait_s=0.05) is None  # still the first call: no second one started
    assert time.monotonic() - t0 < 5 and off.stalls == 2 and len(calls) == 1
    release.set()
    assert off.take(blocking, wait_s=30) == ["model"]
    with pytest.raises(ZeroDivisionError):  # an error in the call comes back to the caller's thread
        off.take(lambda: 1 / 0, wait_s=30)
