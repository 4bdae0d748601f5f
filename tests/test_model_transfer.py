"""Model upload, reassembly and recovery over a real Zenoh router (robot/model_upload.py, edge/model_receiver.py).

A router in Zenoh's router mode runs in this process on a free 127.0.0.1 port (multicast scouting off);
each test opens a robot-role and an AP-role `ZenohBus` on it, with its own mission id so tests never
hear each other. Loss comes from the robot's link emulator (seeded: the pattern depends on the message
order only), or, where a test needs an exact pattern, from a wrapper that drops chosen chunks.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import wire
from common.chunks import chunk_weight_range, encode_model, flatten_tensors
from common.config import MissionConfig, load_config
from common.meter import merge
from common.netem import LinkEmulator, Verdict
from common.run_folder import load_original, save_original
from common.transport import ZenohBus
from common.zenoh_cli import ZenohOptions
from edge.model_receiver import ModelReady, ModelReceiver, ReceivedModel
from robot.model_upload import ModelUploader

pytestmark = pytest.mark.integration

SETTLE_S = 1.0  # quiet time before repair: long enough that a loaded CI box never pauses that long


def _tensors(seed: int, hidden: int = 48) -> dict[str, np.ndarray]:
    """A small MLP's weights (~5k parameters: 5 KiB chunks of 1 KiB in int8, 20 in fp32)."""
    rng = np.random.default_rng(seed)
    return {
        "fc1.weight": rng.normal(0, 0.3, (hidden, 13)).astype(np.float32),
        "fc1.bias": rng.normal(0, 0.1, hidden).astype(np.float32),
        "fc2.weight": rng.normal(0, 0.2, (hidden, hidden)).astype(np.float32),
        "fc2.bias": rng.normal(0, 0.1, hidden).astype(np.float32),
        "out.weight": rng.normal(0, 0.2, (8, hidden)).astype(np.float32),
        "out.bias": rng.normal(0, 0.1, 8).astype(np.float32),
    }


@contextmanager
def buses(endpoint: str, *overrides: str) -> Iterator[tuple[MissionConfig, ZenohBus, ZenohBus]]:
    mission = f"t{uuid.uuid4().hex[:10]}"
    cfg = load_config(overrides=[f"mission={mission!r}", "robots=3", *overrides])
    opts = ZenohOptions(connect=[endpoint])
    robot, ap = ZenohBus(cfg, "robot", 0, opts), None
    try:
        ap = ZenohBus(cfg, "ap", 0, opts)
        yield cfg, robot, ap
    finally:
        robot.close()
        if ap is not None:
            ap.close()


def _receiver(cfg: MissionConfig, ap: ZenohBus, robot: ZenohBus, settle_s: float = SETTLE_S,
              **kw: object) -> ModelReceiver:
    """A subscribed receiver, returned once the robot's puts are known to reach it."""
    rx = ModelReceiver(ap, cfg.model, settle_s=settle_s, **kw)  # type: ignore[arg-type]
    rx.subscribe()
    # Declared after the model subscriber on the same session, so once it hears the probe, so does that one.
    heard: queue.Queue[bytes] = queue.Queue()
    probe = f"{ap.keys.root}/probe"
    sub = ap.session.declare_subscriber(probe, lambda s: heard.put(s.payload.to_bytes()))
    deadline = time.monotonic() + 10
    while heard.empty():
        assert time.monotonic() < deadline, "the AP never heard the robot through the router"
        robot.session.put(probe, b"x")
        time.sleep(0.02)
    sub.undeclare()
    return rx


def _pump(rx: ModelReceiver, ap: ZenohBus, until: Callable[[list[ReceivedModel]], bool], timeout: float = 15.0,
          peers_of: Callable[[int], list[np.ndarray]] | None = None) -> list[ReceivedModel]:
    """Run the AP's loop (inbox -> handle: ModelReady notices, then poll) until `until(finished)` or the timeout."""
    done: list[ReceivedModel] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            item = ap.inbox.get(timeout=0.02)
        except queue.Empty:
            item = None
        if item is not None:
            assert rx.handle(item), f"unexpected message in the inbox: {item}"
        done += rx.poll(peers_of=peers_of)
        if until(done):
            return done
    return done


