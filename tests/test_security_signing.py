"""Signed stops and signed model manifests (common/signing.py, issue 24): what the ACL cannot see, a signature
does. Pure logic on the fake bus: the roles' and the AP's checks with real Ed25519 keys, and the generated
secured configs handing each role only its own private key. tests/test_forgery.py plays the same attacks
against live secured missions."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pytest

from app.zenoh_security import write_secrets
from common import wire
from common.chunks import encode_model
from common.config import load_config
from common.errors import ConfigError
from common.signing import METADATA_KEY, STOP_SKEW_S, MissionSigning, generate_keys, load_signing
from common.testing.fakebus import FakeNetwork
from common.transport import Inbound
from common.zenoh_cli import ZenohOptions, build_zenoh_config
from edge.model_receiver import ModelReceiver
from scanner.process import ScannerProcess

KEYS = generate_keys("sig1", 3)
LAUNCHER = MissionSigning.from_keys(KEYS, "launcher")
AP = MissionSigning.from_keys(KEYS, "ap", 0)
ROBOT = [MissionSigning.from_keys(KEYS, "robot", i) for i in range(3)]


def _stop(seq: int = 1, reason: str = "stop") -> wire.ControlMessage:
    return wire.ControlMessage("stop", 0, 8, reason, "launcher", 0, seq)


# --------------------------------------------------------------------------- the stop


def test_a_signed_stop_is_valid_and_every_change_of_it_is_not() -> None:
    now = time.time()
    signed = LAUNCHER.sign_stop(_stop(), now_unix=now)
    assert len(signed.signature) == 64 and signed.signed_at == now
    data = wire.encode(signed)
    assert len(data) < 1024 and wire.decode(data) == signed  # the wire carries it as is
    assert AP.stop_refusal(signed, started_unix=now - 5, now_unix=now) is None
    for change in ({"seq": 2}, {"reason": "go"}, {"sender_id": 1}, {"signed_at": now + 1}, {"victims_rescued": 1}):
        assert AP.stop_refusal(dataclasses.replace(signed, **change), now - 5, now) == "stop signature invalid"
    other_mission = MissionSigning(mission="other", stop_public=AP.stop_public, robot_public=AP.robot_public)
    assert other_mission.stop_refusal(signed, now - 5, now) == "stop signature invalid"
    assert AP.stop_refusal(_stop(), now - 5, now) == "unsigned stop"


def test_only_the_stop_key_signs_a_stop() -> None:
    with pytest.raises(ConfigError, match="only the launcher"):
        AP.sign_stop(_stop())
    # a robot's own key is a valid Ed25519 key, but not the stop key
    forged = dataclasses.replace(_stop(), signed_at=time.time())
    forged = dataclasses.replace(forged, signature=ROBOT[0].private.sign(b"anything"))  # type: ignore[union-attr]
    assert AP.stop_refusal(forged, time.time() - 5) == "stop signature invalid"


def test_an_old_stop_is_a_replay_and_one_from_the_future_is_refused() -> None:
    now = time.time()
    old = LAUNCHER.sign_stop(_stop(), now_unix=now - 3600)  # recorded in an earlier run with the same key
    assert AP.stop_refusal(old, started_unix=now - 10, now_unix=now) == \
        "stop signed before this process started (a replay)"
    skewed = LAUNCHER.sign_stop(_stop(), now_unix=now - 10 - STOP_SKEW_S / 2)  # clock skew is allowed for
    assert AP.stop_refusal(skewed, started_unix=now - 10, now_unix=now) is None
    future = LAUNCHER.sign_stop(_stop(), now_unix=now + 2 * STOP_SKEW_S)
    assert AP.stop_refusal(future, started_unix=now - 10, now_unix=now) == "stop signed in the future"


def _scanner(signing: MissionSigning | None) -> tuple[ScannerProcess, object]:
    cfg = load_config(overrides=["mission='sig1'", "robots=3", "victims=4"])
    net = FakeNetwork()
    proc = ScannerProcess(cfg, 0, net.bus(cfg, "scanner"))
    proc.use_signing(signing)
    return proc, net.bus(cfg, "launcher")


def test_a_secured_role_obeys_only_the_signed_stop_and_counts_the_others() -> None:
    proc, _ = _scanner(MissionSigning.from_keys(KEYS, "scanner"))
    key = proc.keys.stop()
    proc._on_control(Inbound(key, _stop(reason="forged by a router user")))
    proc._on_control(Inbound(key, dataclasses.replace(LAUNCHER.sign_stop(_stop()), seq=9)))
    assert not proc.stop_requested.is_set()
    assert proc.refusals.snapshot()["control"] == {"unsigned stop": 1, "stop signature invalid": 1}
    proc._on_control(Inbound(key, LAUNCHER.sign_stop(_stop(reason="the operator's"))))
    # In-process the role is not its process: a stop arms no exit watchdog (its os._exit(3) 30 s on would end the
    # test run in whatever test runs then).
    assert proc.watchdog is None
    assert proc.stop_requested.is_set() and proc.stop_reason == "the operator's"


def test_a_plain_role_still_obeys_an_unsigned_stop() -> None:
    proc, _ = _scanner(None)
    proc._on_control(Inbound(proc.keys.stop(), _stop(reason="plain")))
    assert proc.watchdog is None  # in-process: no exit watchdog (above)
    assert proc.stop_requested.is_set() and proc.stop_reason == "plain"


# --------------------------------------------------------------------------- model manifests


def _weights(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"w": rng.normal(0, 0.1, (40, 30)).astype(np.float32), "b": rng.normal(0, 0.1, 40).astype(np.float32)}


def _publish(bus, robot: int, version: int, manifest_signer: MissionSigning | None, seed: int = 1) -> None:  # noqa: ANN001
    manifest, chunks = encode_model(_weights(seed), "fp32", 256, robot, version)
    if manifest_signer is not None:
        manifest = manifest_signer.sign_manifest(manifest, chunks) if manifest_signer.private is not None and \
            manifest_signer is ROBOT[robot] else dataclasses.replace(
                manifest, signature=ROBOT[0].private.sign(b"x"))  # type: ignore[union-attr]
    bus.publish(bus.keys.model_manifest(robot, version), manifest)
    for c in chunks:
        bus.publish(bus.keys.model_chunk(robot, version, c.chunk_index), c)


def test_a_robot_signs_only_its_own_manifests() -> None:
    manifest, chunks = encode_model(_weights(1), "fp32", 256, 2, 5)
    signed = ROBOT[2].sign_manifest(manifest, chunks)
    assert AP.manifest_refusal(signed) is None
    assert len(signed.chunk_digests) == 16 * len(chunks)
    # signed without its chunks' digests: the signature is robot 2's, but a secured AP needs the digests
    assert AP.manifest_refusal(ROBOT[2].sign_manifest(manifest)) == "no_chunk_digests"
    assert AP.manifest_refusal(dataclasses.replace(signed, chunk_digests=bytes(16 * len(chunks)))) == \
        "bad_signature"  # the digests are signed: another list is not robot 2's
    with pytest.raises(ConfigError, match="not robot 2's"):
        ROBOT[0].sign_manifest(manifest)
    assert AP.manifest_refusal(manifest) == "unsigned"
    assert AP.manifest_refusal(dataclasses.replace(signed, model_version=6)) == "bad_signature"
    assert AP.manifest_refusal(dataclasses.replace(signed, blob_hash=bytes(16))) == "bad_signature"
    # robot 0's key signing as robot 2 (what an insider with robot 0's key could do) is not robot 2's signature
    as_robot0 = dataclasses.replace(manifest, signature=b"")
    as_robot0 = dataclasses.replace(as_robot0, signature=ROBOT[0].private.sign(  # type: ignore[union-attr]
        b"bjot-model-v1\x00sig1\x00" + wire.encode(as_robot0)))
    assert AP.manifest_refusal(as_robot0) == "bad_signature"
    assert AP.manifest_refusal(dataclasses.replace(signed, robot_id=7)) in ("no_robot_key", "bad_signature")


def test_a_secured_ap_takes_a_model_only_with_its_robots_signature() -> None:
    cfg = load_config(overrides=["mission='sig1'", "robots=3"])
    net = FakeNetwork()
    ap, insider, robot2 = net.bus(cfg, "ap"), net.bus(cfg, "ap", 1), net.bus(cfg, "robot", 2)
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.require_signatures(AP)
    rx.subscribe()
    _publish(insider, 2, 100, None, seed=3)  # an AP's (or a router's) credentials: no robot signature at all
    _publish(insider, 2, 101, AP, seed=3)  # a signature, but not robot 2's
    assert rx.counts["unsigned"] == 1 and rx.counts["bad_signature"] == 1
    assert not rx.is_complete(2, 100) and not rx.is_complete(2, 101)
    _publish(robot2, 2, 102, ROBOT[2], seed=1)  # robot 2's own
    assert rx.is_complete(2, 102)
    models = [m for m in rx.poll(now=1e9) if m.robot_id == 2]
    assert [m.version for m in models] == [102] and models[0].exact
    assert rx.held(2) is not None and rx.held(2).version == 102


def _forged(chunk: wire.ModelChunk) -> wire.ModelChunk:
    """Chunk `chunk`'s index and model, another payload of the same length and a valid CRC (what anyone can make)."""
    payload = bytes(len(chunk.payload))  # zeros: finite weights, passes every value check
    return wire.ModelChunk.make(chunk.robot_id, chunk.model_version, chunk.chunk_index, payload, chunk.is_parity)


