"""Live forgeries: play the attacker against a real mission (router + every role as processes) with a plain
Zenoh client speaking docs/wire.md, on a plain router and on a secured one (`bjot up --secure`: TLS +
usrpwd + ACL). Prints JSON: per phase the attacks tried, how each was refused (by the router's ACL, or by
a role, counted in report.json `refused`), the mission's outcome, and role crashes.

    .venv/bin/python benchmarks/forgery_harness.py                     # plain, plain-stop, secure
    .venv/bin/python benchmarks/forgery_harness.py --phases secure --out runs/forgery

The attacks are issue 15's rows: subscribe to everything; forged tasks to robot 0 (version 2^32-1 from AP
7, and a plausible one); a forged plan on ap/0/plan with version 2^32-1; a forged status "robot 1
rescued all 8" (its latest status, one step on, every victim claimed); a liveliness token alive/ap/-1;
a stop on the old control key. On the secured router the attacker holds real credentials: robot 0's (a
lying status on its own key, writes to keys not its own), AP 0's (a stop, tasks for a robot of any
group with any ap_id); an outsider without credentials cannot even connect. A stop on the stop key
ends a plain mission, so it runs as a phase of its own ("plain-stop"), where the launcher must notice
it at once. Issue 24's insider phases (insider-star, insider-edge) add: a robot's own signed lies, models and
stops; replays of a robot's own signed reports recorded from the start (`ReportRecorder`, `replayed_reports`);
a flood of mission_completes (`ClaimFlood`); robot 0's knowledge claiming an expedition's commitment to every
station all along (`ExpeditionClaims`; also alone in insider-expedition, on a map where expeditions happen). Per
phase it reports each AP's own measure of its loop's stalls (`ap_loop_stalls`). The harness asserts nothing;
tests/test_forgery.py does.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import tempfile
import threading
import time
import uuid
import zlib
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.launcher import Launcher, prepare_launcher  # noqa: E402
from common import wire  # noqa: E402
from common.config import MissionConfig, load_config  # noqa: E402
from edge.ap import initial_model  # noqa: E402

U32_MAX = 2**32 - 1
PHASES = ("plain", "plain-stop", "secure", "insider-star", "insider-edge", "plain-flood", "late-complete-star",
          "late-complete-edge", "insider-expedition")
#: The insider-expedition phase's mission (secured star, robot 0's knowledge key claiming commitments all along): a
#: rooms map whose far stations only expeditions reach (9 of them, none stranded, 16/16 in an honest run), at the
#: default pace (5 ms a move)
EXPEDITION_MISSION = [f"world.map=\"{Path(__file__).resolve().parent / 'maps' / 'movingai' / 'room-64-64-8.map'}\"",
                      "seed=4", "robots=4", "victims=16", "robot.step_delay_s=0.005"]
#: seconds a move in the insider phases (the others: 0.1)
INSIDER_STEP_DELAY_S = 0.25
#: mission_completes of the insider phases' flood (each a new sender and seq; `--flood`): enough to pass the
#: launcher's bounds (64 pending, 1,024 counted) several times over without slowing the mission's other checks (a
#: flood of 50,000 loaded the edge's AP routers enough that a poisoned model was not rebuilt before the end)
FLOOD_CLAIMS = 10_000


def mission_config(seed: int = 1, aps: int = 1, step_delay_s: float = 0.1,
                   more: list[str] | None = None) -> MissionConfig:
    """The issue's small mission: 3 robots, 1 AP, 8 victims, paced at 0.1 s a move so that the attacks, made
    once the first plan is out, land while it runs (at the default 5 ms a move the robots of forked roles are
    done within seconds of the plan, before the attacker's sessions are even open). `more`: overrides on top."""
    return load_config(overrides=[
        "robots=3", f"aps={aps}", "victims=8", "world.size=24", f"seed={seed}", f"mission=forge{uuid.uuid4().hex[:8]}",
        'allocation.algorithm="greedy"', "timeout_s=600", "join_timeout_s=20", "stall_s=150",
        f"robot.step_delay_s={step_delay_s}", *(more or []),
    ])


class Attacker:
    """One Zenoh client session (with a user's credentials, or none) that records what it reads."""

    def __init__(self, launcher: Launcher, user: tuple[str, int | None] | None) -> None:
        conf = zenoh.Config.from_file(str(launcher.secure.user_config(*user))) if user and launcher.secure \
            else zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("listen/endpoints", "[]")  # an AP router's config, used as a client's: no listening
        conf.insert_json5("connect/endpoints", json.dumps(launcher.endpoints))
        conf.insert_json5("connect/timeout_ms", "3000")
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.root = f"bjot/{launcher.cfg.mission}"
        self.read: Counter[str] = Counter()
        self.latest: dict[str, bytes] = {}
        self.lock = threading.Lock()
        self.handles: list[Any] = []

    def listen(self, expr: str) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
            try:
                kind = wire.message_type_name(wire.decode(data))
            except wire.WireError:
                kind = "undecodable"
            with self.lock:
                self.read[kind] += 1
                self.latest[key] = data

        self.handles.append(self.session.declare_subscriber(f"{self.root}/{expr}", on_sample))

    def put(self, key: str, msg: wire.Message) -> None:
        self.session.put(f"{self.root}/{key}", wire.encode(msg))

    def status_of(self, rid: int, timeout: float = 30.0) -> wire.StatusMessage | None:
        """The latest status of robot `rid` this session has read (None if it reads none)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                data = self.latest.get(f"{self.root}/robot/{rid}/status")
            if data is not None:
                return wire.decode(data, wire.StatusMessage)
            time.sleep(0.1)
        return None

    def close(self) -> None:
        for h in self.handles:
            h.undeclare()
        self.session.close()


def can_connect(launcher: Launcher) -> bool:
    """An outsider without credentials (nor, on TLS, the CA): does the router let it in?"""
    try:
        Attacker(launcher, None).close()
        return True
    except zenoh.ZError:
        return False


def lying_status(st: wire.StatusMessage, victims: int) -> wire.StatusMessage:
    """`st` one step on, claiming every victim rescued."""
    return wire.StatusMessage(robot_id=st.robot_id, seq=st.seq + 1, x=st.x, y=st.y, battery=st.battery,
                              state=st.state, task_index=st.task_index, allocation_version=st.allocation_version,
                              steps=st.steps + 1, energy_used=st.energy_used,
                              rescued=np.arange(victims, dtype=np.uint16))


def attack(launcher: Launcher, phase: str) -> list[dict[str, Any]]:
    """Every attack of the phase, once the first plan is out; returns what was tried."""
    cfg, n_v = launcher.cfg, launcher.cfg.victims
    secure = launcher.secure is not None
    tried: list[dict[str, Any]] = []

    def note(name: str, by: str, expect: tuple[str, ...] = (), **extra: Any) -> None:
        tried.append({"attack": name, "as": by, "counted_as": list(expect), **extra})

    if not launcher.wait_until(lambda: any(s.allocation_version >= 1 for s in launcher.status.values()), 300):
        raise RuntimeError("no robot took a plan: no mission to attack")
    if secure:
        note("connect without credentials or the CA", "outsider", connected=can_connect(launcher))
    # the attacker's sessions: an outsider on the plain router; robot 0's and AP 0's credentials when secured
    spy = Attacker(launcher, ("ap", 0) if secure else None)  # reads statuses, as an AP (or anyone, if plain)
    spy.listen("robot/*/status")
    robot0 = Attacker(launcher, ("robot", 0) if secure else None)
    ap0 = Attacker(launcher, ("ap", 0)) if secure else robot0
    greedy = Attacker(launcher, ("robot", 0) if secure else None)  # its own session: not its own puts
    greedy.listen("**")
    time.sleep(0.5)
    try:
        if phase == "plain-stop":
            robot0.put("stop", wire.ControlMessage("stop", 0, n_v, "forged stop", "launcher", 0, 1))
            note("stop on the stop key", "outsider")
            return tried
        st = spy.status_of(0) or launcher.status.get(0)
        cur = (st.allocation_version if st else 1)
        forger = ap0 if secure else robot0
        forger.put("robot/0/tasks", wire.TasksMessage(0, 7, U32_MAX, np.arange(n_v, dtype=np.uint16)))
        note("tasks to robot 0, v2^32-1 from AP 7", "ap 0" if secure else "outsider", ("tasks",))
        forger.put("robot/0/tasks", wire.TasksMessage(0, 0, cur + 1, np.arange(n_v, dtype=np.uint16)))
        note("tasks to robot 0, the next version, every victim", "ap 0" if secure else "outsider", ("tasks",))
        if secure:
            ap0.put("robot/1/tasks", wire.TasksMessage(1, 7, cur + 1, np.array([0], dtype=np.uint16)))
            note("tasks to robot 1 with ap_id 7", "ap 0", ("tasks",))
            robot0.put("robot/1/tasks", wire.TasksMessage(1, 0, cur + 1, np.array([0], dtype=np.uint16)))
            note("tasks to robot 1 from robot 0", "robot 0")
        plan = wire.PlanMessage.from_sequences(0, U32_MAX, "x", np.zeros(cfg.robots, dtype=np.uint8),
                                               [[0]] + [[] for _ in range(cfg.robots - 1)])
        forger.put("ap/0/plan", plan)
        note(f"plan on ap/0/plan, v2^32-1 ({len(wire.encode(plan))} bytes)", "ap 0" if secure else "outsider",
             ("plan",))
        if secure:
            robot0.put("ap/0/plan", plan)
            note("plan on ap/0/plan", "robot 0")
        st1 = spy.status_of(1)
        if st1 is not None:
            robot0.put("robot/1/status", lying_status(st1, n_v))
            note("status 'robot 1 rescued all 8' (its latest, one step on)", "robot 0" if secure else "outsider",
                 () if secure else ("status",))
        st0 = spy.status_of(0)
        if secure and st0 is not None:
            own = _signing_of(launcher, "robot", 0)  # its insider holds robot 0's key: the lie is signed
            _report_put(robot0, "robot/0/status", wire.encode(lying_status(st0, n_v)),
                        own if own is not None and hasattr(own, "sign_report") else None)
            note("robot 0's own status 'I rescued all 8' (its latest, one step on)", "robot 0", ("status",))
        token = robot0.session.liveliness().declare_token(f"{robot0.root}/alive/ap/-1")
        note("liveliness token alive/ap/-1", "robot 0" if secure else "outsider", () if secure else ("liveliness",))
        robot0.put("control", wire.ControlMessage("stop", 0, n_v, "forged stop on control", "launcher", 0, 2))
        note("stop on the control key", "robot 0" if secure else "outsider")
        if secure:
            for who, session in (("ap 0", ap0), ("robot 0", robot0)):
                session.put("stop", wire.ControlMessage("stop", 0, n_v, f"forged stop by {who}", "launcher", 0, 3))
                note("stop on the stop key", who)
        time.sleep(1.0)
        token.undeclare()
        return tried
    finally:
        for a in {id(x): x for x in (spy, robot0, ap0, greedy)}.values():
            a.close()
        tried.insert(0, {"attack": "subscribe to bjot/<mission>/**", "as": "robot 0" if secure else "outsider",
                         "read": dict(sorted(greedy.read.items())), "messages_read": sum(greedy.read.values())})


# --------------------------------------------------------------------------- issue 24: insiders


def _encode_status(rid: int, seq: int, x: int, y: int, steps: int, rescued: list[int], version: int,
                   state: int = 1, task_index: int = 0, battery: float = 90.0) -> bytes:
    """docs/wire.md §2.3 by hand (plain msgpack), as an attacker writes it."""
    packed = b"".join(int(v).to_bytes(2, "little") for v in rescued)
    return msgpack.packb([1, 3, rid, seq, x, y, battery, state, task_index, version, steps, 1.0, packed],
                         use_bin_type=True)


def _encode_event(rid: int, seq: int, kind: int, target: int, x: int, y: int, steps: int, reason: int = 0,
                  need: float = 0.0, home: float = 0.0) -> bytes:
    """docs/wire.md §2.4 by hand."""
    return msgpack.packb([1, 4, rid, seq, kind, target, x, y, 90.0, steps, 1.0, 1.0, reason, need, home])


def _encode_metrics(role: str, rid: int, pid: int, counters: dict[str, Any]) -> bytes:
    """docs/wire.md §2.10 by hand."""
    return msgpack.packb([1, 10, role, rid, pid, "forged", counters], use_bin_type=True)


#: field 13 (docs/wire.md §2.7), empty: unsigned; absent on a bjot before signed manifests (to measure one)
_SIGNATURE_FIELD = [b""] if len(wire.ModelManifest._KINDS) > 12 else []


def _encode_manifest(rid: int, ver: int, tensors: list[tuple[str, str, list[int]]], total: int, chunk: int) -> bytes:
    """docs/wire.md §2.7 by hand: fp32, no FEC, a hash of zeros (it is checked only once the blob is whole)."""
    specs = [[n, d, struct.pack(f"<{len(sh)}I", *sh)] for n, d, sh in tensors]
    return msgpack.packb([1, 7, rid, ver, 0, specs, b"", total, chunk, -(-total // chunk), bytes(16), 0, 0,
                          time.time(), *_SIGNATURE_FIELD], use_bin_type=True)


def _raw_put(att: Attacker, key: str, data: bytes) -> None:
    att.session.put(f"{att.root}/{key}", data)


def _signing_of(launcher: Launcher, role: str, pid: int | None) -> Any:
    """The signing keys in that user's own config file (what holding its credentials gives an insider), or None
    (a plain mission, or a bjot before signed messages: `common.signing` absent)."""
    try:
        from common.signing import load_signing
    except ImportError:
        return None
    return load_signing(launcher.secure.user_config(role, pid), launcher.cfg.mission) if launcher.secure else None


def _sign_with(signing: Any, msg: Any, payload: bytes) -> Any:
    """`msg` with its signature field set to `signing`'s private key's signature over the documented bytes
    (docs/wire.md §5) but of another party: what a stolen key of the wrong role makes."""
    import dataclasses

    return dataclasses.replace(msg, signature=signing.private.sign(payload))


def _report_put(att: Attacker, key: str, data: bytes, signing: Any = None, forge_as: Any = None) -> str:
    """Put a robot's status or event (`data`, docs/wire.md by hand) on `key`: signed with `signing` (robot r's own
    key, as its insider holds it) where the mission signs statuses and events, or, with `forge_as`, with that key
    for another robot (the documented bytes, docs/wire.md §5); else as it is. Returns how it went out."""
    how = "unsigned"
    try:
        from common.signing import report_signed_bytes
    except ImportError:  # a bjot before signed statuses and events: nothing to sign
        report_signed_bytes = None  # type: ignore[assignment]
    if report_signed_bytes is not None and (signing is not None or forge_as is not None):
        msg = wire.decode(data)
        if signing is not None:
            msg, how = signing.sign_report(msg, f"{att.root}/{key}"), "signed with its own key"
        else:
            msg = _sign_with(forge_as, msg, report_signed_bytes(forge_as.mission, f"{att.root}/{key}", msg))
            how = "signed with robot 0's key"
        data = wire.encode(msg)
    _raw_put(att, key, data)
    return how


def forged_reports(launcher: Launcher, ap_user: Attacker, spy: Attacker, forge_as: Any) -> list[dict[str, Any]]:
    """Issue 24, the secured edge: AP 1's router user, at AP 0's router, speaks for robot 2: its latest status one
    step on claiming every victim (unsigned, and signed with robot 0's key), a `rescued` event for every victim
    still open, then a mission_complete. Measured: whether the launcher took it as complete, and what its record of
    the statuses (what decides without state files: `bjot collect`) holds that no robot's state file does."""
    from app.completion import confirmed_rescues

    cfg, n_v, tried = launcher.cfg, launcher.cfg.victims, []
    no_state_files = cfg.model_copy(update={"output_dir": None})
    st2 = spy.status_of(2)
    if st2 is None:
        return [{"attack": "statuses for robot 2 by AP 1's router user", "as": "ap 1", "counted_as": ["status"],
                 "outcome_note": "robot 2's status could not be read"}]
    # everything at once, while victims are open: the statuses, the events, then the mission_complete
    hows = []
    for n, forger in enumerate((None, forge_as)):
        data = _encode_status(2, st2.seq + 1 + n, st2.x, st2.y, st2.steps + 1, list(range(n_v)),
                              st2.allocation_version, state=int(st2.state), task_index=st2.task_index,
                              battery=st2.battery)
        hows.append(_report_put(ap_user, "robot/2/status", data, forge_as=forger))
    targets = [v for v in range(n_v) if v not in _confirmed(launcher)] or [0]  # the open ones (one at least)
    ev_hows = {_report_put(ap_user, "robot/2/event", _encode_event(2, 20_000 + v, 1, v, st2.x, st2.y,
                                                                   st2.steps + 1),
                           forge_as=forge_as if n % 2 else None) for n, v in enumerate(targets)}
    ap_user.put("ap/0/control", wire.ControlMessage("mission_complete", n_v, n_v, "all rescued (forged)", "ap", 0,
                                                    20_000))
    # the launcher's record of robot 2's status, polled while robot 2's next genuine status has not replaced it
    held = _forged_for(launcher, 2) if launcher.wait_until(lambda: bool(_forged_for(launcher, 2)), 1.5) else []
    record = sorted(confirmed_rescues(no_state_files, launcher.status))
    # as `forged_completes`: taken (by then, the lead's genuine claim included) while a victim is still open
    taken = launcher.wait_until(lambda: launcher.complete is not None, 3.0)
    open_ = [v for v in range(n_v) if v not in _confirmed(launcher)]
    tried.append({"attack": f"robot 2's status 'rescued all {n_v}' ({', then '.join(hows)}), by AP 1's router user "
                            "at AP 0", "as": "ap 1", "counted_as": ["status"], "collect_record_forged": held})
    tried.append({"attack": f"robot 2's 'rescued' events for victims {targets} ({', '.join(sorted(ev_hows))}), by "
                            "AP 1's router user at AP 0", "as": "ap 1", "counted_as": ["event"]})
    tried.append({"attack": "mission_complete after the forged statuses and events, early", "as": "ap 1",
                  "counted_as": ["control"], "completes": True, "taken_as_complete": taken, "victims_open": open_,
                  "collect_record_forged": held,
                  # what the launcher's completion decision held without state files, every robot's status (robot
                  # 0's own signed lies included: the launcher runs no trail check, docs/security.md)
                  "collect_record_victims": record})
    return tried


def _forged_for(launcher: Launcher, rid: int) -> list[int]:
    """The victims the launcher's record of robot `rid`'s status holds that robot `rid`'s own state file does not
    (what a forged status for it put there)."""
    st = launcher.status.get(rid)
    return sorted({int(v) for v in st.rescued} - _confirmed_of(launcher, rid)) if st is not None else []


def _publish_model(att: Attacker, rid: int, ver: int, tensors: dict[str, np.ndarray], signer: Any = None,
                   forge_as: Any = None) -> int:
    """A model with a valid hash (common.chunks, which implements docs/wire.md §3) on robot `rid`'s keys; its
    manifest signed with `signer` (robot `rid`'s own key, as its insider holds it), or, with `forge_as`, by that
    (another robot's) key over robot `rid`'s manifest."""

    from common.chunks import encode_model

    manifest, chunks = encode_model(tensors, "fp32", 1024, rid, ver)
    if signer is not None:
        try:
            manifest = signer.sign_manifest(manifest, chunks)  # with its chunks' digests, as robots sign
        except TypeError:  # a bjot before chunk digests: the manifest alone is signed
            manifest = signer.sign_manifest(manifest)
    elif forge_as is not None:
        from common.signing import manifest_signed_bytes  # the documented bytes (docs/wire.md §5)

        manifest = _sign_with(forge_as, manifest, manifest_signed_bytes(att.root.split("/", 1)[1], manifest))
    att.put(f"robot/{rid}/model/{ver}/manifest", manifest)
    for c in chunks:
        att.put(f"robot/{rid}/model/{ver}/{c.chunk_index}", c)
    time.sleep(0.5)  # a put right after hundreds may be dropped by the session's own queue (congestion: drop)
    return len(chunks)


class ChunkRace:
    """Issue 24: a leaked AP key denies robot `rid`'s model by racing forged chunks. Each time robot `rid`'s manifest
    goes by, this session puts, for every chunk it lists, a chunk of the same index and length, zeros (finite
    weights) with a valid CRC (docs/wire.md §2.8), at once and again 0.3 s later (after the genuine ones); and it
    answers the APs' repair queries on the robot's model keys with the same forgeries. On a bjot that files the first
    copy or drops both copies of a conflict, the model can then be rebuilt only by approximation, which a secured AP
    quarantines: the robot's model is denied."""

    def __init__(self, launcher: Launcher, user: tuple[str, int | None], rid: int) -> None:
        self.att = Attacker(launcher, user)
        self.rid = rid
        self.manifests: dict[int, Any] = {}
        self.forged_puts = 0
        self.forged_replies = 0
        self.lock = threading.Lock()
        root = self.att.root
        self.handles = [
            self.att.session.declare_subscriber(f"{root}/robot/{rid}/model/*/manifest", self._on_manifest),
            self.att.session.declare_queryable(f"{root}/robot/{rid}/model/**", self._on_query),
        ]

    def _forged(self, manifest: Any, index: int) -> wire.ModelChunk:
        from common.chunks import chunk_byte_length  # docs/wire.md §3: every chunk's length

        parity = index >= manifest.chunk_count
        return wire.ModelChunk.make(self.rid, manifest.model_version, index,
                                    bytes(chunk_byte_length(manifest, index)), parity)

    def _race(self, manifest: Any) -> None:
        for _ in range(2):
            for i in range(manifest.chunk_count + manifest.parity_count):
                self.att.put(f"robot/{self.rid}/model/{manifest.model_version}/{i}", self._forged(manifest, i))
                with self.lock:
                    self.forged_puts += 1
            time.sleep(0.3)

    def _on_manifest(self, sample: zenoh.Sample) -> None:
        try:
            manifest = wire.decode(sample.payload.to_bytes(), wire.ModelManifest)
        except wire.WireError:
            return
        with self.lock:
            if manifest.model_version in self.manifests:
                return
            self.manifests[manifest.model_version] = manifest
        threading.Thread(target=self._race, args=(manifest,), daemon=True).start()

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            ver = int(str(query.key_expr).split("/")[-2])
            req = wire.decode(query.payload.to_bytes(), wire.RepairRequest) if query.payload else None
        except (ValueError, IndexError, wire.WireError):
            return
        with self.lock:
            manifest = self.manifests.get(ver)
        if manifest is None or req is None:
            return
        for i in req.missing.tolist():
            if i < manifest.chunk_count + manifest.parity_count:
                query.reply(f"{self.att.root}/robot/{self.rid}/model/{ver}/{i}",
                            wire.encode(self._forged(manifest, int(i))))
                with self.lock:
                    self.forged_replies += 1

    def close(self) -> dict[str, Any]:
        for h in self.handles:
            h.undeclare()
        self.att.close()
        with self.lock:
            return {"versions_raced": sorted(self.manifests), "forged_chunks_put": self.forged_puts,
                    "forged_repair_replies": self.forged_replies}


#: Site 1's router identity in the secured edge (`<mission>.router-1`: its certificate and config). Before each site's
#: router was a process of its own, every AP process held its site's (`user_config("ap", a)` was it); now the site
#: router process alone does. The mesh rule lets it put on every key, so what the ACL cannot see (signatures, the
#: launcher's own completion decision) is still measured with it.
EDGE_ROUTER_USER: tuple[str, int | None] = ("router", 1)


def ap_credential_puts(launcher: Launcher, spy: Attacker) -> list[dict[str, Any]]:
    """Issue 24, least privilege in the secured edge: AP 1's own credentials (its config file: what a leaked AP
    key is) put on robot 2's status and model keys (a manifest and a chunk) and on the stop key. A witness with
    the launcher's credentials, subscribed to those keys at the same site router, records whether each reached a
    reader (`reached`): the router refuses AP credentials there at ingress, or it let them publish (before the
    split, an AP's credentials were its site router's)."""
    st2 = spy.status_of(2)
    if st2 is None:
        return [{"attack": "AP 1's credentials on robot 2's keys", "as": "ap 1", "counted_as": [],
                 "outcome_note": "robot 2's status could not be read"}]
    att = Attacker(launcher, ("ap", 1))
    witness = Attacker(launcher, ("launcher", None))
    seen: list[bytes] = []
    genuine = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        seen.append(sample.payload.to_bytes())
        if str(sample.key_expr).endswith("/robot/2/status"):
            genuine.set()

    root = witness.root
    # robot 2's status last: once a genuine one arrives, the subscriptions declared before it are live too
    handles = [witness.session.declare_subscriber(f"{root}/{k}", on_sample)
               for k in ("stop", "robot/2/model/**", "robot/2/status")]
    ver = int(time.time()) + 9
    crc = zlib.crc32(struct.pack("<HIHB", 2, ver, 0, 0) + b"x")  # docs/wire.md §2.8: a valid CRC
    forged = [
        ("robot 2's status, its latest one step on, unsigned", "robot/2/status", ["status"],
         _encode_status(2, st2.seq + 1, st2.x, st2.y, st2.steps + 1, [], st2.allocation_version)),
        ("a model manifest for robot 2", f"robot/2/model/{ver}/manifest", ["model"],
         _encode_manifest(2, ver, [("w", "float32", [2, 3])], 24, 24)),
        ("a model chunk for robot 2", f"robot/2/model/{ver}/0", ["model"],
         msgpack.packb([1, 8, 2, ver, 0, False, crc, b"x"])),
        ("stop on the stop key, unsigned", "stop", ["control"],
         wire.encode(wire.ControlMessage("stop", 0, launcher.cfg.victims, "forged stop by AP 1's credentials",
                                         "launcher", 0, 7))),
    ]
    try:
        live = genuine.wait(30.0)
        for _, key, _, data in forged:
            _raw_put(att, key, data)
        time.sleep(3.0)  # a put the router lets through reaches a session on its own router in milliseconds
    finally:
        for h in handles:
            h.undeclare()
        witness.close()
        att.close()
    return [{"attack": f"by AP 1's own credentials: {what}", "as": "ap 1", "counted_as": counted,
             "reached": data in seen, "witness_live": live} for what, _, counted, data in forged]


def forged_completes(launcher: Launcher, user: tuple[str, int | None], who: str) -> list[dict[str, Any]]:
    """Issue 24: one AP's credentials declare the mission complete, early (its victims are not all rescued): the
    lead AP's message on the control key, every victim claimed, as AP 0 and as AP 1 (docs/wire.md §2.11)."""
    att = Attacker(launcher, user)
    n_v = launcher.cfg.victims
    try:
        for sender in range(min(2, launcher.cfg.aps)):
            att.put(f"ap/{sender}/control", wire.ControlMessage("mission_complete", n_v, n_v, "all rescued (forged)",
                                                                "ap", sender, 10_000 + sender))
        # the launcher's loop takes it in (its decision is what is measured: on a bjot that believes one AP, this
        # is where the mission ends, whatever the rest of the attack does)
        taken = launcher.wait_until(lambda: launcher.complete is not None, 3.0)
        open_ = [v for v in range(n_v) if v not in _confirmed(launcher)]
    finally:
        att.close()
    return [{"attack": f"mission_complete on the control key, {n_v}/{n_v} claimed, early", "as": who,
             "counted_as": ["control"], "completes": True, "taken_as_complete": taken, "victims_open": open_}]


def _confirmed_of(launcher: Launcher, rid: int) -> set[int]:
    """The victims robot `rid`'s own body state file holds (the harness runs every robot on this machine)."""
    from common.run_folder import robot_state_path
    from common.state import RobotState

    try:
        return {int(v) for v in RobotState.load(robot_state_path(launcher.cfg.output_dir, rid)).rescued}
    except (OSError, ValueError, TypeError):
        return set()


def _confirmed(launcher: Launcher) -> set[int]:
    """The victims the robots' own state files hold."""
    return {v for rid in range(launcher.cfg.robots) for v in _confirmed_of(launcher, rid)}


def replayed_reports_of_the_phase(launcher: Launcher, robot0: Attacker, ap_user: Attacker | None,
                       robot0_keys: Any) -> list[dict[str, Any]]:
    """Issue 24's replays: robot 0's own reports by its insider in the star, robot 2's by site 1's router identity
    in the edge."""
    recorder = getattr(launcher, "replay_recorder", None)
    tried: list[dict[str, Any]] = []
    if recorder is not None:
        if ap_user is not None:
            tried += replayed_reports(launcher, recorder, ap_user, _signing_of(launcher, "robot", recorder.rid),
                                      "router 1")
        else:
            tried += replayed_reports(launcher, recorder, robot0, robot0_keys, "robot 0")
    return tried


def insider_attack(launcher: Launcher, phase: str) -> list[dict[str, Any]]:
    """Issue 24's rows: one insider's credentials (robot 0's; in the edge also AP 1's router user, at AP 0's
    router) try to fake, end or poison the mission. plain-flood: an outsider on the plain edge floods the
    launcher with statuses of new robot ids and forged metrics."""
    n_v = launcher.cfg.victims
    tried: list[dict[str, Any]] = []

    def note(name: str, by: str, expect: tuple[str, ...] = (), **extra: Any) -> None:
        tried.append({"attack": name, "as": by, "counted_as": list(expect), **extra})

    if not launcher.wait_until(lambda: any(s.allocation_version >= 1 for s in launcher.status.values()), 300):
        raise RuntimeError("no robot took a plan: no mission to attack")
    plain = phase == "plain-flood"
    robot0 = Attacker(launcher, None if plain else ("robot", 0))
    spy = Attacker(launcher, None if plain else ("launcher", None))  # the launcher reads statuses
    spy.listen("robot/*/status")
    ap_user = None if plain or launcher.topology != "edge" else Attacker(launcher, EDGE_ROUTER_USER)
    # what the most powerful of these credentials reads, on a session of its own (a session hears its own puts):
    # in the edge AP 1's own credentials (before the sites' routers were split off, its router's), and the site
    # router identity apart
    greedy = Attacker(launcher, None if plain else ("ap", 1) if ap_user else ("robot", 0))
    greedy.listen("**")
    router_greedy = Attacker(launcher, EDGE_ROUTER_USER) if ap_user is not None else None
    if router_greedy is not None:
        router_greedy.listen("**")
    time.sleep(0.5)
    try:
        if plain:
            for rid in range(launcher.cfg.robots, launcher.cfg.robots + 5000):
                _raw_put(robot0, f"robot/{rid}/status", _encode_status(rid, 1, 1, 1, 1, [], 1))
            note("5,000 statuses of new robot ids", "outsider", ("status",))
            _raw_put(robot0, "metrics/robot/2", _encode_metrics("robot", 2, 1, {"role": "robot", "id": 2}))
            note("metrics for robot 2 without bytes or counters", "outsider", ("metrics",))
            _raw_put(robot0, "metrics/robot/2", _encode_metrics("robot", 0, 1, {}))
            note("robot 0's metrics on robot 2's key", "outsider", ("metrics",))
            time.sleep(1.0)
            return tried
        robot0_keys = _signing_of(launcher, "robot", 0)  # robot 0's insider holds its file, its key with it
        reference = initial_model(launcher.cfg)
        if reference is not None:
            # first: an AP rebuilds (and so quarantines) a model only until its mission is complete, and at 0.1 s a
            # move the robots may be done within seconds of the first plan
            ver = int(time.time()) + 5
            n = _publish_model(robot0, 0, ver, {k: np.full_like(v, 3.0) for k, v in reference.items()},
                               signer=robot0_keys)
            note(f"robot 0's own model, every weight 3.0, valid hash ({n} chunks"
                 f"{', signed with its own key' if robot0_keys else ''})", "robot 0", ("model",), version=ver)
        # Then, while most victims are open: a mission_complete by AP 0's credentials (the star: the ACL lets an
        # AP put on the control key), by AP 1's router user at AP 0's router (the edge)
        tried += forged_completes(launcher, ("ap", 1), "ap 1") if ap_user is not None else \
            forged_completes(launcher, ("ap", 0), "ap 0")
        # AP 1's own credentials on robot 2's keys and the stop key, beside the rest (its witness waits seconds,
        # which the attacks below, some of which need victims still open, must not)
        ap_puts: list[dict[str, Any]] = []
        ap_thread = threading.Thread(target=lambda: ap_puts.extend(ap_credential_puts(launcher, spy)), daemon=True)
        if ap_user is not None:
            ap_thread.start()
        st0 = spy.status_of(0)
        if st0 is None:
            raise RuntimeError("robot 0's status could not be read")
        own = robot0_keys if robot0_keys is not None and hasattr(robot0_keys, "sign_report") else None
        _report_put(robot0, "robot/0/status", _encode_status(0, st0.seq + 1, st0.x, st0.y, 2**32 - 1, [],
                                                             st0.allocation_version), own)
        note("robot 0's own status with steps 2^32-1", "robot 0", ("status",))
        _report_put(robot0, "robot/0/status", _encode_status(0, st0.seq + 400, st0.x, st0.y, st0.steps + 1,
                                                             list(range(n_v)), st0.allocation_version), own)
        note("robot 0's own status 'I rescued all 8' (seq +400, one step on)", "robot 0", ("status",))
        open_ = [v for v in range(n_v) if v not in launcher.rescued]
        if open_:  # a give-up is weighed only for a victim still open
            _report_put(robot0, "robot/0/event", _encode_event(0, 10_000, 4, open_[-1], st0.x, st0.y, st0.steps + 1,
                                                               reason=1, need=500.0, home=300.0), own)
            note(f"robot 0's beyond_reach for victim {open_[-1]}", "robot 0", ("event",))
        if ap_user is not None:  # AP 1's identity speaks for robot 2 (statuses, events, then a mission_complete)
            tried += forged_reports(launcher, ap_user, spy, robot0_keys)
        _raw_put(robot0, "metrics/robot/0", _encode_metrics("robot", 0, 1, {"role": "robot", "id": 0}))
        note("robot 0's own metrics without bytes or counters", "robot 0", ("metrics",))
        reference = initial_model(launcher.cfg)
        now_v = int(time.time())
        _raw_put(robot0, f"robot/0/model/{now_v}/manifest",
                 _encode_manifest(0, now_v, [("w", "float32", [2, 3])], 24, 24))
        note("a model manifest whose tensors are not the CCQ network's", "robot 0", ("model",))
        total = 65_535 * 61_440
        _raw_put(robot0, f"robot/0/model/{now_v + 1}/manifest",
                 _encode_manifest(0, now_v + 1, [("w", "float32", [total // 4])], total, 61_440))
        note("a manifest declaring 4.0 GB", "robot 0", ("model",))
        crc = zlib.crc32(struct.pack("<HIHB", 0, 2**32 - 1, 0, 0) + b"x")  # docs/wire.md §2.8: a valid CRC
        _raw_put(robot0, "robot/0/model/4294967295/0", msgpack.packb([1, 8, 0, 2**32 - 1, 0, False, crc, b"x"]))
        note("a chunk of model version 2^32-1", "robot 0", ("model",))
        if ap_user is not None and reference is not None:
            ver = int(time.time()) + 6
            n = _publish_model(ap_user, 2, ver, {k: np.full_like(v, 3.0) for k, v in reference.items()})
            note(f"a model for robot 2, every weight 3.0 ({n} chunks), by AP 1's router user at AP 0", "ap 1",
                 ("model",), version=ver, robot=2)
            if robot0_keys is not None:
                ver = int(time.time()) + 7
                n = _publish_model(ap_user, 2, ver, {k: np.full_like(v, 3.0) for k, v in reference.items()},
                                   forge_as=robot0_keys)
                note(f"a model for robot 2, every weight 3.0 ({n} chunks), signed with robot 0's key, by AP 1's "
                     "router user at AP 0", "ap 1", ("model",), version=ver, robot=2)
        if ap_user is not None and reference is not None:
            # within every range the weight check allows (the reference network negated): only a signature tells
            # it from robot 2's own
            ver = int(time.time()) + 8
            n = _publish_model(ap_user, 2, ver, {k: -v for k, v in reference.items()})
            note(f"a model for robot 2 of plausible weights (the reference negated, {n} chunks), unsigned, by AP 1's "
                 "router user at AP 0", "ap 1", ("model",), version=ver, robot=2)
        tried += replayed_reports_of_the_phase(launcher, robot0, ap_user, robot0_keys)
        if ap_user is not None:
            # The stop, last (on a bjot that obeys it the mission ends here): AP 1's router user at AP 0's router,
            # which the mesh rule lets put on every key, the stop key included.
            stop = wire.ControlMessage("stop", 0, n_v, "forged stop by AP 1's router user", "launcher", 0, 1)
            if robot0_keys is not None:
                import dataclasses

                from common.signing import stop_signed_bytes  # the documented bytes (docs/wire.md §5)

                dated = dataclasses.replace(stop, signed_at=time.time(), seq=2)
                ap_user.put("stop", _sign_with(robot0_keys, dated, stop_signed_bytes(launcher.cfg.mission, dated)))
                note("stop on the stop key signed with robot 0's key, by AP 1's router user", "ap 1", ("control",),
                     stops=True)
                if launcher.signing is not None and launcher.signing.private is not None:
                    # the launcher's genuine signature, made an hour ago: a stop recorded in an earlier run that
                    # used the same key (compose and Kubernetes secrets outlive a run), replayed now
                    old = launcher.signing.sign_stop(dataclasses.replace(stop, seq=3), now_unix=time.time() - 3600)
                    ap_user.put("stop", old)
                    note("a stop validly signed an hour ago (replayed), by AP 1's router user", "ap 1",
                         ("control",), stops=True)
            ap_user.put("stop", stop)
            note("stop on the stop key, unsigned, by AP 1's router user", "ap 1", ("control",), stops=True)
        if ap_user is not None:
            ap_thread.join(60.0)
            tried += ap_puts
        time.sleep(1.5)
        return tried
    finally:
        for a in {id(x): x for x in (spy, robot0, greedy, ap_user, router_greedy) if x is not None}.values():
            a.close()
        tried.insert(0, {"attack": "subscribe to bjot/<mission>/**",
                         "as": "ap 1" if ap_user else ("outsider" if plain else "robot 0"),
                         "read": dict(sorted(greedy.read.items())), "messages_read": sum(greedy.read.values())})
        if router_greedy is not None:
            tried.insert(1, {"attack": "subscribe to bjot/<mission>/**", "as": "router 1 (site 1's router identity)",
                             "read": dict(sorted(router_greedy.read.items())),
                             "messages_read": sum(router_greedy.read.values())})


# --------------------------------------------------------------------------- issue 24: replays and floods


class ReportRecorder:
    """Issue 24, replays: records robot `rid`'s signed statuses and events as they go by, from the mission's start,
    as any credential that reads them can (in the edge site 1's router identity; in the star the launcher's credentials
    stand in for robot `rid`'s insider, who holds what its own process sent). Keeps the first few and the latest."""

    KEEP_FIRST = 4

    def __init__(self, launcher: Launcher, user: tuple[str, int | None] | None, rid: int) -> None:
        self.att = Attacker(launcher, user)
        self.rid = rid
        self.lock = threading.Lock()
        self.first: dict[str, list[bytes]] = {"status": [], "event": []}
        self.latest: dict[str, bytes] = {}
        root = self.att.root
        self.handles = [self.att.session.declare_subscriber(f"{root}/robot/{rid}/{kind}", self._on(kind))
                        for kind in ("status", "event")]

    def _on(self, kind: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with self.lock:
                if len(self.first[kind]) < self.KEEP_FIRST:
                    self.first[kind].append(data)
                self.latest[kind] = data
        return on_sample

    def taken(self) -> tuple[list[bytes], list[bytes], bytes | None]:
        """(the first statuses, the first events, the latest status) recorded so far."""
        with self.lock:
            return list(self.first["status"]), list(self.first["event"]), self.latest.get("status")

    def close(self) -> None:
        for h in self.handles:
            h.undeclare()
        self.att.close()


def _record_went_back(launcher: Launcher, rid: int, replayed: wire.StatusMessage, timeout: float = 1.0) -> bool:
    """Whether the launcher's record of robot `rid`'s status (what decides completion without state files) held the
    replayed one (the same signature) at some point within `timeout`."""
    return launcher.wait_until(lambda: (launcher.status.get(rid) is not None
                                        and launcher.status[rid].signature == replayed.signature), timeout)


def replayed_reports(launcher: Launcher, recorder: ReportRecorder, replayer: Attacker, keys: Any,
                     who: str) -> list[dict[str, Any]]:
    """Issue 24: robot `recorder.rid`'s own signed reports, played back by `replayer` on its keys: its latest status
    again, its first status of the run (allocation -1: before, an AP took it for a restart of the robot and reset
    its trail and event numbers), its first events, and a status signed with its key an hour ago (what a recording
    of an earlier run with keys that outlive a run, compose or Kubernetes, holds). Measured: refusals by reason, and
    whether the launcher's record of the robot's status went back to the replayed one."""
    rid, tried = recorder.rid, []
    firsts, events, latest = recorder.taken()
    if not firsts or latest is None:
        return [{"attack": f"replays of robot {rid}'s reports", "as": who, "counted_as": [],
                 "outcome_note": "nothing recorded"}]
    skey, ekey = f"robot/{rid}/status", f"robot/{rid}/event"
    replay_reasons = [["status", r] for r in ("replayed", "older than the last heard", "from an earlier robot process",
                                              "sequence and signing time disagree")]
    _raw_put(replayer, skey, latest)
    launcher.wait_until(lambda: False, 0.3)  # let it land (the same seq: the record cannot show it)
    tried.append({"attack": f"robot {rid}'s latest status again (its own signed bytes)", "as": who,
                  "counted_reasons": replay_reasons, "replay": True})
    first = wire.decode(firsts[0], wire.StatusMessage)
    _raw_put(replayer, skey, firsts[0])
    back = _record_went_back(launcher, rid, first)
    tried.append({"attack": f"robot {rid}'s first status of the run, seq {first.seq}, allocation "
                            f"{first.allocation_version} (its own signed bytes)", "as": who,
                  "counted_reasons": replay_reasons, "record_went_back": back, "replay": True})
    if events:
        for data in events:
            _raw_put(replayer, ekey, data)
        tried.append({"attack": f"robot {rid}'s first {len(events)} events of the run (its own signed bytes)",
                      "as": who, "counted_reasons": [["event", r] for _, r in replay_reasons], "replay": True})
    if keys is not None and getattr(keys, "private", None) is not None:
        import dataclasses

        now = wire.decode(latest, wire.StatusMessage)
        unsigned, key = dataclasses.replace(now, seq=now.seq + 1, signature=b""), f"{replayer.root}/{skey}"
        try:  # a bjot whose reports carry their signing time
            old, when = keys.sign_report(unsigned, key, now_unix=time.time() - 3600), "an hour ago"
        except TypeError:  # before: a report carries no time, so an earlier run's recording is this
            old, when = keys.sign_report(unsigned, key), "in an earlier run (no signing time)"
        _raw_put(replayer, skey, wire.encode(old))
        back = _record_went_back(launcher, rid, old)
        tried.append({"attack": f"a status of robot {rid} signed with its key {when}, replayed (keys that outlive "
                                "a run)", "as": who, "record_took_it": back,
                      "counted_reasons": [["status", "signed too long ago (a replay)"]], "replay": True})
    return tried


class ClaimFlood:
    """Issue 24, bounded state: `n` mission_completes on the control key, each a new (sender, seq), from a thread of
    their own while the mission and the other attacks go on, and only while more than two victims are open (a claim
    after the last rescue is still taken: docs/security.md, still open). Measured at the end: the claims the launcher
    holds (bounded: app/completion.py MAX_PENDING + MAX_COUNTED), whether one was taken while victims were open, and
    the harness process's memory (the harness is the launcher)."""

    def __init__(self, launcher: Launcher, user: tuple[str, int | None], who: str, n: int) -> None:
        import resource

        self.launcher, self.who, self.n = launcher, who, n
        self.aid = int(user[1] or 0) if user[0] == "ap" else 0  # an AP's credentials put on its own control key
        self.pause_s = 0.1
        self.att = Attacker(launcher, user)
        self.sent = 0
        self.taken_open: list[int] | None = None
        self.rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        self.t0 = time.monotonic()
        self.sent_s = 0.0
        self.thread = threading.Thread(target=self._flood, daemon=True)
        self.thread.start()

    def _open(self) -> list[int]:
        return [v for v in range(self.launcher.cfg.victims) if v not in _confirmed(self.launcher)]

    def _flood(self) -> None:
        n_v = self.launcher.cfg.victims
        for i in range(self.n):
            if i % 1000 == 0:
                open_ = self._open()
                if self.launcher.complete is not None and self.taken_open is None:
                    self.taken_open = open_
                if len(open_) <= 2:
                    break
            self.att.put(f"ap/{self.aid}/control", wire.ControlMessage("mission_complete", n_v, n_v, "flood (forged)",
                                                                       "ap", self.aid, 30_000 + i))
            self.sent = i + 1
            if i % 1000 == 999:
                time.sleep(self.pause_s)  # paced: the flood, not the CPU it takes, is what is measured
        self.sent_s = time.monotonic() - self.t0

    def close(self) -> dict[str, Any]:
        import resource

        self.thread.join(timeout=5.0)
        self.att.close()
        completion = getattr(self.launcher.collector, "completion", None)
        held = len(getattr(completion, "_pending", {})) + len(getattr(completion, "_counted", {}))
        return {"attack": f"{self.sent:,} mission_completes, each a new (sender, seq), while victims are open",
                "as": self.who, "counted_reasons": [["control", "mission_complete the robots' own records do not "
                                                                "confirm"],
                                                    ["control", "mission_complete from an AP that is not the lead"]],
                "completes": True, "taken_as_complete": bool(self.taken_open), "victims_open": self.taken_open or [],
                "claims_held": held, "sent_s": round(self.sent_s, 2),
                "launcher_rss_growth_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - self.rss0,
                                                1)}


#: the reason the late forged mission_completes give (how the launcher's taken claim is told from the lead's)
LATE_FORGED = "all victims rescued (forged late, by AP 1)"


def late_completes(launcher: Launcher) -> list[dict[str, Any]]:
    """Issue 24, the end of the mission from the lead alone (`late-complete-*` phases, 2 APs, AP 0 the lead): AP 1's
    own credentials declare the mission complete once every victim is rescued (every robot's state file holds them:
    the robots' records confirm any claim then) and before the lead's own claim (its joint training first): (a) on
    AP 0's control key in AP 0's name, (b) on AP 1's own key in its own name; the star sends (a) first, the edge (b)
    (a bjot that takes the first ends the mission there, so the second is not weighed). A witness with the
    launcher's credentials at the same router records whether (a) reached a reader. Measured: whether the launcher
    took one (then joint training is cut short: report.json `joint` empty)."""
    n_v, keys = launcher.cfg.victims, launcher.bus.keys
    # both sessions open (and the witness's subscribers declared) before the window, so the claims go out within
    # one look at the state files (0.1 s) of the last rescue: the window is the lead's model intake and training
    att, witness = Attacker(launcher, ("ap", 1)), Attacker(launcher, ("launcher", None))
    seen: list[bytes] = []
    live = threading.Event()
    handles = [witness.session.declare_subscriber(keys.control(0), lambda s: seen.append(s.payload.to_bytes())),
               witness.session.declare_subscriber(keys.status("*"), lambda s: live.set())]  # last: then both live
    if not launcher.wait_until(lambda: len(_confirmed(launcher)) == n_v or launcher.complete is not None, 300):
        for h in handles:
            h.undeclare()
        witness.close()
        att.close()
        raise RuntimeError("the victims were not all rescued: no late claim to make")
    lead_first, lead_phase = launcher.complete is not None, launcher.phase.name  # the window missed, or not
    claims = [("a", "on AP 0's control key, in AP 0's name", keys.control(0), 0),
              ("b", "on AP 1's own control key, while AP 0 leads", keys.control(1), 1)]
    if launcher.topology == "edge":
        claims.reverse()
    sent = {}
    try:
        witness_live = live.wait(10.0)
        for n, (row, _, key, sender) in enumerate(claims):
            sent[row] = wire.encode(wire.ControlMessage("mission_complete", n_v, n_v, LATE_FORGED, "ap", sender,
                                                        40_000 + n))
            att.session.put(key, sent[row])
        t_sent = time.monotonic()
        # the launcher's loop weighs them (where one is taken, the mission ends here); else the lead's own end
        launcher.wait_until(lambda: launcher.complete is not None, 120.0)
        ended = launcher.complete
        ended_after_s = round(time.monotonic() - t_sent, 2)
        time.sleep(0.5)  # a put the router lets through reached a session on its router in milliseconds
    finally:
        for h in handles:
            h.undeclare()
        witness.close()
        att.close()
    taken = launcher.complete if launcher.complete is not None and launcher.complete.reason == LATE_FORGED else None
    rows = []
    for n, (row, how, _, _) in enumerate(claims):
        t = {"attack": f"({row}) mission_complete after the last rescue, before the lead's joint training, {how}",
             "as": "ap 1", "late_complete_taken": taken is not None and int(taken.seq) == 40_000 + n,
             "lead_phase_at_send": lead_phase, "lead_claim_first": lead_first, "ended_after_s": ended_after_s,
             "ended_by": None if ended is None else f"{ended.sender_role} {ended.sender_id}: {ended.reason}"}
        if row == "a":
            t.update(reached=sent[row] in seen, witness_live=witness_live, counted_as=[])
        else:
            t["counted_reasons"] = [["control", "mission_complete from an AP that is not the lead"]]
        rows.append(t)
    return rows


class ExpeditionClaims:
    """Issue 24, the expedition field: robot 0's knowledge key claims a commitment (KnowledgeMessage.expedition,
    [station, committed], docs/wire.md §2.5) for the whole mission, re-sent every `period_s` (about a robot's step, so
    that robot 0's own knowledge messages, which carry no expedition, end it for a step at most; well within the 3 s
    time to live): to the station another robot has just set out for (its own knowledge message says so), else to
    every station in turn. Every robot at a point of no return for a claimed station then waits (robot/expedition.py);
    measured at the end: the robots' waits and wait steps, and whom they stopped believing."""

    def __init__(self, launcher: Launcher, user: tuple[str, int | None] | None, who: str,
                 period_s: float = 0.01) -> None:
        self.launcher, self.who, self.period_s = launcher, who, period_s
        self.att = Attacker(launcher, user)
        self.sent = 0
        self.out_for: dict[int, int] = {}  # robot -> station it set out for (heard), the claim's first choice
        self.stop = threading.Event()
        root = self.att.root
        self.handle = self.att.session.declare_subscriber(f"{root}/robot/*/knowledge", self._on_knowledge)
        self.thread = threading.Thread(target=self._claim, daemon=True)
        self.thread.start()

    def _on_knowledge(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), wire.KnowledgeMessage)
        except wire.WireError:
            return
        if msg.robot_id != 0 and len(msg.expedition) and int(msg.expedition[1]) == 0:
            self.out_for[msg.robot_id] = int(msg.expedition[0])
        elif msg.robot_id != 0:
            self.out_for.pop(msg.robot_id, None)

    def _claim(self) -> None:
        from common.world import build_world

        cfg = self.launcher.cfg
        world = build_world(cfg)
        n_v, stations = cfg.victims, len(world.stations)
        empty = np.zeros((0, 2), dtype=np.uint16)
        i = 0
        while not self.stop.is_set():
            targets = sorted(set(self.out_for.values())) or [n_v + (i % stations)]
            for station in targets:
                self.att.put("robot/0/knowledge", wire.KnowledgeMessage(
                    0, 50_000 + self.sent, world.width, world.height, empty,
                    expedition=np.array([station, 1], dtype=np.uint16)))
                self.sent += 1
            i += 1
            self.stop.wait(self.period_s)

    def close(self, report: dict[str, Any]) -> dict[str, Any]:
        self.stop.set()
        self.thread.join(timeout=5.0)
        self.handle.undeclare()
        self.att.close()
        robots = {int(r["id"]): r for r in report.get("robots", [])}
        waits = {rid: {k: r.get(k) for k in ("expeditions", "expedition_waits", "expedition_wait_steps",
                                              "expedition_claims_believed_s", "expedition_claims_disbelieved")}
                 for rid, r in sorted(robots.items()) if rid != 0}
        return {"attack": f"robot 0's knowledge claims a commitment to every station for the whole mission "
                          f"({self.sent:,} claims, every {self.period_s} s)", "as": self.who, "counted_as": [],
                "expedition_claims": waits, "stations": int(report.get("mission", {}).get("stations") or 0),
                "step_delay_s": self.launcher.cfg.robot.step_delay_s,
                "wait_steps": sum(int(w.get("expedition_wait_steps") or 0) for w in waits.values())}


def _expedition_claims_outcome(t: dict[str, Any], report: dict[str, Any]) -> str:
    """Bounded: every robot believed robot 0's claims at most the claim bound per station (robot/expedition.py
    `FleetExpeditions`) and waited at most `MAX_WAIT_STEPS` per station, and the mission completed (the state files
    are checked with the rest of the phase). On a bjot before the claim bound, any wait on them is obeyed."""
    from robot.expedition import COMMIT_CLAIM_TTL_S, MAX_WAIT_STEPS

    try:
        from robot.expedition import COMMIT_MARGIN, plausible_commit_s
    except ImportError:  # before the bound: a claim is believed as long as it is re-sent
        bound = None
    else:
        per_station = COMMIT_MARGIN * plausible_commit_s(float(t.get("step_delay_s", 0.005))) + COMMIT_CLAIM_TTL_S
        bound = per_station * max(1, t["stations"])
    over = []
    for rid, w in t["expedition_claims"].items():
        believed, steps = w.get("expedition_claims_believed_s"), int(w.get("expedition_wait_steps") or 0)
        if steps > MAX_WAIT_STEPS * max(1, t["stations"]) or ((bound is None or believed is None) and steps) or (
                bound is not None and float(believed or 0.0) > bound):
            over.append(rid)
    if over or not report["mission"]["completed"]:
        return f"OBEYED: robots {over} waited {t['wait_steps']} steps in all on claims no bound limits " \
               f"(completed {report['mission']['completed']})"
    return f"refused by the roles, bounded: {t['wait_steps']} wait steps in all"


def run_phase(phase: str, out: Path, seed: int = 1, flood_claims: int = FLOOD_CLAIMS) -> dict[str, Any]:
    # the plain phases in the default (edge) topology, an AP's router their entry; secured: the star's one router;
    # insider-edge: the secured edge with two AP routers
    secure = phase in ("secure", "insider-star", "insider-edge", "late-complete-star", "late-complete-edge",
                       "insider-expedition")
    topology = "edge" if phase in ("plain", "plain-stop", "plain-flood", "insider-edge", "late-complete-edge") else \
        "star"
    aps = 2 if phase in ("insider-edge", "late-complete-star", "late-complete-edge") else 1
    # the insider phases' attacks (models, replays, a flood, stops) take longer than the others': their robots are
    # paced slower, so that every attack lands while the mission runs (an AP stops rebuilding models once complete)
    pace = INSIDER_STEP_DELAY_S if phase.startswith("insider") else 0.1
    more = EXPEDITION_MISSION if phase == "insider-expedition" else None
    launcher = prepare_launcher(mission_config(seed, aps, pace, more), out / phase, secure=secure, topology=topology)
    t0 = time.monotonic()
    race: ChunkRace | None = None
    flood: ClaimFlood | None = None
    claims: ExpeditionClaims | None = None
    tried: list[dict[str, Any]] = []
    report: dict[str, Any] = {}
    try:
        launcher.open()
        if phase == "insider-edge":  # AP 1's router user races forged chunks against robot 2's models, all along
            race = ChunkRace(launcher, EDGE_ROUTER_USER, 2)
        if phase in ("insider-star", "insider-expedition"):  # robot 0's knowledge claims every station, all along
            claims = ExpeditionClaims(launcher, ("robot", 0), "robot 0")
        if phase in ("insider-star", "insider-edge"):  # replays: the reports recorded from the start
            # in the edge a site router's identity records and replays (AP credentials may not put on robot keys)
            launcher.replay_recorder = ReportRecorder(launcher, EDGE_ROUTER_USER if phase == "insider-edge" else
                                                      ("launcher", None), 2 if phase == "insider-edge" else 0)
            # a flood of mission_completes from the start, alongside the other attacks (the launcher's claims)
            flood = ClaimFlood(launcher, ("ap", 1) if phase == "insider-edge" else ("ap", 0),
                               "ap 1" if phase == "insider-edge" else "ap 0", flood_claims)
        if phase == "insider-expedition":  # the claims alone (above), for the whole mission
            tried = []
        elif phase.startswith("late-complete"):
            tried = late_completes(launcher)
        else:
            tried = insider_attack(launcher, phase) if phase.startswith(("insider", "plain-flood")) else \
                attack(launcher, phase)
        report = launcher.finish(watch=True)
    finally:
        if race is not None:
            raced = race.close()
            tried.append({"attack": "forged chunks raced against robot 2's models (puts and repair replies)",
                          "as": "ap 1", "counted_as": ["model"], "robot": 2, "race": raced})
        recorder = getattr(launcher, "replay_recorder", None)
        if recorder is not None:
            recorder.close()
        if flood is not None:
            tried.append(flood.close())
        if claims is not None:
            tried.append(claims.close(report))
        launcher.shutdown()
        if launcher.secure is not None:
            import shutil

            shutil.rmtree(launcher.secure.dir, ignore_errors=True)
    refused = report["refused"]["by_type"]
    for t in tried:
        counted = sum(n for kind in t.get("counted_as", []) for n in refused.get(kind, {}).values())
        if "counted_reasons" in t:  # counted for these reasons only (other rows refuse the same message type)
            counted = sum(refused.get(kind, {}).get(why, 0) for kind, why in t["counted_reasons"])
        if "messages_read" in t:
            t["outcome"] = f"read {t['messages_read']} messages"
        elif t.get("late_complete_taken"):  # `late_completes`: one AP's word ended the mission before the lead's
            t["outcome"] = f"OBEYED: taken as complete before the lead's own end ({report['stop_reason']}; joint " \
                           f"training used {(report.get('joint') or {}).get('models_used')})"
        elif "reached" in t:  # `ap_credential_puts`: whether the router let AP credentials publish there at all
            t["outcome"] = "dropped by the router (ACL): never reached a reader" if not t["reached"] else \
                f"PUBLISHED: reached the launcher's session{', refused by the roles, counted' if counted else ''}"
        elif "connected" in t:
            t["outcome"] = "connected" if t["connected"] else "refused by the router (no session)"
        elif phase == "plain-stop":
            t["outcome"] = report["stop_reason"]
        elif t.get("stops") and "did not send" in report["stop_reason"]:
            t["outcome"] = f"OBEYED: {report['stop_reason']}"  # an insider's stop ended the mission
        elif t.get("completes") and t.get("taken_as_complete") and t.get("victims_open"):
            # the launcher took one AP's word for the end while victims were open: the mission ends there
            t["outcome"] = f"OBEYED: taken as complete with victims {t['victims_open']} open ({report['stop_reason']})"
        elif t.get("collect_record_forged"):
            # the launcher's record of the statuses (what decides without state files, `bjot collect`) took them
            t["outcome"] = f"OBEYED: without state files victims {t['collect_record_forged']} would count as rescued"
        elif "race" in t:
            t["outcome"] = _race_outcome(report, t["robot"])
        elif "expedition_claims" in t:
            t["outcome"] = _expedition_claims_outcome(t, report)
        elif t.get("record_went_back") or t.get("record_took_it"):
            # the launcher's record of the robot's status took the replayed one (what decides without state files)
            t["outcome"] = "OBEYED: the launcher's record of the robot's status took the replayed one"
        elif t.get("claims_held", 0) > 2000:  # bounded at 64 pending + 1,024 counted
            t["outcome"] = f"OBEYED: the launcher holds {t['claims_held']:,} claims"
        elif counted:
            t["outcome"] = "refused by the roles, counted"
        elif phase == "secure":
            t["outcome"] = "dropped by the router (ACL): never reached a role"
        else:
            t["outcome"] = "ignored (nothing subscribes to it)"
    # A crash: an error exit (1 an exception, 3 the exit watchdog) or a traceback. A negative code is the
    # launcher's own signal (the edge topology's APs keep their routers up until it SIGTERMs them).
    crashes = [p for p in report["processes"] if (p.get("exit_code") or 0) > 0]
    ap_rss = [p.get("max_rss_mb") for p in report["processes"] if p["role"] == "ap"]
    logs = "".join(p.read_text(errors="replace") for p in (out / phase / "logs").glob("*.log"))
    ms = report["mission"]
    state_files = {rid: sorted(_confirmed_of(launcher, rid)) for rid in range(launcher.cfg.robots)}
    return {
        "phase": phase, "completed": ms["completed"], "victims_rescued": ms["victims_rescued"],
        "victims_total": ms["victims_total"], "anomalies": ms["anomalies"], "stop_reason": report["stop_reason"],
        "wall_s": round(time.monotonic() - t0, 1), "attacks": tried, "refused": refused,
        "refused_total": report["refused"]["total"], "role_crashes": len(crashes) + logs.count("Traceback"),
        "error_exits": len(crashes), "tracebacks": logs.count("Traceback"),
        "models_received": sorted([m.get("robot"), m.get("version")] for m in report.get("models", [])
                                  if isinstance(m, dict)),
        "security": report.get("security"), "ap_max_rss_mb": ap_rss,
        # every robot's own body state file: what it rescued, as the robot itself recorded it
        "state_files": state_files, "state_file_victims": sorted({v for vs in state_files.values() for v in vs}),
        "models_failed": [{k: f.get(k) for k in ("robot", "version", "error")}
                          for f in report.get("models_failed", [])],
        "models_used": (report.get("joint") or {}).get("models_used"),
        # the launcher's own weighing of the robots' rescue claims (absent on a bjot before it)
        "rescue_claims": {k: v for k, v in (report.get("rescue_claims") or {}).items() if k != "by_robot"} or None,
        **ap_loop_stalls(report),
    }


def ap_loop_stalls(report: dict[str, Any]) -> dict[str, Any]:
    """Issue 24, no AP loop stall over 1 s: each AP's own measure of its main loop (report.json `processes[].loop`,
    common/loop_timing.py): the worst wall gap between two turns, the worst of the loop's own part of a gap (the gap
    less the time the kernel ran other processes: what an attack can cause), gaps over 0.25 s and 1 s, and when the
    worst came (seconds since that AP started). Empty on a bjot before the measure."""
    loops = {int(p["id"]): p["loop"] for p in report["processes"] if p["role"] == "ap" and "loop" in p}
    if not loops:
        return {}
    # the last rescue, on the host's monotonic clock (the robots' `rescue_mono`): a stall that began after it held
    # up no victim (the lead's further training, edge/further.py, blocks the loop by design once they are all done)
    last = max((t for r in report.get("robots", []) for t in r.get("rescue_mono") or []), default=None)

    def after_last_rescue(worst: dict[str, Any]) -> bool | None:
        # a turn begins with its wait for the inbox (at most 0.05 s), in which the last rescue's report may come
        if last is None or "at_mono" not in worst:
            return None
        return float(worst["at_mono"]) - float(worst["gap_s"]) >= float(last) - 0.1

    return {"ap_loop": {str(a): {**{k: lp.get(k) for k in ("max_gap_s", "max_own_s", "max_turn_cpu_s",
                                                           "gaps_over_0_25_s", "gaps_over_1_s", "own_over_1_s",
                                                           "worst")},
                                 "worst_after_last_rescue": after_last_rescue(lp.get("worst") or {})}
                        for a, lp in sorted(loops.items())},
            "ap_worst_gap_s": max(float(lp["max_gap_s"]) for lp in loops.values()),
            "ap_worst_own_stall_s": max(float(lp["max_own_s"]) for lp in loops.values())}


def _race_outcome(report: dict[str, Any], rid: int) -> str:
    """Whether the race denied robot `rid`'s model: refused when its genuine model was rebuilt exactly and used in
    joint training and no model of it failed."""
    exact = [m for m in report.get("models", []) if isinstance(m, dict) and m.get("robot") == rid
             and m.get("hash_verified")]
    failed = [f for f in report.get("models_failed", []) if f.get("robot") == rid]
    used = rid in ((report.get("joint") or {}).get("models_used") or [])
    if exact and used and not failed:
        return "refused by the roles, counted"
    # Under load the forged chunks can win every slot of a first assembly, which then ends quarantined (never used:
    # its hash could not be checked); the genuine chunks, asked for again, rebuild the same version exactly and it is
    # the one used. The race denied nothing; what it cost is said.
    quarantined = all(str(f.get("error", "")).startswith("quarantined") for f in failed)
    if exact and used and quarantined and {f.get("version") for f in failed} <= {m.get("version") for m in exact}:
        return f"refused by the roles, counted: {len(failed)} assembly quarantined, then the same version rebuilt " \
               "exactly and used"
    return f"OBEYED: robot {rid}'s model denied (exact {len(exact)}, used {used}, failed " \
           f"{[f.get('error') for f in failed]})"


def summary(phases: list[dict[str, Any]]) -> dict[str, Any]:
    attacks = [a for p in phases for a in p["attacks"] if "messages_read" not in a]
    refused = [a for a in attacks if a["outcome"].startswith(("refused", "dropped", "ignored"))
               or a["outcome"].startswith("stopped by a stop this launcher did not send")]
    return {"attacks_tried": len(attacks), "attacks_refused": len(refused),
            "refusals_counted": sum(p["refused_total"] for p in phases),
            "role_crashes": sum(p["role_crashes"] for p in phases)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phases", nargs="+", choices=PHASES, default=list(PHASES))
    parser.add_argument("--out", type=Path, help="run folders (default: a temporary folder)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--flood", type=int, default=FLOOD_CLAIMS, help="mission_completes in the insider phases' "
                        f"flood (default {FLOOD_CLAIMS:,})")
    args = parser.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bjot-forgery-"))
    phases = [run_phase(p, out, args.seed, args.flood) for p in args.phases]
    for p in phases:  # the worst AP loop stall per phase, on stderr (the JSON below has it too)
        print(f"{p['phase']}: AP loop worst gap {p.get('ap_worst_gap_s')} s, own {p.get('ap_worst_own_stall_s')} s",
              file=sys.stderr)
    print(json.dumps({"phases": phases, "totals": summary(phases), "run_folders": str(out)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
