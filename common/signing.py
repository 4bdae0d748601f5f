"""End-to-end signatures where the ACL cannot see (issue 24): the operator's stop and each robot's model manifests.

Zenoh's access control judges a message by the link it arrives on, never by where it entered the mesh: in the
secured edge an AP router's identity (or an AP process, whose session is its router's own, unfiltered) may put on
any key of its mission. So in the secured modes the two messages that must come from one party carry an Ed25519
signature of that party, checked by whoever acts on them:

- **the stop** (`wire.ControlMessage` kind stop): signed by the launcher with the mission's stop key, whose
  private half only the launcher's credentials file holds (`bjot up --secure`, `bjot collect`); every role obeys a
  stop only with a valid signature made no earlier than STOP_SKEW_S before the role started (and no later than
  STOP_SKEW_S ahead of its clock): an old stop of an earlier run with the same key cannot end a new one.
- **a robot's statuses and events** (`wire.StatusMessage`, `wire.EventMessage`): signed by robot r with its own
  key, over the message's fields and the key it is published on (`robot/<r>/status`, `robot/<r>/event`): an AP
  and the launcher take a robot's status or event only with that robot's valid signature, so an AP's credentials
  (which may put on any robot's key in the edge's mesh) can no longer speak for a robot, and a signed status
  cannot be moved to another robot's key or message kind. Replays of a robot's own genuine messages are the
  receivers' business: a status older than the last one heard is dropped (its seq), an event already heard is
  dropped (its seq) (edge/vetting.py, app/collector.py).
- **the PoI set** (`wire.PoiMessage`): signed by the scanner with its own key, over the set and its key, and taken
  by an AP or a robot of a secured mission only with that signature (the edge's mesh lets an AP's credentials put
  on the PoI key too, and a first forged set would be the one in force).
- **a model manifest** (`wire.ModelManifest`): signed by robot r with its own key (only robot r's credentials
  file holds it); an AP takes a model for robot r only with robot r's valid signature. The manifest carries the
  blob's hash, so a model accepted is byte for byte what robot r made (edge/model_receiver.py also requires that
  hash to have been checked).

What is signed (docs/wire.md §5): a domain tag, the mission id, a NUL, then the message's own wire bytes with an
empty signature field. So the signature covers every field (mission, kind, sender, seq, signed_at for a stop;
robot, version, codec, tensors, scales, sizes, blob hash, source time for a manifest) and cannot be moved to
another mission or message kind.

The keys travel in the roles' own Zenoh config files, under `metadata.bjot_signing` (Zenoh accepts any JSON
there): every role gets the public keys; the launcher's file also holds the stop key's private half, robot i's
its own model key's. `load_signing` reads them; `strip_private` is what the Zenoh session is given instead. A
config without that section is a plain (unsigned) mission: nothing is checked, as before.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from common import wire
from common.errors import ConfigError

__all__ = ["METADATA_KEY", "REPORT_MAX_AGE_S", "SIGNATURE_BYTES", "STOP_SKEW_S", "MissionKeys", "MissionSigning",
           "RobotReport",
           "generate_keys", "load_signing", "manifest_signed_bytes", "poi_signed_bytes", "report_signed_bytes",
           "signing_metadata", "stop_signed_bytes", "strip_private"]

#: The Zenoh config's `metadata` entry that holds a role's keys.
METADATA_KEY = "bjot_signing"
SIGNATURE_BYTES = 64
#: A stop signed more than this before the role started, or this far ahead of its clock, is refused (clock skew
#: between hosts is allowed for; an older stop is one recorded from an earlier run with the same key).
STOP_SKEW_S = 60.0
_STOP_DOMAIN = b"bjot-stop-v1\x00"
_MODEL_DOMAIN = b"bjot-model-v1\x00"
_REPORT_DOMAIN = b"bjot-report-v1\x00"
_POI_DOMAIN = b"bjot-poi-v1\x00"
#: The robot messages a secured mission signs (statuses and events, common/wire.py).
RobotReport = wire.StatusMessage | wire.EventMessage
#: A status or event signed longer than this ago is refused (`report_time_refusal`): a report recorded earlier (in
#: this run, or in an earlier one that used the same keys) cannot be played back later. It covers delivery on a
#: congested radio and clock skew between hosts; within that window the receivers' sequence check
#: (common/trust.py `ReplayGuard`) refuses a report already heard or from an earlier process of the robot.
REPORT_MAX_AGE_S = 120.0
#: The least step between two signing times of one signer (a float64 Unix time resolves ~0.24 µs today).
SIGNED_AT_TICK_S = 1e-6
_CLOCK_LOCK = threading.Lock()


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode("ascii")


def _raw_public(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def _raw_private(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                             serialization.NoEncryption())


@dataclass(frozen=True)
class MissionKeys:
    """Every private key of one secured mission, as the launcher makes them (never handed out whole)."""

    mission: str
    stop: Ed25519PrivateKey
    robots: tuple[Ed25519PrivateKey, ...]
    scanner: Ed25519PrivateKey | None = None  # signs the PoI set


def generate_keys(mission: str, robots: int) -> MissionKeys:
    """A fresh stop key, one key per robot (its models, statuses and events) and the scanner's (Ed25519)."""
    return MissionKeys(mission, Ed25519PrivateKey.generate(), tuple(Ed25519PrivateKey.generate()
                                                                     for _ in range(robots)),
                       Ed25519PrivateKey.generate())