def _find(tree: object, name: str) -> int:
    """Sum of the message counts under every `name` key of a meter snapshot."""
    if isinstance(tree, dict):
        total = 0
        for k, v in tree.items():
            if k == name:
                total += _messages(v)
            else:
                total += _find(v, name)
        return total
    return 0


def _messages(v: object) -> int:
    if isinstance(v, dict):
        if "messages" in v and isinstance(v["messages"], int):
            return v["messages"]
        return sum(_messages(x) for x in v.values())
    return 0


def _intercept(emu: LinkEmulator, submit_one: Callable[..., Verdict]) -> None:
    """Send every message through `submit_one` (a test's loss or damage), the uploader's chunk bursts too."""

    def submit_all(payloads: list[bytes], deliver: Callable[[Any, bytes], object], msg_type: str, *,
                   tags: list[Any] | None = None, retransmit: bool = False) -> list[Verdict]:
        tags = list(range(len(payloads))) if tags is None else tags
        return [submit_one(p, partial(deliver, t), msg_type, retransmit=retransmit)
                for t, p in zip(tags, payloads, strict=True)]

    emu.submit = submit_one  # type: ignore[method-assign]
    emu.submit_all = submit_all  # type: ignore[method-assign]

def _lose_first_manifests(emu: LinkEmulator) -> None:
    """The link loses every manifest's first copy (its re-sends pass) and emulates everything else as it would."""
    submit = emu.submit

    def no_manifest(payload: bytes, deliver: Callable[[bytes], object], msg_type: str, *,
                    retransmit: bool = False) -> Verdict:
        if msg_type == "model_manifest" and not retransmit:
            return Verdict.LOSS
        return submit(payload, deliver, msg_type, retransmit=retransmit)

    _intercept(emu, no_manifest)



def _drop_chunks(bus: ZenohBus, link: str, drop: Callable[[wire.ModelChunk], bool]) -> None:
    """Make the robot's link lose exactly the first copy of each chunk `drop` picks (repairs pass)."""
    emu = bus.emulator(link)
    submit = emu.submit
    seen: set[tuple[int, int]] = set()

    def lossy(payload: bytes, deliver: Callable[[bytes], object], msg_type: str, *, retransmit: bool = False
              ) -> Verdict:
        if msg_type == "model_chunk" and not retransmit:
            chunk = wire.decode(payload, wire.ModelChunk)
            ident = (chunk.model_version, chunk.chunk_index)
            if ident not in seen and drop(chunk):
                seen.add(ident)
                return Verdict.LOSS
        return submit(payload, deliver, msg_type, retransmit=retransmit)

    _intercept(emu, lossy)


def test_chunks_are_filed_on_zenohs_thread_and_the_inbox_gets_one_notice(endpoint: str) -> None:
    with buses(endpoint, "model.codec='fp32'") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot)
        up = ModelUploader(robot, 0, cfg.model)
        up.upload(_tensors(5), 1)
        ready = ap.inbox.get(timeout=15)
        assert isinstance(ready, ModelReady) and (ready.robot_id, ready.version) == (0, 1)
        assert rx.is_complete(0, 1), "every chunk filed before the role thread did anything"
        assert ap.inbox.empty(), "no manifest or chunk goes through the inbox"
        [model] = rx.poll()
        assert model.exact
        rx_bytes = merge([ap.meter.snapshot()])["by_type"]["model_chunk"]
        assert rx_bytes["received_messages"] == model.report["chunks"], "received chunks are still counted"
        up.close()