@pytest.mark.parametrize("when", ["before the manifest", "before the genuine chunk", "after the genuine chunk"])
def test_a_forged_chunk_never_denies_a_signed_model(when: str) -> None:
    """Issue 24: a leaked AP key races forged chunks (valid CRC, plausible weights) against robot 2's. The signed
    manifest lists every chunk's digest: the forgeries are never filed, never conflict with the genuine chunk
    (which used to drop both and leave the model to approximation, quarantined in a secured mission), and the model
    is robot 2's exact blob, with no repair needed."""
    cfg = load_config(overrides=["mission='sig1'", "robots=3"])
    net = FakeNetwork()
    ap, insider, robot2 = net.bus(cfg, "ap"), net.bus(cfg, "ap", 1), net.bus(cfg, "robot", 2)
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.require_signatures(AP)
    rx.subscribe()
    manifest, chunks = encode_model(_weights(1), "fp32", 256, 2, 40, fec_k=2, fec_m=3)  # parity chunks too
    manifest = ROBOT[2].sign_manifest(manifest, chunks)

    def forge() -> None:
        for c in chunks:
            insider.publish(insider.keys.model_chunk(2, 40, c.chunk_index), _forged(c))

    def genuine() -> None:
        for c in chunks:
            robot2.publish(robot2.keys.model_chunk(2, 40, c.chunk_index), c)

    if when == "before the manifest":
        forge()
        genuine()
        robot2.publish(robot2.keys.model_manifest(2, 40), manifest)
    else:
        robot2.publish(robot2.keys.model_manifest(2, 40), manifest)
        (forge, genuine)[when == "after the genuine chunk"]()
        (genuine, forge)[when == "after the genuine chunk"]()
    [model] = [m for m in rx.poll(now=1e9) if m.robot_id == 2]
    assert model.exact and model.report["lost"] == 0 and model.report["filled"]["retransmit"] == 0
    counts = model.report["counts"]
    assert counts["digest_mismatch"] == len(chunks) and counts.get("conflict", 0) == 0, counts
    assert rx.held(2) is not None and rx.held(2).version == 40


