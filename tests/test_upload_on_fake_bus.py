"""robot.model_upload on the in-process FakeBus: the uploader goes through the `Bus` interface only (puts with
congestion and priority, a deferred queryable for repairs), so a robot's upload, its repairs and the AP's reassembly
run without Zenoh. The same paths over a real router: tests/test_model_transfer.py."""

from __future__ import annotations

import numpy as np

from common import wire
from common.config import load_config
from common.testing.fakebus import FakeNetwork
from edge.model_receiver import ModelReady, ModelReceiver
from robot.model_upload import ModelUploader


def _weights(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"w": rng.normal(0, 0.1, (40, 30)).astype(np.float32), "b": rng.normal(0, 0.1, 40).astype(np.float32)}


def _setup(mission: str):  # noqa: ANN202
    cfg = load_config(overrides=[f"mission={mission!r}", "robots=2", "model.codec='fp32'", "model.chunk_bytes=256"])
    net = FakeNetwork()
    ap, robot = net.bus(cfg, "ap"), net.bus(cfg, "robot", 1)
    return cfg, ap, robot


def test_an_upload_on_the_fake_bus_reaches_the_ap_whole() -> None:
    cfg, ap, robot = _setup("up1")
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.subscribe()
    uploader = ModelUploader(robot, 1, cfg.model)
    try:
        summary = uploader.upload(_weights(1), 7)
        assert summary["dropped"] == [] and not summary["manifest_dropped"] and not uploader.paced
        assert rx.is_complete(1, 7), "every chunk filed before upload returned"
        ready = ap.inbox.get_nowait()
        assert isinstance(ready, ModelReady) and (ready.robot_id, ready.version) == (1, 7)
        [model] = rx.poll()
        assert model.exact
        np.testing.assert_array_equal(model.tensors["w"], _weights(1)["w"])
        keys = [k for k, _ in robot.raw_puts]
        assert keys[0] == robot.keys.model_manifest(1, 7) and len(keys) == 1 + summary["chunks"]
    finally:
        uploader.close()


def test_repairs_are_answered_from_the_deferred_queryable() -> None:
    """The AP's repair query (a RepairRequest on the model's chunk keys) gets exactly the chunks it names, as the
    robot encoded them; a plain get of the manifest gets the manifest; a version it no longer holds, nothing."""
    cfg, ap, robot = _setup("up2")
    uploader = ModelUploader(robot, 1, cfg.model)
    uploader.serve_repairs()
    try:
        uploader.upload(_weights(2), 3)
        sent = dict(robot.raw_puts)
        req = wire.RepairRequest(robot_id=1, model_version=3, missing=np.array([0, 2, 5], dtype=np.uint16))
        replies = ap.query(ap.keys.model_chunk(1, 3, "*"), req, timeout=5.0)
        assert sorted(r.key for r in replies) == sorted(ap.keys.model_chunk(1, 3, i) for i in (0, 2, 5))
        assert all(wire.encode(r.message) == sent[r.key] for r in replies), "a repair is the chunk as first sent"
        [manifest] = ap.query(ap.keys.model_manifest(1, "*"), timeout=5.0)
        assert isinstance(manifest.message, wire.ModelManifest) and manifest.message.model_version == 3
        unknown = wire.RepairRequest(robot_id=1, model_version=2, missing=np.array([0], dtype=np.uint16))
        assert ap.query(ap.keys.model_chunk(1, 2, "*"), unknown, timeout=5.0) == []
        assert uploader.counters["repair_chunks"] == 3 and uploader.counters["repair_unknown"] == 1
    finally:
        uploader.close()
    assert ap.query(ap.keys.model_manifest(1, "*"), timeout=1.0) == [], "closed: the queryable is undeclared"


def test_a_kernel_shaped_link_with_a_bulk_link_sends_bigger_chunks_and_paces_to_the_whole_cell() -> None:
    """The chunk size is the upload's (the manifest says it): model.chunk_bytes on an emulated link, where a chunk is
    one message on the air and a status waits behind all of it; model.kernel_chunk_bytes where the kernel shapes the
    link and model transfers have a bulk link of their own (bjot up --netns), which carry less framing per byte. The
    AP rebuilds either exactly. With the bulk link a kernel cell's delay pace targets a longer queue, up to the whole
    cell."""
    weights = {"w": np.random.default_rng(5).normal(0, 0.1, (100, 130)).astype(np.float32)}  # 13 KB in int8
    cases = [(["links.wireless.kernel_kbps=2000"], 1024),
             (["links.wireless.kernel_kbps=2000", "zenoh.bulk_tos=32"], 4096),
             (["links.wireless.kernel_kbps=2000", "zenoh.bulk_tos=32", "model.kernel_chunk_bytes=0"], 1024),
             (["links.wireless.bandwidth_kbps=2000", "zenoh.bulk_tos=32"], 1024)]  # the emulator shapes: 1 KiB
    for i, (extra, want) in enumerate(cases):
        cfg = load_config(overrides=[f"mission='big{i}'", "robots=2", "model.codec='int8'", *extra])
        net = FakeNetwork()
        ap, robot = net.bus(cfg, "ap"), net.bus(cfg, "robot", 1)
        rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
        rx.subscribe()
        uploader = ModelUploader(robot, 1, cfg.model)
        try:
            summary = uploader.upload(weights, 1, wait=True, timeout=30.0)
            assert uploader.paced and summary["chunk_bytes"] == want, (extra, summary)
            assert summary["chunks"] == -(-13_000 // want)
            [model] = rx.poll()
            assert model.exact, extra
        finally:
            uploader.close()
    cell = ["robots=6", "links.wireless.kernel_kbps=166", "links.wireless.kernel_cell_kbps=1000"]
    shared = ModelUploader(FakeNetwork().bus(load_config(overrides=cell), "robot", 0), 0, load_config().model)
    bulk = ModelUploader(FakeNetwork().bus(load_config(overrides=[*cell, "zenoh.bulk_tos=32"]), "robot", 0), 0,
                         load_config().model)
    assert shared.delay_pacer is not None and bulk.delay_pacer is not None
    assert shared.delay_pacer.max_rate == 0.9 * 125_000 and bulk.delay_pacer.max_rate == 125_000
    assert shared.delay_pacer.target_s < bulk.delay_pacer.target_s