def test_lossless_upload_arrives_exactly(endpoint: str, tmp_path: Path) -> None:
    with buses(endpoint, "model.codec='fp32'") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot, output_dir=tmp_path)
        up = ModelUploader(robot, 0, cfg.model)
        tensors = _tensors(1)
        save_original(tmp_path, 0, 1, tensors)
        summary = up.upload(tensors, 1)
        assert summary["dropped"] == [] and summary["chunks"] == -(-summary["bytes"] // 1024)
        [model] = _pump(rx, ap, lambda d: len(d) == 1)
        assert model.exact and model.report["lost"] == 0 and model.report["weight_rmse"] == 0.0
        for name, value in tensors.items():
            assert np.array_equal(model.tensors[name], value), name
        assert load_original(tmp_path, 0, 1) is not None and load_original(tmp_path, 0, 2) is None
        assert rx.counters()["receiver"]["models_exact"] == 1
        up.close()
        # The robot restarts and counts versions from 1 again: once told, the AP takes its v1 anew.
        rx.forget_versions(0)
        again = ModelUploader(robot, 0, cfg.model)
        again.upload(_tensors(2), 1)
        [model] = _pump(rx, ap, lambda d: len(d) == 1)
        assert model.exact and rx.counts["late"] == 0
        again.close()


def test_a_shaped_lossless_link_is_paced_and_asks_for_nothing(endpoint: str) -> None:
    """A 400 kbit/s radio with jitter that loses nothing: the upload is paced to it (the emulator's queue stays
    short, so a status put meanwhile is not held behind the model), and the AP asks for no chunk again."""
    with buses(endpoint, "model.codec='fp32'", "links.wireless.bandwidth_kbps=400", "links.wireless.latency_ms=20",
               "links.wireless.jitter_ms=10") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot)
        up = ModelUploader(robot, 0, cfg.model)
        up.serve_repairs()
        assert up.paced and up.pace_bytes_per_s == pytest.approx(400 * 125 * 0.9)
        summary = up.upload(_tensors(4), 1)
        assert summary["seconds"] < 0.5, "upload() hands the model to the pacer and returns"
        emu = robot.emulator(up.link)
        peak = 0
        while up.paced_pending():
            peak = max(peak, emu.queue_bytes())
            time.sleep(0.005)
        assert peak <= 3 * 1100, f"the pacer let the link queue {peak} bytes"
        [model] = _pump(rx, ap, lambda d: len(d) == 1)
        assert model.exact and model.report["lost"] == 0
        assert model.report["repair"]["asked"] == 0 and rx.counts["repair_queries"] == 0
        up.close()


def test_bernoulli_20pct_loss_is_fully_repaired_by_retransmission(endpoint: str, tmp_path: Path) -> None:
    with buses(endpoint, "links.wireless.loss.p=0.2", "links.wireless.bandwidth_kbps=2000",
               "links.wireless.latency_ms=10", "model.recovery=['retransmit']",
               "model.retransmit_attempts=8", "model.retransmit_timeout_s=2.0") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot, output_dir=tmp_path)
        up = ModelUploader(robot, 0, cfg.model)
        up.serve_repairs()
        models = []
        for version, seed in ((1, 2), (2, 3)):
            tensors = _tensors(seed)
            save_original(tmp_path, 0, version, tensors)
            summary = up.upload(tensors, version)
            [model] = _pump(rx, ap, lambda d: len(d) == 1)
            assert model.exact, model.report
            assert model.report["lost"] == len(summary["dropped"])
            assert model.report["filled"]["retransmit"] == model.report["lost"]
            # int8 rounding is the only error left: at most half a quantisation step per weight
            assert model.report["weight_rmse"] < 0.01
            models.append((summary, model))
        assert sum(len(s["dropped"]) for s, _ in models) > 0, "the seeded 20 % loss should drop some chunks"
        sent = robot.meter.snapshot()
        assert _find(sent, "retransmitted") > 0, "repair replies count as retransmitted on the robot's link"
        assert _find(ap.meter.snapshot(), "recovered") > 0, "filled chunks count as recovered on the AP"
        up.close()