def test_a_plain_manifest_keeps_first_copy_rules_and_no_digests() -> None:
    """A plain mission is unchanged: its manifest carries no digests, and two CRC-valid copies of one index still
    conflict (both dropped, the index fetched again), as before."""
    manifest, chunks = encode_model(_weights(1), "fp32", 256, 2, 5)
    assert manifest.chunk_digests == b"" and len(wire.encode(manifest)) == len(wire.encode(
        dataclasses.replace(manifest, chunk_digests=b"")))
    from common.chunks import ChunkOutcome, ModelAssembler

    asm = ModelAssembler(2, 5, manifest)
    assert asm.add_chunk(chunks[0]) is ChunkOutcome.accepted
    assert asm.add_chunk(_forged(chunks[0])) is ChunkOutcome.conflict and 0 in asm.missing()


def test_a_plain_ap_takes_unsigned_models_as_before() -> None:
    cfg = load_config(overrides=["mission='sig1'", "robots=3"])
    net = FakeNetwork()
    ap, robot2 = net.bus(cfg, "ap"), net.bus(cfg, "robot", 2)
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.subscribe()
    _publish(robot2, 2, 5, None)
    [model] = rx.poll(now=1e9)
    assert model.exact and rx.counts["unsigned"] == 0


# --------------------------------------------------------------------------- the generated configs


