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

from common.chunks import encode_model
from common.config import load_config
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
