"""What the parts of the AP's model receiver share (edge/model_receiver.py): the models' types, the key checks,
and `ReceiverBooks`, the open models and the counts under one lock. docs/model-transfer.md says how they work."""

from __future__ import annotations

import queue
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common import wire
from common.chunks import ModelAssembler, RecoveryReport
from common.config import ModelConfig
from common.repair import RepairPlanner
from common.signing import MissionSigning
from common.transport import Bus

#: Without a manifest (nothing to expect chunks by), how long a model's chunks may stay quiet before the AP
#: fetches the manifest and finishes it; with one, the cap of every wait the repair planner derives.
DEFAULT_SETTLE_S = 30.0
#: The floor of the waits the repair planner derives (s): below a loaded machine's scheduling noise.
REPAIR_FLOOR_S = 0.25
HEAD_BYTES = wire.CHUNK_HEAD_BYTES

PeersOf = Callable[[int], Sequence[np.ndarray]]


@dataclass
class ReceivedModel:
    """One finished model: its tensors, the report.json `models` entry, and timings (seconds)."""

    robot_id: int
    version: int
    tensors: dict[str, np.ndarray]
    report: dict[str, Any]
    timings: dict[str, float]
    flat: np.ndarray  # float64, manifest order: what peer_mean and fallback use for later models

    @property
    def exact(self) -> bool:
        """Byte-identical to what the robot sent (hash verified)."""
        return bool(self.report.get("hash_verified"))


@dataclass(frozen=True)
class ModelReady:
    """Put into the role's inbox when the last data chunk of a model was filed on Zenoh's callback thread, so
    the role loop wakes and finishes it (`poll`) at once; `at` is when (time.monotonic)."""

    robot_id: int
    version: int
    at: float


@dataclass
class Slot:
    """One model open at the AP: its assembler and what the receiver's parts track of it."""

    assembler: ModelAssembler
    opened_at: float
    first_at: float | None = None
    last_at: float | None = None
    superseded: bool = False
    announced: bool = False  # ModelReady was sent
    key_prefix: str = ""  # "<root>/robot/<rid>/model/<ver>/": a chunk's key as ours are spelt, but its index
    planner: RepairPlanner | None = None  # from the manifest on: when to ask again for which chunk
    asking: bool = False  # a repair (or manifest) query of this model is on the way (one at a time)
    manifest_asks: int = 0  # manifest queries sent while it was open (its chunks came, their manifest did not)
    manifest_next: float = 0.0  # not asked again before then


@dataclass
class Held:
    """A robot's last finished model, flattened: the fallback and a peer for later models."""

    version: int
    flat: np.ndarray
    names: tuple[str, ...] = field(default_factory=tuple)


def key_identity(key: str) -> tuple[int, int, str] | None:
    """(robot, version, leaf) from ``.../robot/<rid>/model/<ver>/<leaf>``, or None for another shape."""
    parts = key.split("/")
    if len(parts) < 5 or parts[-5] != "robot" or parts[-3] != "model":
        return None
    try:
        return int(parts[-4]), int(parts[-2]), parts[-1]
    except ValueError:
        return None


def key_matches(key: str, msg: wire.ModelManifest | wire.ModelChunk) -> bool:
    """Whether a message's key names what its fields say: robot, version, and the leaf (``manifest``, or the
    chunk's own ``chunk_index``), so that a chunk cannot be filed under an index its key does not carry."""
    leaf = "manifest" if isinstance(msg, wire.ModelManifest) else msg.chunk_index
    if key.endswith(f"/robot/{msg.robot_id}/model/{msg.model_version}/{leaf}"):  # the usual spelling, per chunk
        return True
    ident = key_identity(key)
    if ident is None or ident[:2] != (msg.robot_id, msg.model_version):
        return False
    return ident[2] == ("manifest" if isinstance(msg, wire.ModelManifest) else str(msg.chunk_index))