@pytest.mark.parametrize("topology", ["star", "edge"])
def test_each_role_config_holds_every_public_key_and_only_its_own_private_one(tmp_path: Path, topology: str) -> None:
    connect = ["tls/ap-0:7447", "tls/ap-1:7447"] if topology == "edge" else ["tls/router:7447"]
    write_secrets(tmp_path, "m1", 3, 2, connect=connect, topology=topology)
    # the edge's site routers (processes of their own) only forward: they hold no key, as the star's router
    routers = sorted(tmp_path.glob("m1.router-*.json5"))
    assert len(routers) == (2 if topology == "edge" else 0)
    assert all(load_signing(p, "m1") is None and "metadata" not in p.read_text() for p in routers)
    loaded = {p.name.removesuffix(".json5"): load_signing(p, "m1") for p in tmp_path.glob("m1.*.json5")
              if p not in routers}
    assert loaded and all(s is not None for s in loaded.values())
    privates = {name: s.private for name, s in loaded.items() if s is not None and s.private is not None}
    assert sorted(privates) == ["m1.launcher", "m1.robot-0", "m1.robot-1", "m1.robot-2", "m1.scanner"]
    some = next(iter(loaded.values()))
    assert some is not None
    for s in loaded.values():
        assert s is not None and len(s.robot_public) == 3
        assert s.stop_public.public_bytes_raw() == some.stop_public.public_bytes_raw()
    # the launcher's private key is the stop key; robot i's is robot i's
    now = time.time()
    assert some.stop_refusal(privates_stop(loaded), now - 1, now) is None
    manifest, chunks = encode_model(_weights(1), "fp32", 256, 1, 5)
    assert some.manifest_refusal(loaded["m1.robot-1"].sign_manifest(manifest, chunks)) is None  # type: ignore[union-attr]
    # the scanner's private key signs the PoI set, which every role can check
    poi = wire.PoiMessage(1, 8, 8, np.array([[1, 1]], dtype=np.uint16), np.array([[2, 2]], dtype=np.uint16))
    signed_poi = loaded["m1.scanner"].sign_poi(poi, "bjot/m1/poi")  # type: ignore[union-attr]
    assert all(s.poi_refusal(signed_poi, "bjot/m1/poi") is None for s in loaded.values() if s is not None)
    if (tmp_path / "router.json5").exists():  # the star's router needs no key
        assert METADATA_KEY not in json.loads((tmp_path / "router.json5").read_text().split("\n", 1)[1]).get(
            "metadata", {})
    # the Zenoh session is given the file without the private key
    conf = build_zenoh_config(ZenohOptions(config_file=str(tmp_path / "m1.launcher.json5")))
    meta = json.loads(conf.get_json("metadata"))
    assert "private" not in meta[METADATA_KEY] and "stop_public" in meta[METADATA_KEY]


def privates_stop(loaded: dict[str, MissionSigning | None]) -> wire.ControlMessage:
    launcher = loaded["m1.launcher"]
    assert launcher is not None
    return launcher.sign_stop(_stop())