def signing_metadata(keys: MissionKeys, role: str, pid: int | None) -> dict[str, Any]:
    """The `metadata.bjot_signing` entry of one role's config: every public key, and the private key that is this
    role's own (the launcher's: the stop key; robot i's: its model key; anyone else: none)."""
    entry: dict[str, Any] = {
        "version": 1,
        "mission": keys.mission,
        "stop_public": _b64(_raw_public(keys.stop.public_key())),
        "robot_public": [_b64(_raw_public(k.public_key())) for k in keys.robots],
    }
    if keys.scanner is not None:
        entry["scanner_public"] = _b64(_raw_public(keys.scanner.public_key()))
    if role == "launcher":
        entry["private"] = _b64(_raw_private(keys.stop))
    elif role == "scanner" and keys.scanner is not None:
        entry["private"] = _b64(_raw_private(keys.scanner))
    elif role == "robot" and pid is not None and 0 <= pid < len(keys.robots):
        entry["private"] = _b64(_raw_private(keys.robots[pid]))
    return entry


def stop_signed_bytes(mission: str, msg: wire.ControlMessage) -> bytes:
    """What a stop's signature covers (docs/wire.md §5): the domain tag, the mission, NUL, the unsigned message."""
    return _STOP_DOMAIN + mission.encode() + b"\x00" + wire.encode(dataclasses.replace(msg, signature=b""))


def manifest_signed_bytes(mission: str, msg: wire.ModelManifest) -> bytes:
    """What a manifest's signature covers (docs/wire.md §5)."""
    return _MODEL_DOMAIN + mission.encode() + b"\x00" + wire.encode(dataclasses.replace(msg, signature=b""))


def report_signed_bytes(mission: str, key: str, msg: RobotReport) -> bytes:
    """What a status's or event's signature covers (docs/wire.md §5): the domain tag, the mission, NUL, the key it
    is published on, NUL, the unsigned message (whose type code tells a status from an event)."""
    return (_REPORT_DOMAIN + mission.encode() + b"\x00" + key.encode() + b"\x00" +
            wire.encode(dataclasses.replace(msg, signature=b"")))


