"""robot.model_upload on the in-process FakeBus: the uploader goes through the `Bus` interface only (puts with
congestion and priority, a deferred queryable for repairs), so a robot's upload, its repairs and the AP's reassembly
run without Zenoh. The same paths over a real router: tests/test_model_transfer.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from common import wire
from common.config import LinkProfile, LossConfig, load_config
from common.meter import ByteMeter, merge
from common.netem import LinkEmulator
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


def test_chunks_and_manifests_dropped_and_resent_are_counted_by_type_exactly() -> None:
    """On a lossy radio (a real LinkEmulator, Bernoulli 30 %), the AP asks again for every chunk it lacks and for the
    manifest until it holds them: the meter's per-link, per-type counts (report.json bytes.by_link_type) and the
    robot's own (robots[].model_radio) agree, chunk by chunk, and benchmarks/radio_report.py reads them back as
    chunks re-sent and dropped, apart from the manifests re-sent."""
    spec = importlib.util.spec_from_file_location(
        "radio_report", Path(__file__).resolve().parents[1] / "benchmarks" / "radio_report.py")
    assert spec is not None and spec.loader is not None
    rr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rr)

    cfg, ap, robot = _setup("up4")
    uploader = ModelUploader(robot, 1, cfg.model)
    meter = ByteMeter("robot/1")
    robot._links[uploader.link] = LinkEmulator(LinkProfile(loss=LossConfig(p=0.3)), seed=11, name="wireless",
                                               meter=meter)
    uploader.serve_repairs()
    try:
        summary = uploader.upload(_weights(4), 4)
        assert not uploader.paced
        missing = set(summary["dropped"])
        asked, manifest_asks, manifests, distinct = 0, 0, 0, set()
        for _ in range(50):  # each round: ask for what has not come yet (at 30 % loss, 50 rounds are plenty)
            if not missing and manifests:
                break
            if missing:
                req = wire.RepairRequest(robot_id=1, model_version=4,
                                         missing=np.array(sorted(missing), dtype=np.uint16))
                asked += len(missing)
                distinct |= missing
                for r in ap.query(ap.keys.model_chunk(1, 4, "*"), req, timeout=5.0):
                    missing.discard(r.message.chunk_index)
            if not manifests:
                manifest_asks += 1
                manifests += len(ap.query(ap.keys.model_manifest(1, 4), timeout=5.0))
        assert not missing and manifests == 1
        assert summary["dropped"], "at 30 % loss some first copies were lost (seeded)"
    finally:
        uploader.close()
    c = uploader.counters
    assert c["sent_model_chunk"] == summary["chunks"] + summary["parity_chunks"]
    assert c["sent_model_chunk_dropped"] == len(summary["dropped"])
    assert c["resent_model_chunk"] == asked, "every chunk asked for was re-sent once per ask"
    assert c["resent_model_manifest"] == manifest_asks
    assert c["resent_model_chunk_after_delivered"] == 0, "only chunks whose last copy was lost were asked for"
    assert c["resent_model_chunk_again"] == asked - len(distinct) == c["resent_model_chunk_dropped"]
    per_type = merge([meter.snapshot()])["by_link_type"]["wireless"]
    chunk, manifest = per_type["model_chunk"], per_type["model_manifest"]
    assert chunk["messages_retransmitted"] == c["resent_model_chunk"]
    assert chunk["messages_dropped"] == c["sent_model_chunk_dropped"] + c["resent_model_chunk_dropped"]
    assert manifest["messages_retransmitted"] == manifest_asks
    assert manifest["messages_dropped"] == c["sent_model_manifest_dropped"] + c["resent_model_manifest_dropped"]
    # every dropped chunk copy was re-sent once and nothing else: re-sent == dropped exactly
    assert chunk["messages_retransmitted"] == chunk["messages_dropped"]
    report = {"bytes": merge([meter.snapshot()]), "robots": [{"id": 1, "model_radio": dict(c)}]}
    counts = rr.resent_counts(report)
    assert counts["counted"] == "messages"
    assert (counts["chunks_dropped"], counts["chunks_resent"]) == (chunk["messages_dropped"], asked)
    assert counts["resent_over_dropped"] == 1.0 and counts["manifests_resent"] == manifest_asks
    assert counts["robots_counted"]["resent"] == asked
    assert counts["robots_counted"]["dropped"] == counts["chunks_dropped"]


def test_a_chunk_asked_for_though_the_radio_delivered_it_is_counted_apart() -> None:
    """A chunk the link delivered and the AP still asked for (late, not lost) is re-sent and counted as such:
    resent_model_chunk_after_delivered, and resent_model_chunk_again for the second ask of the same chunk."""
    cfg, ap, robot = _setup("up5")
    uploader = ModelUploader(robot, 1, cfg.model)
    uploader.serve_repairs()
    try:
        summary = uploader.upload(_weights(5), 5)
        assert summary["dropped"] == []
        req = wire.RepairRequest(robot_id=1, model_version=5, missing=np.array([0], dtype=np.uint16))
        for _ in range(2):
            assert len(ap.query(ap.keys.model_chunk(1, 5, "*"), req, timeout=5.0)) == 1
    finally:
        uploader.close()
    c = uploader.counters
    assert c["resent_model_chunk"] == 2 and c["resent_model_chunk_after_delivered"] == 2
    assert c["resent_model_chunk_again"] == 1
    assert c["sent_model_chunk_dropped"] == 0 and c["resent_model_chunk_dropped"] == 0