def test_keys_of_another_mission_or_malformed_are_a_config_error(tmp_path: Path) -> None:
    write_secrets(tmp_path, "m1", 2, 1, connect=["tls/router:7447"])
    with pytest.raises(ConfigError, match="mission 'm1'"):
        load_signing(tmp_path / "m1.robot-0.json5", "m2")
    path = tmp_path / "m1.robot-0.json5"
    header, body = path.read_text().split("\n{", 1)
    cfg = json.loads("{" + body)
    cfg["metadata"][METADATA_KEY]["stop_public"] = "bm90IGEga2V5"
    path.write_text(header + "\n" + json.dumps(cfg))
    with pytest.raises(ConfigError, match="not an Ed25519 key"):
        load_signing(path, "m1")
    assert load_signing(None, "m1") is None and load_signing(tmp_path / "absent.json5", "m1") is None


def test_forged_chunks_of_a_version_far_ahead_do_not_lock_out_the_robots_genuine_model() -> None:
    """Chunks alone (anyone's on the mesh) open a model but, unsigned, make no genuine upload stale."""
    cfg = load_config(overrides=["mission='sig1'", "robots=3"])
    net = FakeNetwork()
    ap, insider, robot2 = net.bus(cfg, "ap"), net.bus(cfg, "ap", 1), net.bus(cfg, "robot", 2)
    rx = ModelReceiver(ap, cfg.model, settle_s=60.0)
    rx.require_signatures(AP)
    rx.subscribe()
    ahead = int(time.time()) + 3000
    _, chunks = encode_model(_weights(3), "fp32", 256, 2, ahead)
    for c in chunks[:3]:
        insider.publish(insider.keys.model_chunk(2, ahead, c.chunk_index), c)
    assert (2, ahead) in rx.open_models
    _publish(robot2, 2, ahead - 10, ROBOT[2], seed=1)  # robot 2's own, numbered below the forged chunks
    assert rx.counts["stale"] == 0 and rx.is_complete(2, ahead - 10)
    done = [m for m in rx.poll() if m.robot_id == 2]
    assert [m.version for m in done] == [ahead - 10] and done[0].exact


def test_a_secured_ap_quarantines_a_signed_model_it_could_only_approximate() -> None:
    """A lost chunk filled by fallback: the blob's hash, which robot 2's signature vouches for, is not checked."""
    cfg = load_config(overrides=["mission='sig1'", "robots=3", "model.recovery=['fallback']"])
    net = FakeNetwork()
    ap, robot2 = net.bus(cfg, "ap"), net.bus(cfg, "robot", 2)
    rx = ModelReceiver(ap, cfg.model, settle_s=0.0, initial=_weights(9))
    rx.require_signatures(AP)
    rx.subscribe()
    manifest, chunks = encode_model(_weights(1), "fp32", 256, 2, 7)
    robot2.publish(robot2.keys.model_manifest(2, 7), ROBOT[2].sign_manifest(manifest, chunks))
    for c in chunks[1:]:  # chunk 0 lost on the way
        robot2.publish(robot2.keys.model_chunk(2, 7, c.chunk_index), c)
    assert rx.poll(now=1e9) == []
    [failure] = rx.failures
    assert failure["error"].startswith("quarantined: blob hash not checked"), failure


def test_chunk_digests_are_blake2b_128_of_each_payload_in_index_order() -> None:
    """docs/wire.md §3, as a third party would compute them: data chunks, then parity, 16 bytes each."""
    import hashlib

    from common.chunks import chunk_digests

    _, chunks = encode_model(_weights(2), "fp32", 256, 1, 3, fec_k=2, fec_m=3)
    assert any(c.is_parity for c in chunks)
    want = b"".join(hashlib.blake2b(c.payload, digest_size=16).digest() for c in chunks)
    assert chunk_digests(list(reversed(chunks))) == want
    with pytest.raises(ValueError, match="every chunk"):
        chunk_digests(chunks[1:])