def poi_signed_bytes(mission: str, key: str, msg: wire.PoiMessage) -> bytes:
    """What the PoI set's signature covers (docs/wire.md §5): as a status's, under its own domain tag."""
    return (_POI_DOMAIN + mission.encode() + b"\x00" + key.encode() + b"\x00" +
            wire.encode(dataclasses.replace(msg, signature=b"")))


def _signing_time_refusal(signed_at: float, earliest: float, now_unix: float, too_old: str, future: str) -> str | None:
    """`too_old` when a message was signed before `earliest`, `future` when over STOP_SKEW_S ahead of `now_unix`."""
    if signed_at < earliest:
        return too_old
    if signed_at > now_unix + STOP_SKEW_S:
        return future
    return None


@dataclass(frozen=True)
class MissionSigning:
    """One role's view of a secured mission's keys: every public key, and its own private key if it has one."""

    mission: str
    stop_public: Ed25519PublicKey
    robot_public: tuple[Ed25519PublicKey, ...]
    private: Ed25519PrivateKey | None = None
    #: the scanner's public key; None in a config written before the PoI set was signed (it is then not checked)
    scanner_public: Ed25519PublicKey | None = None
    #: the last `signed_at` this signer gave a status or event (a robot's reports get strictly rising times)
    _last_signed: list[float] = dataclasses.field(default_factory=lambda: [0.0], compare=False, repr=False)

    @classmethod
    def from_keys(cls, keys: MissionKeys, role: str, pid: int | None = None) -> MissionSigning:
        """What a role of that name and id would load from its config (tests, in-process tools)."""
        return _parse(signing_metadata(keys, role, pid), keys.mission, "(in memory)")

    # ----------------------------------------------------------------- the stop

    def sign_stop(self, msg: wire.ControlMessage, now_unix: float | None = None) -> wire.ControlMessage:
        """`msg` (a stop) with `signed_at` = now and the stop key's signature; needs the launcher's private key."""
        if self.private is None:
            raise ConfigError("this role holds no signing key: only the launcher signs a stop")
        unsigned = dataclasses.replace(msg, signed_at=time.time() if now_unix is None else now_unix, signature=b"")
        return dataclasses.replace(unsigned, signature=self.private.sign(stop_signed_bytes(self.mission, unsigned)))

    def stop_refusal(self, msg: wire.ControlMessage, started_unix: float, now_unix: float | None = None) -> str | None:
        """Why a stop is not obeyed (a short reason), or None when its signature is the launcher's and it was
        signed since this role started (STOP_SKEW_S of clock skew either way)."""
        now_unix = time.time() if now_unix is None else now_unix
        if not msg.signature:
            return "unsigned stop"
        try:
            self.stop_public.verify(msg.signature, stop_signed_bytes(self.mission, msg))
        except InvalidSignature:
            return "stop signature invalid"
        return _signing_time_refusal(msg.signed_at, started_unix - STOP_SKEW_S, now_unix,
                                     "stop signed before this process started (a replay)", "stop signed in the future")

    # ----------------------------------------------------------------- statuses and events

    def sign_report(self, msg: RobotReport, key: str, now_unix: float | None = None) -> RobotReport:
        """`msg` (a status or an event of this robot) signed for `key`, the key it is published on, with
        `signed_at` = now, strictly later than this signer's previous report (receivers order a robot process's
        reports by it, docs/wire.md §5), or `now_unix` as given; needs the robot's own private key."""
        self._own_robot_key(msg.robot_id, "statuses and events")
        if now_unix is not None:
            at = now_unix  # a time given (tests, tools): as it is
        else:
            with _CLOCK_LOCK:  # two reports signed in one clock tick still get distinct, ordered times
                at = max(time.time(), self._last_signed[0] + SIGNED_AT_TICK_S)
                self._last_signed[0] = at
        unsigned = dataclasses.replace(msg, signature=b"", signed_at=at)
        return dataclasses.replace(unsigned, signature=self.private.sign(  # type: ignore[union-attr]
            report_signed_bytes(self.mission, key, unsigned)))

    def report_time_refusal(self, msg: RobotReport, now_unix: float | None = None) -> str | None:
        """Why a signed status or event is refused for its signing time (a counter name), or None when it was
        signed within REPORT_MAX_AGE_S before now and at most STOP_SKEW_S ahead of this clock. Check the
        signature first (`report_refusal`): the time is the robot's word only once the signature is its."""
        now_unix = time.time() if now_unix is None else now_unix
        if msg.signed_at <= 0.0:
            return "no signing time"
        return _signing_time_refusal(msg.signed_at, now_unix - REPORT_MAX_AGE_S, now_unix,
                                     "signed too long ago (a replay)", "signed in the future")

    def report_refusal(self, msg: RobotReport, key: str) -> str | None:
        """Why a status or event heard on `key` is refused (a counter name), or None when robot `msg.robot_id`
        signed it for that key."""
        if not msg.signature:
            return "unsigned"
        if not 0 <= msg.robot_id < len(self.robot_public):
            return "no robot key"
        try:
            self.robot_public[msg.robot_id].verify(msg.signature, report_signed_bytes(self.mission, key, msg))
        except InvalidSignature:
            return "signature invalid"
        return None

    def _own_robot_key(self, rid: int, what: str) -> None:
        if self.private is None:
            raise ConfigError(f"this role holds no signing key: only a robot signs its {what}")
        if not 0 <= rid < len(self.robot_public) or \
                _raw_public(self.robot_public[rid]) != _raw_public(self.private.public_key()):
            raise ConfigError(f"this key is not robot {rid}'s: a robot signs only its own {what}")

    # ----------------------------------------------------------------- the PoI set

    def sign_poi(self, msg: wire.PoiMessage, key: str) -> wire.PoiMessage:
        """`msg` signed for `key` with the scanner's key (this role's own private key must be the scanner's)."""
        if self.private is None or self.scanner_public is None or \
                _raw_public(self.scanner_public) != _raw_public(self.private.public_key()):
            raise ConfigError("this role holds no scanner key: only the scanner signs the PoI set")
        unsigned = dataclasses.replace(msg, signature=b"")
        return dataclasses.replace(unsigned, signature=self.private.sign(poi_signed_bytes(self.mission, key, unsigned)))

    def poi_refusal(self, msg: wire.PoiMessage, key: str) -> str | None:
        """Why a PoI set heard on `key` is refused (a counter name), or None when the scanner signed it for that
        key (or this config names no scanner key: written before the PoI set was signed)."""
        if self.scanner_public is None:
            return None
        if not msg.signature:
            return "unsigned"
        try:
            self.scanner_public.verify(msg.signature, poi_signed_bytes(self.mission, key, msg))
        except InvalidSignature:
            return "signature invalid"
        return None

    # ----------------------------------------------------------------- model manifests

    def sign_manifest(self, msg: wire.ModelManifest,
                      chunks: Sequence[wire.ModelChunk] | None = None) -> wire.ModelManifest:
        """`msg` with this robot's signature; needs the robot's private key (and its id's public key to match).
        With `chunks` (every chunk of the model), the manifest first gets their digests (`chunk_digests`), which
        the signature then covers: an AP files only the chunks it lists, so no forged chunk can deny the model."""
        rid = msg.robot_id
        self._own_robot_key(rid, "models")
        if chunks is not None:
            if len(chunks) > wire.MAX_DIGESTED_CHUNKS:
                raise ConfigError(f"robot {rid}: a signed model holds at most {wire.MAX_DIGESTED_CHUNKS} chunks "
                                  f"(their digests fill one manifest field), this one {len(chunks)}: raise "
                                  "model.chunk_bytes")
            from common.chunks import chunk_digests  # docs/wire.md §3

            msg = dataclasses.replace(msg, chunk_digests=chunk_digests(chunks))
        unsigned = dataclasses.replace(msg, signature=b"")
        return dataclasses.replace(unsigned, signature=self.private.sign(  # type: ignore[union-attr]
            manifest_signed_bytes(self.mission, unsigned)))

    def manifest_refusal(self, msg: wire.ModelManifest) -> str | None:
        """Why a manifest is refused (a counter name), or None when robot `msg.robot_id` signed it."""
        if not msg.signature:
            return "unsigned"
        if not 0 <= msg.robot_id < len(self.robot_public):
            return "no_robot_key"
        try:
            self.robot_public[msg.robot_id].verify(msg.signature, manifest_signed_bytes(self.mission, msg))
        except InvalidSignature:
            return "bad_signature"
        if not msg.chunk_digests:
            return "no_chunk_digests"  # signed, but without them any credential on the mesh could race its chunks
        return None


