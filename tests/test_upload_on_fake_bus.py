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