def test_fec_recovers_exactly_up_to_the_parity_rate(endpoint: str) -> None:
    k, m = 4, 6  # 2 parity chunks per group of 4
    with buses(endpoint, "model.codec='fp32'", f"model.fec_k={k}", f"model.fec_m={m}",
               "model.recovery=['fec']") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot)
        up = ModelUploader(robot, 0, cfg.model)
        tensors = _tensors(4)
        n_data = -(-flatten_tensors(tensors).size * 4 // 1024)
        parity0 = n_data  # first parity chunk of group 0
        # v1: group 0 loses 2 data chunks, group 1 one data + one parity: each exactly at the parity rate.
        lost_v1 = {(1, 0), (1, 2), (1, 5), (1, parity0 + 2)}
        # v2: group 1 loses 3 of its 6 (one more than parity can rebuild); group 0 loses one.
        lost_v2 = {(2, 1), (2, 4), (2, 5), (2, 6)}
        _drop_chunks(robot, up.link, lambda c: (c.model_version, c.chunk_index) in lost_v1 | lost_v2)
        up.upload(tensors, 1)
        [model] = _pump(rx, ap, lambda d: len(d) == 1)
        assert model.exact and model.report["lost"] == 3 and model.report["filled"]["fec"] == 3
        for name, value in tensors.items():
            assert np.array_equal(model.tensors[name], value)
        up.upload(tensors, 2)
        assert _pump(rx, ap, lambda d: bool(rx.failures)) == []
        [failure] = rx.failures
        assert failure["version"] == 2 and "could not be filled" in failure["error"]
        report = failure["report"]
        assert report["filled"]["fec"] == 1 and report["unfilled"] == 3  # group 0 rebuilt; group 1 not guessed
        up.close()


def test_peer_mean_fills_exactly_the_lost_ranges(endpoint: str) -> None:
    with buses(endpoint, "model.codec='fp32'", "model.recovery=['peer_mean']") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot)
        ups = [ModelUploader(robot, r, cfg.model) for r in range(3)]
        weights = {r: _tensors(10 + r) for r in range(3)}
        for r in (1, 2):
            ups[r].upload(weights[r], 1)
        peers = _pump(rx, ap, lambda d: len(d) == 2)
        assert all(p.exact for p in peers)
        lost = {1, 3, 4}
        _drop_chunks(robot, ups[0].link, lambda c: c.robot_id == 0 and c.chunk_index in lost)
        ups[0].upload(weights[0], 1)
        [model] = _pump(rx, ap, lambda d: len(d) == 1)
        assert model.report["lost"] == 3 and model.report["filled"]["peer_mean"] == 3 and not model.exact
        manifest, _ = encode_model(weights[0], "fp32", 1024, 0, 1)
        got = flatten_tensors(model.tensors, manifest)
        want = flatten_tensors(weights[0], manifest)
        peer_flat = [flatten_tensors(weights[r], manifest) for r in (1, 2)]
        filled = np.zeros(got.size, dtype=bool)
        for i in lost:
            start, stop = chunk_weight_range(manifest, i)
            filled[start:stop] = True
            expect = np.mean([p[start:stop] for p in peer_flat], axis=0).astype(np.float32)
            assert np.array_equal(got[start:stop].astype(np.float32), expect), f"chunk {i} is not the peer mean"
        assert np.array_equal(got[~filled], want[~filled]), "weights outside the lost ranges changed"
        for u in ups:
            u.close()