def _key(text: Any, private: bool, what: str, where: str) -> Any:
    try:
        raw = base64.b64decode(str(text), validate=True)
        if len(raw) != 32:
            raise ValueError(f"{len(raw)} bytes, not 32")
        return Ed25519PrivateKey.from_private_bytes(raw) if private else Ed25519PublicKey.from_public_bytes(raw)
    except ValueError as e:
        raise ConfigError(f"{where}: metadata.{METADATA_KEY}.{what} is not an Ed25519 key: {e}") from None


def _parse(entry: Any, mission: str, where: str) -> MissionSigning:
    if not isinstance(entry, dict) or entry.get("version") != 1:
        raise ConfigError(f"{where}: metadata.{METADATA_KEY} must be an object with version 1")
    if entry.get("mission") != mission:
        raise ConfigError(f"{where}: its signing keys are mission {entry.get('mission')!r}'s, not {mission!r}'s")
    robots = entry.get("robot_public")
    if not isinstance(robots, list):
        raise ConfigError(f"{where}: metadata.{METADATA_KEY}.robot_public must be a list")
    private, scanner = entry.get("private"), entry.get("scanner_public")
    return MissionSigning(
        mission=mission,
        stop_public=_key(entry.get("stop_public"), False, "stop_public", where),
        robot_public=tuple(_key(k, False, f"robot_public[{i}]", where) for i, k in enumerate(robots)),
        private=None if private is None else _key(private, True, "private", where),
        scanner_public=None if scanner is None else _key(scanner, False, "scanner_public", where),
    )


