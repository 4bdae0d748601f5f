"""The mission config: pydantic models, loaded from TOML, with `--set dotted.path=value` overrides.

One loader (`load_config`) for every role and command. Unknown keys are rejected; every
error becomes a `ConfigError` naming the field and the bad value.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common.errors import ConfigError
from common.names import RECOVERY_METHODS, AllocatorName, MapKind, PathfinderName, RecoveryMethod


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --------------------------------------------------------------------------- links


class LossConfig(Strict):
    """Packet loss: none, Bernoulli(p), or Gilbert-Elliott (two-state Markov chain)."""

    model: Literal["none", "bernoulli", "gilbert_elliott"] = "none"
    p: float = Field(0.0, ge=0.0, le=1.0, description="Bernoulli loss probability")
    p_good_to_bad: float = Field(0.0, ge=0.0, le=1.0, description="GE: P(good -> bad) per message")
    p_bad_to_good: float = Field(1.0, ge=0.0, le=1.0, description="GE: P(bad -> good) per message")
    loss_good: float = Field(0.0, ge=0.0, le=1.0, description="GE: loss probability in the good state")
    loss_bad: float = Field(1.0, ge=0.0, le=1.0, description="GE: loss probability in the bad state")

    @model_validator(mode="after")
    def _infer_model(self) -> LossConfig:
        # `--set links.wireless.loss.p=0.2` alone should mean Bernoulli loss.
        if self.model == "none" and self.p > 0:
            object.__setattr__(self, "model", "bernoulli")
        return self


class OutageConfig(Strict):
    """Link outages: a fixed schedule of [start_s, end_s) windows, or random up/down periods."""

    schedule: list[tuple[float, float]] = Field(default_factory=list, description="[start, end) seconds from start")
    mean_up_s: float = Field(0.0, ge=0.0, description="random outages: mean up time (0 = none)")
    mean_down_s: float = Field(0.0, ge=0.0, description="random outages: mean down time")

    @model_validator(mode="after")
    def _check(self) -> OutageConfig:
        for start, end in self.schedule:
            if not 0 <= start < end:
                raise ValueError(f"outage window [{start}, {end}) must have 0 <= start < end")
        if (self.mean_up_s > 0) != (self.mean_down_s > 0):
            raise ValueError("random outages need both mean_up_s and mean_down_s > 0")
        return self


class LinkProfile(Strict):
    """One emulated link: bandwidth, latency, jitter, loss, outages and a queue limit."""

    bandwidth_kbps: float = Field(0.0, ge=0.0, description="token-bucket rate in kbit/s; 0 = unlimited")
    burst_bytes: int = Field(16_384, ge=1, description="token-bucket depth")
    latency_ms: float = Field(0.0, ge=0.0)
    jitter_ms: float = Field(0.0, ge=0.0)
    loss: LossConfig = Field(default_factory=LossConfig)
    outages: OutageConfig = Field(default_factory=OutageConfig)
    queue_limit_bytes: int = Field(4_000_000, ge=1, description="bytes waiting for the link before the policy applies")
    queue_policy: Literal["drop", "block"] = "block"
    enabled: bool = True
    cell_kbps: float = Field(
        0.0, ge=0.0, description="the radio cell's capacity per AP, kbit/s, shared by the robots attached to that "
                                 "AP, one per direction (a first-order airtime share, docs/deploy.md); 0 = every "
                                 "robot has a private link of bandwidth_kbps")
    kernel_kbps: float = Field(
        0.0, ge=0.0, description="the rate the kernel (tc tbf, `bjot up --netns`) enforces on this link for one "
                                 "sender, kbit/s; set by the netns plan, not by hand: the emulator does not shape "
                                 "it, model uploads pace to it")
    kernel_cell_kbps: float = Field(
        0.0, ge=0.0, description="the capacity of the cell the kernel (tc tbf, `bjot up --netns`) shapes for every "
                                 "robot of an AP together, kbit/s; set by the netns plan, not by hand: a robot that "
                                 "can see its own TCP send queue paces up to it and keeps that queue short, else it "
                                 "keeps to kernel_kbps (its share)")
    pace_fraction: float = Field(
        0.9, gt=0.0, le=1.0, description="a model upload is paced at this fraction of the link's rate, so that small "
                                         "messages and repair replies do not queue behind it")


def _default_links() -> dict[str, LinkProfile]:
    return {"wireless": LinkProfile(), "cable": LinkProfile(), "control": LinkProfile(enabled=False)}


def _default_assignment() -> dict[str, str]:
    return {
        "ap->robot": "wireless",
        "robot->ap": "wireless",
        "ap->ap": "cable",
        "scanner->ap": "cable",
        "scanner->robot": "cable",
        "any->launcher": "control",
    }


# --------------------------------------------------------------------------- world and roles


class WorldConfig(Strict):
    """Where the map comes from: a file, or a seeded generator."""

    map: str | None = Field(
        None, description="path to a map file: Moving AI .map, ROS map_server .yaml (or a bare .pgm), .npy or .png "
                          "(docs/maps.md); overrides the generator")
    crop: tuple[int, int, int, int] | None = Field(
        None, description="[x, y, width, height]: run on this window of the map only, applied first (docs/maps.md)")
    downsample: int = Field(
        1, ge=1, le=64, description="merge each N x N block of cells into one, blocked if any of its cells is; "
                                    "applied after crop (docs/maps.md)")
    kind: MapKind = "rubble"
    size: int = Field(48, ge=8, le=1024)
    density: float = Field(0.2, ge=0.0, lt=0.6)
    corner_cutting: bool = Field(
        False, description="the move rule: false (default), a diagonal move needs its destination and both "
                           "orthogonal cells it passes free (no squeezing between two obstacles, the Moving AI "
                           "benchmark rule); true, the paper's rule: only its destination (for the paper's figures)")

    @model_validator(mode="after")
    def _check_crop(self) -> WorldConfig:
        if self.crop is not None and (self.crop[0] < 0 or self.crop[1] < 0 or self.crop[2] < 4 or self.crop[3] < 4):
            raise ValueError(f"crop {list(self.crop)}: x and y must be >= 0, width and height >= 4")
        return self


class AllocationConfig(Strict):
    algorithm: AllocatorName = "mhdqn"
    mode: Literal["anytime", "pretrain-first"] = Field(
        "anytime", description="anytime: a fast plan (nn2opt) within seconds, the learned allocator trained in the "
                               "background and its plan taken when it beats the one in force; pretrain-first: the "
                               "paper's order, nothing dispatched before pre-training ends")
    switch_margin: float = Field(
        0.02, ge=0.0, lt=1.0, description="anytime: a learned plan replaces the one in force only when its estimate "
                                          "on the robots' current states is at least this fraction cheaper")
    b_re: float = Field(0.2, ge=0.0, lt=1.0, description="residual energy buffer, fraction of full energy")
    # Budgets are robot decisions, never seconds, so a seed gives the same plan on an idle or a loaded machine.
    pretrain_steps: int = Field(
        120_000, ge=1, description="MHDQN pre-training budget in robot decisions (its time: docs/history.md); "
                                   "epsilon decays over the first 5/6 of it")
    pretrain_seconds: float = Field(
        120.0, gt=0.0, description="wall-clock cap on each MHDQN training (pre- and further training); hitting it "
                                   "stops training early, is recorded in the plan and makes the plan speed-dependent")
    further_steps: int = Field(
        30_000, ge=1, description="MHDQN further-training budget in robot decisions, once the CCQ models are back")
    further_training: bool = True
    ap_map: Literal["knowledge", "world"] = "knowledge"


class RobotConfig(Strict):
    pathfinder: PathfinderName = "ccq-memory"
    step_delay_s: float = Field(0.005, ge=0.0, description="real time per move, to pace a mission")
    status_period_s: float = Field(0.5, gt=0.0)
    idle_status_period_s: float = Field(
        2.5, gt=0.0, description="status period of a robot with nothing to do (its plan walked, or none yet): every "
                                 "AP takes in every status, so a fleet that is done costs a fifth of the traffic")
    max_steps_per_target: int = Field(2000, ge=1)
    max_charges_per_task: int = Field(8, ge=1, description="charging trips for one victim before the robot refuses it")
    fine_tune: bool = True


class ModelConfig(Strict):
    codec: Literal["fp32", "fp16", "int8"] = "int8"
    chunk_bytes: int = Field(1024, ge=64, le=60_000)
    kernel_chunk_bytes: int = Field(4096, ge=0, le=60_000, description=(
        "data chunk size on a link the kernel shapes (bjot up --netns) where model transfers have a link of their "
        "own (zenoh.bulk_tos): the kernel cuts a chunk into frames and small messages do not wait behind it, so a "
        "bigger chunk only saves framing; the larger of this and chunk_bytes is used; 0: chunk_bytes"))
    fec_k: int = Field(0, ge=0, le=255, description="data chunks per FEC group (0 = no FEC)")
    fec_m: int = Field(0, ge=0, le=255, description="data + parity chunks per FEC group")
    recovery: list[RecoveryMethod] = Field(default_factory=lambda: list(RECOVERY_METHODS))
    retransmit_attempts: int = Field(3, ge=0)
    retransmit_timeout_s: float = Field(5.0, gt=0.0)
    upload: bool = True

    @model_validator(mode="after")
    def _check_fec(self) -> ModelConfig:
        if self.fec_k and not self.fec_m > self.fec_k:
            raise ValueError(f"fec_m ({self.fec_m}) must exceed fec_k ({self.fec_k})")
        # A chunk must hold whole weights of every codec (fp32 is 4 bytes), so a lost chunk is a weight range.
        if self.chunk_bytes % 4:
            raise ValueError(f"chunk_bytes ({self.chunk_bytes}) must be a multiple of 4")
        if self.kernel_chunk_bytes % 4 or 0 < self.kernel_chunk_bytes < 64:
            raise ValueError(f"kernel_chunk_bytes ({self.kernel_chunk_bytes}) must be 0 or a multiple of 4 >= 64")
        return self


class ZenohConfig(Strict):
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    mode: Literal["client", "peer"] = "client"
    config_file: str | None = None
    shared_memory: bool = False
    bulk_tos: int = Field(0, ge=0, le=255, description="> 0: a client's model transfers go on a TCP link of their "
                          "own to each router it dials, marked with this IP TOS byte (bjot up --netns: 0x20, "
                          "DSCP CS1), and routers accept two links per session; 0: one link")


class MissionConfig(Strict):
    """Everything a mission needs; every process rebuilds the same world from it."""

    mission: str = Field("m1", pattern=r"^[A-Za-z0-9_-]{1,64}$", description="mission id, namespace of keys")
    seed: int = Field(1, ge=0)
    robots: int = Field(6, ge=1, le=256)
    aps: int = Field(2, ge=1, le=32)
    victims: int = Field(48, ge=1, le=4096)
    stations: int | None = Field(None, ge=1, le=1024, description="charging stations; default = robots")
    world: WorldConfig = Field(default_factory=WorldConfig)
    links: dict[str, LinkProfile] = Field(default_factory=_default_links)
    link_assignment: dict[str, str] = Field(default_factory=_default_assignment)
    allocation: AllocationConfig = Field(default_factory=AllocationConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    timeout_s: float = Field(600.0, gt=0.0, description="the mission's wall-time limit")
    join_timeout_s: float = Field(
        120.0, gt=0.0, description="at most how long the lead AP waits for robots to announce before its first plan "
                                   "(it plans at once when every robot has, or when every robot alive has and none "
                                   "joined for 10 s); 137 processes starting on 2 cores took over 30 s")
    clock_origin_unix: float | None = Field(
        None, description="wall time the mission started; link outage schedules count from it in every process")
    model_wait_s: float = Field(20.0, gt=0.0, description="how long the lead AP waits for models before training")
    robot_lost_s: float = Field(10.0, gt=0.0, description="a robot gone this long has its tasks re-allocated")
    ap_lost_s: float = Field(6.0, gt=0.0, description="an AP gone this long has its group taken over")
    watchdog_s: float = Field(
        45.0, gt=0.0, description="a robot with tasks that neither rescues nor nears its target this long has its "
                                  "tasks taken back and re-planned")
    stall_s: float = Field(
        150.0, gt=0.0, description="a mission with victims left and no rescue (nor new plan) this long, from the "
                                   "first plan on, ends as 'stalled'")
    output_dir: str | None = Field(
        None, description="run folder; where simulation-only artefacts such as original model weights go"
    )

    @model_validator(mode="after")
    def _check_links(self) -> MissionConfig:
        for pair, link in self.link_assignment.items():
            if link not in self.links:
                raise ValueError(f"link_assignment[{pair!r}] names unknown link {link!r}")
        return self

    @property
    def n_stations(self) -> int:
        return self.stations if self.stations is not None else self.robots

    def link_for(self, sender: str, receiver: str) -> str:
        """The link profile name for traffic from `sender` role to `receiver` role."""
        for key in (f"{sender}->{receiver}", f"any->{receiver}", f"{sender}->any"):
            if key in self.link_assignment:
                return self.link_assignment[key]
        return "control"


# --------------------------------------------------------------------------- loading


def _format_validation_error(e: ValidationError, origin: str) -> str:
    first = e.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "(root)"
    value = first.get("input")
    shown = json.dumps(value, default=str)[:80] if not isinstance(value, dict) else "{...}"
    more = f" (and {len(e.errors()) - 1} more)" if len(e.errors()) > 1 else ""
    return f"{origin}: {where}: {first['msg']} (got {shown}){more}"


def parse_override(item: str) -> tuple[list[str], Any]:
    """'a.b.c=value' -> (['a','b','c'], parsed value); the value is TOML-parsed, else a string."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. links.wireless.loss.p=0.2")
    key, raw = item.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def apply_override(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {'.'.join(path)}: {part!r} is not a table")
        node = nxt
    node[path[-1]] = value


def _merge_link_defaults(data: dict[str, Any]) -> None:
    # A TOML that names only `links.wireless` keeps the default `cable` and `control` links.
    links = data.get("links")
    if isinstance(links, dict):
        for name, profile in _default_links().items():
            links.setdefault(name, profile.model_dump())


def load_config(
    path: str | Path | None = None, overrides: list[str] | None = None, base: dict[str, Any] | None = None
) -> MissionConfig:
    """Load a mission config from TOML (or defaults), apply `--set` overrides, validate."""
    data: dict[str, Any] = dict(base or {})
    origin = "defaults"
    if path is not None:
        p = Path(path)
        origin = str(p)
        try:
            data.update(tomllib.loads(p.read_text()))
        except FileNotFoundError:
            raise ConfigError(f"config file {origin!r} does not exist") from None
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"config file {origin!r} cannot be read: {e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {origin!r} is not valid TOML: {e}") from None
    for item in overrides or []:
        key_path, value = parse_override(item)
        apply_override(data, key_path, value)
        origin = f"{origin} + --set"
    _merge_link_defaults(data)
    try:
        return MissionConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_validation_error(e, origin)) from None


def config_from_json(text: str) -> MissionConfig:
    """Rebuild a config saved by `save_config` (the launcher hands it to every child this way)."""
    try:
        return MissionConfig.model_validate_json(text)
    except ValidationError as e:
        raise ConfigError(_format_validation_error(e, "config json")) from None


def save_config(cfg: MissionConfig, run_dir: Path) -> None:
    """Record the exact config of a run (TOML-like JSON and the JSON the children read)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(cfg.model_dump_json(indent=2))