def test_duplicate_reordered_stale_crc_and_unknown_chunks_are_counted_not_used(endpoint: str) -> None:
    with buses(endpoint, "model.codec='fp32'", "model.retransmit_timeout_s=2.0") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot, robots=[0, 1])
        up = ModelUploader(robot, 0, cfg.model)
        up.serve_repairs()
        tensors0, tensors1 = _tensors(20), _tensors(21)

        # Robot 0, v2 through the uploader, its chunk 5 corrupted on the air once (the repair is clean).
        emu = robot.emulator(up.link)
        submit = emu.submit
        corrupted: list[int] = []

        def corrupting(payload: bytes, deliver: Callable[[bytes], object], msg_type: str, *,
                       retransmit: bool = False) -> Verdict:
            if msg_type == "model_chunk" and not retransmit and not corrupted:
                chunk = wire.decode(payload, wire.ModelChunk)
                if chunk.chunk_index == 5:
                    corrupted.append(5)
                    payload = payload[:-1] + bytes([payload[-1] ^ 0xFF])  # last payload byte: CRC now fails
            return submit(payload, deliver, msg_type, retransmit=retransmit)

        _intercept(emu, corrupting)
        up.upload(tensors0, 2)
        # Robot 1, v1 by hand: chunks in reverse order, the manifest last, duplicates and a conflicting copy
        # (both copies of chunk 2 are dropped), then chunk 2 again, which is taken.
        manifest1, chunks1 = encode_model(tensors1, "fp32", 1024, 1, 1)
        raw = [(robot.keys.model_chunk(1, 1, c.chunk_index), wire.encode(c), "model_chunk") for c in chunks1[::-1]]
        raw += [(robot.keys.model_chunk(1, 1, 0), wire.encode(chunks1[0]), "model_chunk")] * 2
        evil = wire.ModelChunk.make(1, 1, 2, bytes(len(chunks1[2].payload)))
        raw.append((robot.keys.model_chunk(1, 1, 2), wire.encode(evil), "model_chunk"))
        raw.append((robot.keys.model_chunk(1, 1, 2), wire.encode(chunks1[2]), "model_chunk"))
        raw.append((robot.keys.model_manifest(1, 1), wire.encode(manifest1), "model_manifest"))
        # A chunk of robot 1 on robot 0's key, an unknown robot, and (after v2 opened) robot 0's stale v1.
        raw.append((robot.keys.model_chunk(0, 2, 3), wire.encode(chunks1[3]), "model_chunk"))
        _, c7 = encode_model(tensors1, "fp32", 1024, 7, 1)
        raw += [(robot.keys.model_chunk(7, 1, c.chunk_index), wire.encode(c), "model_chunk") for c in c7[:4]]
        m_old, c_old = encode_model(tensors0, "fp32", 1024, 0, 1)
        raw += [(robot.keys.model_chunk(0, 1, c.chunk_index), wire.encode(c), "model_chunk") for c in c_old[:3]]
        raw.append((robot.keys.model_manifest(0, 1), wire.encode(m_old), "model_manifest"))
        for key, data, msg_type in raw:
            assert robot.publish_raw(key, data, msg_type)

        models = _pump(rx, ap, lambda d: len(d) == 2)
        by_robot = {m.robot_id: m for m in models}
        assert set(by_robot) == {0, 1}, rx.failures
        for rid, tensors in ((0, tensors0), (1, tensors1)):
            model = by_robot[rid]
            assert model.exact, model.report
            for name, value in tensors.items():
                assert np.array_equal(model.tensors[name], value), (rid, name)
        assert by_robot[0].report["filled"]["retransmit"] == 1  # the corrupted chunk, asked for again
        assert by_robot[0].report["counts"]["crc_failure"] == 1
        counts1 = by_robot[1].report["counts"]
        assert counts1["duplicate"] == 2 and counts1["conflict"] == 1 and counts1["buffered"] == len(chunks1) + 1
        assert by_robot[1].report["lost"] == 0  # chunk 2 came again before the manifest
        receiver = rx.counters()["receiver"]
        assert receiver["crc_failure"] == 1
        assert receiver["key_mismatch"] == 1
        assert receiver["unknown_robot"] == 4
        assert receiver["stale"] == 4
        # A chunk of a finished model is late, not used; decoding bytes straight from the wire cannot crash it.
        assert robot.publish_raw(robot.keys.model_chunk(1, 1, 0), wire.encode(chunks1[0]), "model_chunk")
        assert robot.publish_raw(robot.keys.model_chunk(1, 1, 1), b"\x93\x01\x08garbage", "model_chunk")
        malformed = lambda: _find(ap.meter.snapshot(), "malformed")  # noqa: E731
        _pump(rx, ap, lambda d: rx.counts["late"] == 1 and malformed() == 2, timeout=5.0)
        assert rx.counts["late"] == 1
        assert malformed() == 2  # the corrupted chunk and the garbage, counted by the receiver's subscriber
        up.close()