def _metadata(config_file: str | Path) -> dict[str, Any]:
    import zenoh  # the config is json5: Zenoh's own parser reads it as the session will

    try:
        raw = zenoh.Config.from_file(str(config_file)).get_json("metadata")
    except Exception as e:  # zenoh raises ZError with the parser's message
        raise ConfigError(f"zenoh config file {str(config_file)!r} is invalid: {e}") from None
    meta = json.loads(raw) if raw else None
    return meta if isinstance(meta, dict) else {}


def load_signing(config_file: str | Path | None, mission: str) -> MissionSigning | None:
    """The signing keys in a role's Zenoh config file (`metadata.bjot_signing`), or None: no file, or a file without
    them (a plain mission: nothing is signed or checked). ConfigError on keys that are malformed or another
    mission's."""
    if not config_file or not Path(config_file).exists():
        return None
    entry = _metadata(config_file).get(METADATA_KEY)
    return None if entry is None else _parse(entry, mission, str(config_file))


def strip_private(metadata_json: str) -> str | None:
    """The config's `metadata` as JSON with every private key removed (what the Zenoh session is given), or None
    when there is nothing to remove."""
    try:
        meta = json.loads(metadata_json) if metadata_json else None
    except ValueError:
        return None
    entry = meta.get(METADATA_KEY) if isinstance(meta, dict) else None
    if not isinstance(entry, dict) or "private" not in entry:
        return None
    meta[METADATA_KEY] = {k: v for k, v in entry.items() if k != "private"}
    return json.dumps(meta)