class ReceiverBooks:
    """The state every part of the receiver shares, and the small questions they all ask of it.

    `lock` guards `counts`, `slots` (and their assemblers while open) and `newest`: Zenoh's callback thread files
    chunks while the role thread polls. It is never held while a model is finished."""

    def __init__(self, bus: Bus, cfg: ModelConfig, settle_s: float, sender_role: str,
                 clock: Callable[[], float]) -> None:
        self.bus = bus
        self.cfg = cfg
        self.keys = bus.keys
        self.settle_s = settle_s
        self.clock = clock
        #: the link the chunks come over (recovered bytes are counted on it) and the one queries go over
        self.link = bus.cfg.link_for(sender_role, bus.role)
        self.query_link = bus.cfg.link_for(bus.role, sender_role)
        self.lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self.slots: dict[tuple[int, int], Slot] = {}
        self.newest: dict[int, int] = {}  # robot -> newest version seen (open or finished)
        self.held: dict[int, Held] = {}  # robot -> last finished model
        self.models: list[ReceivedModel] = []
        self.failures: list[dict[str, Any]] = []
        #: a secured mission's keys: a manifest counts only with its robot's signature (require_signatures)
        self.signing: MissionSigning | None = None

    def bump(self, name: str, n: int = 1) -> None:
        """Count outside the lock's sections (the finishing path)."""
        with self.lock:
            self.counts[name] += n

    def announce(self, robot_id: int, model_version: int, now: float) -> None:
        """Wake the role loop: a model is complete (outside the lock)."""
        try:
            self.bus.inbox.put_nowait(ModelReady(robot_id, model_version, now))
        except queue.Full:  # the role loop is behind anyway: its next poll finds the model complete
            pass

    def is_home(self, robot_id: int) -> bool:
        """Whether this AP is the robot's home AP (robot mod aps, app.topology.home_ap), which repairs its models
        first; True for a receiver that is no AP (a test, a benchmark)."""
        aps = max(1, int(self.bus.cfg.aps))
        return self.bus.role != "ap" or aps == 1 or int(robot_id) % aps == int(self.bus.pid) % aps

    # ----------------------------------------------------------------- signatures

    def manifest_refusal(self, msg: wire.ModelManifest) -> str | None:
        """Why a manifest is refused in a secured mission (a counter name: `unsigned`, `bad_signature`,
        `no_robot_key`), or None (a plain mission: nothing to check)."""
        return None if self.signing is None else self.signing.manifest_refusal(msg)

    def unvouched(self, report: RecoveryReport) -> str | None:
        """Why a secured mission's rebuilt model is quarantined although its manifest was signed: parts of it were
        filled by peer mean or fallback, so its hash, the one thing the signature vouches for, was not checked."""
        if self.signing is None or report.hash_verified:
            return None
        return "quarantined: blob hash not checked (chunks filled by approximation), so the robot's signature " \
               "does not vouch for it"

    def vouch(self, rid: int, ver: int) -> None:
        """A signed manifest of (rid, ver) came (the lock is held): that version is the robot's own, so it now
        supersedes the robot's older open models and makes older ones stale, as any model does in a plain
        mission."""
        if ver <= self.newest.get(rid, -1):
            return
        for (r, v), other in self.slots.items():
            if r == rid and v != ver:
                other.superseded = True
        self.newest[rid] = ver

    def take_manifest(self, key: str, manifest: wire.ModelManifest, asm: ModelAssembler) -> None:
        """A manifest a query brought back (the lock is held): filed in `asm` if its key names it and, in a secured
        mission, its robot signed it (a queryable on robot keys: anyone's); then that version is the robot's own."""
        if not key_matches(key, manifest):
            self.counts["key_mismatch"] += 1
            return
        refused = self.manifest_refusal(manifest)
        if refused is not None:
            self.counts[refused] += 1
            return
        asm.add_manifest(manifest)
        if self.signing is not None:
            self.vouch(asm.robot_id, asm.model_version)