def test_lost_manifest_is_fetched_by_query(endpoint: str) -> None:
    with buses(endpoint, "model.retransmit_timeout_s=2.0") as (cfg, robot, ap):
        rx = _receiver(cfg, ap, robot)
        up = ModelUploader(robot, 0, cfg.model)
        up.serve_repairs()
        _lose_first_manifests(robot.emulator(up.link))
        summary = up.upload(_tensors(30), 1)
        assert summary["manifest_dropped"]
        [model] = _pump(rx, ap, lambda d: len(d) == 1)
        assert model.exact and rx.counts["manifest_queries"] == 1
        up.close()


def test_uploads_on_the_role_thread_while_repairs_are_answered(endpoint: str) -> None:
    with buses(endpoint, "links.wireless.bandwidth_kbps=4000", "model.retransmit_timeout_s=2.0") as (cfg, robot, ap):
        up = ModelUploader(robot, 0, cfg.model, keep_versions=2)
        up.serve_repairs()
        up.upload(_tensors(40), 1)
        first = wire.RepairRequest(robot_id=0, model_version=1, missing=np.arange(1, dtype=np.uint16))
        deadline = time.monotonic() + 10
        while not ap.query(ap.keys.model_chunk(0, 1, "*"), first, timeout=1.0):  # the queryable is routed
            assert time.monotonic() < deadline, "the robot's queryable never answered"
        stop, problems, answered = False, [], [0]

        def hammer() -> None:
            while not stop:
                newest = max(up.versions)
                req = wire.RepairRequest(robot_id=0, model_version=newest, missing=np.arange(0, 6, dtype=np.uint16))
                for reply in ap.query(ap.keys.model_chunk(0, newest, "*"), req, timeout=2.0):
                    msg = reply.message
                    answered[0] += 1
                    if not isinstance(msg, wire.ModelChunk) or msg.model_version not in (newest, newest + 1) \
                            or not reply.key.endswith(f"/{msg.model_version}/{msg.chunk_index}"):
                        problems.append(reply)

        worker = threading.Thread(target=hammer)
        worker.start()
        try:
            for version in range(2, 8):
                up.upload(_tensors(40 + version), version, wait=True)  # ~10 ms on the link: queries overlap
                assert up.versions == [version - 1, version]  # the last two kept for repair
        finally:
            stop = True
            worker.join(timeout=10)
        assert not problems and answered[0] > 0
        # an evicted version is not answered, and the query still ends at once (no timeout wait)
        t0 = time.monotonic()
        req = wire.RepairRequest(robot_id=0, model_version=1, missing=np.arange(3, dtype=np.uint16))
        assert ap.query(ap.keys.model_chunk(0, 1, "*"), req, timeout=60.0) == []
        assert time.monotonic() - t0 < 30.0, "the query waited for its timeout"  # ms when it ends at once
        up.close()


