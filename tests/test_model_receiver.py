"""edge.model_receiver without Zenoh: chunks filed by the subscription's handler, concurrently with the role thread.

The receiver files manifests and chunks on the transport's callback thread (`Bus.subscribe` with a handler) and
announces a complete model with a `ModelReady` in the inbox; the role thread polls and finishes models. Here the
in-process `FakeBus` calls the handler in the publisher's thread, so several publishing threads stand for
Zenoh's callback threads. The same paths over a real router: tests/test_model_transfer.py.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np

from common import wire
from common.chunks import encode_model
from common.config import load_config
from common.keys import Keys
from common.testing.fakebus import FakeBus, FakeNetwork
from edge.model_receiver import ModelReady, ModelReceiver, ReceivedModel


def _weights(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"w": rng.normal(0, 0.1, (40, 30)).astype(np.float32), "b": rng.normal(0, 0.1, 40).astype(np.float32)}


def _publish(bus: FakeBus, robot: int, version: int, seed: int) -> None:
    manifest, chunks = encode_model(_weights(seed), "fp32", 256, robot, version)
    bus.publish(bus.keys.model_manifest(robot, version), manifest)
    for c in chunks:
        bus.publish(bus.keys.model_chunk(robot, version, c.chunk_index), c)


def test_chunks_go_to_the_handler_not_the_inbox_and_a_complete_model_is_announced_once() -> None:
    cfg = load_config(overrides=["mission='rx1'", "robots=2"])
    net = FakeNetwork()
    ap, robot = net.bus(cfg, "ap"), net.bus(cfg, "robot", 1)
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.subscribe()
    _publish(robot, 1, 5, seed=1)
    assert rx.is_complete(1, 5), "filed before publish returned, without the role thread"
    ready = ap.inbox.get_nowait()
    assert isinstance(ready, ModelReady) and (ready.robot_id, ready.version) == (1, 5)
    assert ap.inbox.empty(), "no chunk, no manifest and no second notice in the inbox"
    robot.publish(robot.keys.model_chunk(1, 5, 0), encode_model(_weights(1), "fp32", 256, 1, 5)[1][0])
    assert ap.inbox.empty() and rx.counts["late"] == 0, "a duplicate of an open, complete model: no notice"
    assert rx.handle(ready)  # the role loop's handle takes the notice; poll finishes the model
    [model] = rx.poll()
    assert model.exact and model.report["lost"] == 0


def test_filing_from_many_threads_while_the_role_thread_polls() -> None:
    """Four 'callback threads' file 4 robots x 6 versions while the role thread polls: every model is rebuilt
    exactly, once, and the counts add up (the receiver's lock keeps filing and finishing apart)."""
    cfg = load_config(overrides=["mission='rx2'", "robots=4"])
    net = FakeNetwork()
    ap = net.bus(cfg, "ap")
    robots = [net.bus(cfg, "robot", r) for r in range(4)]
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.subscribe()
    versions = range(1, 7)
    done = threading.Event()

    def upload(r: int) -> None:
        for v in versions:
            _publish(robots[r], r, v, seed=10 * r + v)
            while not done.is_set() and (r, v) in rx.open_models:  # the next version would supersede this one
                time.sleep(0.001)

    threads = [threading.Thread(target=upload, args=(r,)) for r in range(4)]
    for t in threads:
        t.start()
    finished: list[ReceivedModel] = []
    deadline = time.monotonic() + 60
    while len(finished) < 4 * len(versions) and time.monotonic() < deadline:
        try:
            rx.handle(ap.inbox.get(timeout=0.01))
        except queue.Empty:
            pass
        finished += rx.poll()
    done.set()
    for t in threads:
        t.join(10)
    assert sorted((m.robot_id, m.version) for m in finished) == [(r, v) for r in range(4) for v in versions]
    assert all(m.exact for m in finished) and not rx.failures and not rx.open_models
    assert all(np.array_equal(m.tensors["w"], _weights(10 * m.robot_id + m.version)["w"]) for m in finished)
    assert rx.counts["models"] == rx.counts["models_exact"] == 24
    assert sum(m.report["counts"]["accepted"] for m in finished) == sum(m.report["chunks"] for m in finished)


def test_a_chunk_is_filed_only_under_the_key_that_names_it() -> None:
    """The per-chunk key check (the open model's key tail, then the index) takes exactly the keys that name the
    chunk's robot, version and index: a key that only ends in the same digits, names another index, robot or
    version, or spells the index another way is a key_mismatch and the chunk is not filed."""
    cfg = load_config(overrides=["mission='rx3'", "robots=2"])
    net = FakeNetwork()
    ap = net.bus(cfg, "ap")
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    manifest, chunks = encode_model(_weights(3), "fp32", 256, 1, 7)
    rx._file(ap.keys.model_manifest(1, 7), manifest)
    chunk = chunks[1]
    right = ap.keys.model_chunk(1, 7, 1)
    for key in (ap.keys.model_chunk(1, 7, 21), ap.keys.model_chunk(1, 7, 11), ap.keys.model_chunk(1, 7, 2),
                ap.keys.model_chunk(0, 7, 1), ap.keys.model_chunk(1, 17, 1), ap.keys.model_chunk(1, 77, 1),
                right[:-1] + "01", right.replace("/model/", "/models/"), "1"):
        rx._file(key, chunk)
    assert rx.counts["key_mismatch"] == 9
    assert not rx._slots[(1, 7)].assembler.data, "no chunk was filed"
    rx._file(right, chunk)
    assert list(rx._slots[(1, 7)].assembler.data) == [1] and rx.counts["key_mismatch"] == 9


# --------------------------------------------------------------------------- the fast path: chunks filed from bytes


def _deliver(rx: ModelReceiver, key: str, data: bytes, fast: bool) -> None:
    """What ZenohBus's callback does with a sample: the fast path first (when on), else decode, count and file."""
    if fast and rx._file_bytes(key, data):
        return
    meter = rx.bus.meter
    try:
        msg = wire.decode(data)
    except wire.ChunkCrcError as e:
        meter.count_malformed("model_chunk", len(data))
        msg = e
    except wire.WireError:
        meter.count_malformed("model_chunk", len(data))
        return
    else:
        meter.count_received(msg.TYPE_NAME, len(data))
    rx._file(key, msg)


def _state(rx: ModelReceiver) -> tuple:
    slots = {k: (dict(s.assembler.data), dict(s.assembler.counts), s.assembler.complete, dict(s.assembler.parity))
             for k, s in rx._slots.items()}  # .data: chunks the fast path holds unchecked are checked first
    return dict(rx.counts), slots, rx.bus.meter.snapshot()["recv"]


def _nan(chunk: wire.ModelChunk) -> wire.ModelChunk:
    payload = bytearray(chunk.payload)
    payload[3] |= 0x7F  # the first fp32 weight's exponent all ones: NaN or inf, with a valid CRC below
    payload[2] |= 0x80
    return wire.ModelChunk.make(chunk.robot_id, chunk.model_version, chunk.chunk_index, bytes(payload))


def test_the_fast_path_files_exactly_what_decoding_would() -> None:
    """A chunk's bytes with each byte of its head changed (to a spread of values), cut short or extended, its
    payload changed, on other keys, as another kind (parity), with NaN weights and a valid CRC, or twice: filed
    from its bytes (the fast path, then the general path for what it declines) the receiver ends in the same
    state as when every message is decoded first: the same counts, chunks held, parity and received bytes."""
    cfg = load_config(overrides=["mission='rx4'", "robots=2", "model.codec='fp32'"])
    manifest, chunks = encode_model(_weights(4), "fp32", 64, 1, 3, fec_k=4, fec_m=5)
    keys = Keys("rx4")
    data = wire.encode(chunks[5])
    variants = [(keys.model_chunk(1, 3, 5), data[:n]) for n in range(len(data))]
    variants += [(keys.model_chunk(1, 3, 5), data + b"\x00")]
    for pos in range(24):
        for value in (0x00, 0x01, 0x05, 0xC2, 0xC3, 0xC4, 0xC5, 0xCD, 0xCE, 0xFF, data[pos] ^ 0x01):
            variants.append((keys.model_chunk(1, 3, 5), data[:pos] + bytes([value]) + data[pos + 1:]))
    for key in (keys.model_chunk(1, 3, 6), keys.model_chunk(0, 3, 5), keys.model_chunk(1, 4, 5),
                "x" + keys.model_chunk(1, 3, 5)):
        variants.append((key, data))
    last = chunks[manifest.chunk_count - 1]
    parity = chunks[manifest.chunk_count]
    variants += [(keys.model_chunk(1, 3, last.chunk_index), wire.encode(last)),
                 (keys.model_chunk(1, 3, parity.chunk_index), wire.encode(parity)),
                 (keys.model_chunk(1, 3, 5), wire.encode(_nan(chunks[5]))),
                 (keys.model_chunk(1, 3, 5), wire.encode(wire.ModelChunk.make(1, 3, 5, chunks[6].payload)))]
    for key, message in variants:
        states = []
        for fast in (True, False):
            rx = ModelReceiver(FakeNetwork().bus(cfg, "ap"), cfg.model, settle_s=60.0)
            rx._file(keys.model_manifest(1, 3), manifest)
            for k, m in ((key, message), (key, message), (keys.model_chunk(1, 3, 5), data)):  # twice, then the real one
                _deliver(rx, k, m, fast)
            states.append(_state(rx))
        assert states[0] == states[1], (key, message.hex())


def test_a_nan_chunk_filed_from_its_bytes_is_dropped_when_the_model_is_finished() -> None:
    """The fast path checks weights at once when the model is finished: a CRC-valid chunk with a NaN weight is
    then counted bad_value (not accepted), lost and filled (here by the fallback), as when it is decoded first."""
    cfg = load_config(overrides=["mission='rx5'", "robots=2", "model.codec='fp32'", "model.recovery=['fallback']"])
    manifest, chunks = encode_model(_weights(5), "fp32", 256, 1, 2)
    keys = Keys("rx5")
    reports = []
    for fast in (True, False):
        rx = ModelReceiver(FakeNetwork().bus(cfg, "ap"), cfg.model, initial=_weights(6), settle_s=0.0)
        _deliver(rx, keys.model_manifest(1, 2), wire.encode(manifest), fast)
        for c in chunks:
            _deliver(rx, keys.model_chunk(1, 2, c.chunk_index), wire.encode(_nan(c) if c.chunk_index == 2 else c), fast)
        # Filed from bytes, every chunk is in: the model is finished at once, and its weights checked then.
        # Decoded first, the NaN chunk was never kept: the model settles (at once here) with chunk 2 missing.
        assert rx.is_complete(1, 2) == fast
        [model] = rx.poll()
        reports.append({k: v for k, v in model.report.items() if k != "repair"})  # "repair" holds arrival times
        assert np.array_equal(model.flat[128:192], _weights(6)["w"].reshape(-1)[128:192].astype(np.float64))
    assert reports[0] == reports[1]
    assert reports[0]["lost"] == 1 and reports[0]["filled"]["fallback"] == 1 and not reports[0]["hash_verified"]
    assert reports[0]["counts"]["bad_value"] == 1 and reports[0]["counts"]["accepted"] == manifest.chunk_count - 1


def test_models_rebuilt_one_after_another_hold_nothing_of_the_last() -> None:
    """Models of the same size rebuilt one after another, filed from their bytes: a model rebuilt exactly is
    the one sent; one with a chunk lost has that range filled by the fallback, not bytes of the model before."""
    cfg = load_config(overrides=["mission='rx6'", "robots=2", "model.codec='fp32'", "model.recovery=['fallback']"])
    keys = Keys("rx6")
    ap = FakeNetwork().bus(cfg, "ap")
    rx = ModelReceiver(ap, cfg.model, initial=_weights(0), settle_s=0.0)
    for version, seed in ((1, 11), (2, 12), (3, 13)):
        manifest, chunks = encode_model(_weights(seed), "fp32", 256, 1, version)
        _deliver(rx, keys.model_manifest(1, version), wire.encode(manifest), True)
        for c in chunks:
            if version != 2 or c.chunk_index != 1:  # v2 loses chunk 1
                _deliver(rx, keys.model_chunk(1, version, c.chunk_index), wire.encode(c), True)
        [model] = rx.poll()
        sent = np.concatenate([_weights(seed)[n].reshape(-1) for n in ("w", "b")]).astype(np.float64)
        if version == 2:  # filled from the last model held (v1), never from the buffer's old bytes
            assert model.report["filled"]["fallback"] == 1
            v1 = np.concatenate([_weights(11)[n].reshape(-1) for n in ("w", "b")]).astype(np.float64)
            assert np.array_equal(model.flat[64:128], v1[64:128])
            assert np.array_equal(np.delete(model.flat, range(64, 128)), np.delete(sent, range(64, 128)))
        else:
            assert model.exact and np.array_equal(model.flat, sent)


def test_a_version_superseded_before_it_was_complete_is_dropped_not_filled() -> None:
    """A robot that starts a newer upload stops sending (and repairing) the older one: rebuilt, the older one would
    be mostly fallback, taken for the robot's model. It is dropped, and the newer one is the robot's model."""
    cfg = load_config(overrides=["mission='sup1'", "robots=3"])
    net = FakeNetwork()
    ap, robot = net.bus(cfg, "ap"), net.bus(cfg, "robot", 1)
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.subscribe()
    manifest, chunks = encode_model(_weights(1), "fp32", 256, 1, 7)
    robot.publish(robot.keys.model_manifest(1, 7), manifest)
    for c in chunks[: len(chunks) // 3]:  # a third of v7, then v8 whole
        robot.publish(robot.keys.model_chunk(1, 7, c.chunk_index), c)
    _publish(robot, 1, 8, seed=2)
    models = rx.poll(now=1e9)
    assert [(m.robot_id, m.version, m.exact) for m in models] == [(1, 8, True)]
    assert rx.counts["superseded"] == 1 and rx.held(1).version == 8