def test_the_home_ap_repairs_once_and_forwards_to_the_other_ap(endpoint: str) -> None:
    """Two APs hear robot 0's upload, which loses every 7th chunk's first copy on the radio: its home AP (AP 0)
    asks for them and forwards what it got to AP 1 over the cable, so AP 1 rebuilds it exactly without asking,
    and the robot re-sends each lost chunk once."""
    mission = f"t{uuid.uuid4().hex[:10]}"
    cfg = load_config(overrides=[f"mission={mission!r}", "robots=2", "aps=2", "model.codec='fp32'",
                                 "model.retransmit_timeout_s=2.0"])
    opts = ZenohOptions(connect=[endpoint])
    robot, ap0, ap1 = ZenohBus(cfg, "robot", 0, opts), ZenohBus(cfg, "ap", 0, opts), ZenohBus(cfg, "ap", 1, opts)
    try:
        rx1 = _receiver(cfg, ap1, robot)
        rx0 = _receiver(cfg, ap0, robot)
        up = ModelUploader(robot, 0, cfg.model)
        up.serve_repairs()
        _drop_chunks(robot, up.link, lambda c: c.chunk_index % 7 == 3)
        tensors = _tensors(9)
        summary = up.upload(tensors, 1)
        lost = [i for i in range(summary["chunks"]) if i % 7 == 3]
        [m0] = _pump(rx0, ap0, lambda d: len(d) == 1)
        [m1] = _pump(rx1, ap1, lambda d: len(d) == 1)
        assert m0.exact and m1.exact, (m0.report, m1.report)
        assert m0.report["filled"]["retransmit"] == len(lost) and m0.report["repair"]["repaired"] == len(lost)
        assert rx0.counts["repairs_forwarded"] == len(lost)
        assert rx1.counts["repair_queries"] == 0, "the other AP had them forwarded: it asked the robot nothing"
        assert up.counters["repair_chunks"] == len(lost), "one re-send on the radio per lost chunk"
        for name, value in tensors.items():
            assert np.array_equal(m1.tensors[name], value), name
        up.close()
    finally:
        for bus in (robot, ap0, ap1):
            bus.close()


def test_the_home_ap_fetches_a_lost_manifest_once_and_forwards_it_to_the_other_ap(endpoint: str) -> None:
    """Robot 0's manifest is lost on the radio (its first copy): its home AP (AP 0) asks the robot for it and
    forwards it to AP 1 over the cable; AP 1, which asks later than the home AP, asks nothing, and the robot re-sends
    the manifest once (before, both APs asked and the radio carried it twice)."""
    mission = f"t{uuid.uuid4().hex[:10]}"
    cfg = load_config(overrides=[f"mission={mission!r}", "robots=2", "aps=2", "model.codec='fp32'",
                                 "model.retransmit_timeout_s=2.0"])
    opts = ZenohOptions(connect=[endpoint])
    robot, ap0, ap1 = ZenohBus(cfg, "robot", 0, opts), ZenohBus(cfg, "ap", 0, opts), ZenohBus(cfg, "ap", 1, opts)
    try:
        # settle 4 s: AP 1 asks 2 s after the home AP would (OpenRepairs.manifest_defer): time on a loaded box
        rx1 = _receiver(cfg, ap1, robot, settle_s=4.0)
        rx0 = _receiver(cfg, ap0, robot, settle_s=4.0)
        up = ModelUploader(robot, 0, cfg.model)
        up.serve_repairs()
        _lose_first_manifests(robot.emulator(up.link))
        tensors = _tensors(11)
        assert up.upload(tensors, 1)["manifest_dropped"]
        [m0] = _pump(rx0, ap0, lambda d: len(d) == 1)
        deadline = time.monotonic() + 10
        while rx0.counts["manifests_forwarded"] < 1:  # the fetch thread forwards once it filed the manifest
            assert time.monotonic() < deadline, "the home AP never forwarded the manifest"
            time.sleep(0.01)
        [m1] = _pump(rx1, ap1, lambda d: len(d) == 1)
        assert m0.exact and m1.exact, (m0.report, m1.report)
        assert rx0.counts["manifest_queries"] == 1 and rx1.counts["manifest_queries"] == 0
        assert up.counters["resent_model_manifest"] == 1, "one re-send on the radio for both APs"
        for name, value in tensors.items():
            assert np.array_equal(m1.tensors[name], value), name
        up.close()
    finally:
        for bus in (robot, ap0, ap1):
            bus.close()
