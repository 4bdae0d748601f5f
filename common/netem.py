"""The link emulator of docs/contract.md §6: bandwidth, latency, jitter, loss, outages and a queue limit, in real time.

It runs in the sending process around every publish:

    emulator = LinkEmulator(cfg.links["wireless"], seed=cfg.seed, name="wireless", meter=meter)
    emulator.submit(payload, publisher.put, "model_chunk")   # the Verdict is decided at once
    ...
    emulator.close()                                         # before meter.snapshot()

Two layers, so the statistics can be tested without sleeping:
- pure, clock-free decision logic: `BernoulliLoss`, `GilbertElliottLoss`, `OutageSchedule`, `TokenBucket`,
  and `LinkModel`, which combines them and turns (bytes, submit time) into a `Decision` (verdict, when
  the sender may go on, when serialisation starts and ends, when the message is delivered);
- `LinkEmulator`: `LinkModel` under a lock plus one delivery thread that calls `deliver(payload)` at the
  decided time, a blocking sender for queue_policy "block", and the byte meter.

Semantics (the choices are marked):
- Each message draws its loss once, at submit, from a per-link seeded stream, whatever else happens to
  it, so the loss pattern of a run depends on the seed and the message order only, never on timing.
- A message submitted while the link is down is dropped (reason outage). An accepted message is
  serialised only while the link is up: a transmission that would overlap an outage starts again after
  it *(choice: the radio keeps its queue across an outage, like a Wi-Fi station re-associating; the
  token bucket fills while the link is idle, so the queue restarts with a burst)*, and a sender blocked
  on a full queue stays blocked until the queue drains after the outage. A message that is in the air
  (between the end of its serialisation and its delivery) when an outage starts is lost (reason
  outage). Nothing is ever delivered while the link is down. Outage windows count from the emulator's
  `origin` (its creation time unless given; time.monotonic is shared by the processes of one host, so
  the launcher can pass one mission start to every process).
- Serialisation follows a token bucket (rate bandwidth_kbps * 1000 / 8 bytes/s, depth burst_bytes,
  full at start): a message goes out at once while the bucket holds its bytes, else when the bucket
  has refilled them; a message larger than the bucket is let through on credit and finishes when the
  debt is paid, so the long-run rate is exactly the configured one.
- Lost messages were sent and lost on the air *(choice)*: they use their serialisation time and queue
  space like delivered ones, so a lossy link's goodput is bandwidth * (1 - loss).
- Delivery time = end of serialisation + latency + jitter, jitter uniform in [-jitter, +jitter] (delay
  clamped at 0), then max(previous delivery, that) so that jitter never reorders messages *(choice:
  Zenoh over TCP keeps order; the clamp biases the delay upward when messages are closer together than
  the jitter)*.
- The queue holds the bytes accepted but not yet serialised. When a message does not fit under
  queue_limit_bytes (and the queue is not empty: a message larger than the limit passes alone),
  policy "drop" drops it (reason queue) and policy "block" holds the sender until it fits; the slot is
  reserved at submit, so blocked senders go in submit order. Because every departure time is known
  at submit, the wait is computed, not polled.
- `enabled=False` or a profile that can neither delay nor drop: `deliver` runs synchronously in the
  caller's thread, no lock on the model, no thread. A profile with loss or outages but no timing
  (bandwidth 0, latency 0, jitter 0) also delivers synchronously, after the verdict.

Byte accounting: the emulator is handed a `common.meter.ByteMeter` (or makes its own) and counts every
message itself: offered at submit (retransmit=True also counts it as retransmitted; retransmitted
bytes are offered again because they go through the link again), then exactly one of delivered (when
`deliver` returns) or dropped (loss, outage, queue, closed = discarded by close(), error = `deliver`
raised). So per link offered == delivered + dropped once the emulator is closed.
"""

from __future__ import annotations

import bisect
import contextlib
import enum
import fcntl
import json
import logging
import math
import os
import random
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Protocol

from common.config import LinkProfile, LossConfig, OutageConfig
from common.meter import ByteMeter

log = logging.getLogger(__name__)


class Verdict(enum.StrEnum):
    """What `submit` decided for one message."""

    ACCEPTED = "accepted"  # will be (or was, when synchronous) handed to `deliver`
    LOSS = "loss"
    OUTAGE = "outage"
    QUEUE = "queue"
    CLOSED = "closed"  # submitted after close()

    @property
    def dropped(self) -> bool:
        return self is not Verdict.ACCEPTED


def _rng(seed: int, name: str, stream: str) -> random.Random:
    # A string seed goes through SHA-512 in `random`, so streams are stable across runs and PYTHONHASHSEED,
    # and independent per link and per purpose (jitter draws never shift the loss pattern).
    return random.Random(f"bjot-netem/{seed}/{name}/{stream}")


# --------------------------------------------------------------------------- loss


class LossModel(Protocol):
    """Decides, message by message, whether the link loses it."""

    @property
    def expected_loss_rate(self) -> float: ...

    def lost(self) -> bool: ...


class NoLoss:
    """Loses nothing."""

    expected_loss_rate = 0.0

    def lost(self) -> bool:
        return False


class BernoulliLoss:
    """Each message is lost independently with probability p."""

    def __init__(self, p: float, rng: random.Random) -> None:
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"loss probability must be in [0, 1], got {p}")
        self.p = p
        self.expected_loss_rate = p
        self._rng = rng

    def lost(self) -> bool:
        return self._rng.random() < self.p


class GilbertElliottLoss:
    """Two-state Markov loss: in state good a message is lost with loss_good, in bad with loss_bad.

    Per message: the loss is drawn in the current state, then the state moves (good -> bad with
    p_good_to_bad, bad -> good with p_bad_to_good). Starts in the good state.
    """

    def __init__(
        self,
        p_good_to_bad: float,
        p_bad_to_good: float,
        loss_good: float,
        loss_bad: float,
        rng: random.Random,
        start_bad: bool = False,
    ) -> None:
        for label, v in (
            ("p_good_to_bad", p_good_to_bad), ("p_bad_to_good", p_bad_to_good),
            ("loss_good", loss_good), ("loss_bad", loss_bad),
        ):  # fmt: skip
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"Gilbert-Elliott {label} must be in [0, 1], got {v}")
        self.p_good_to_bad = p_good_to_bad
        self.p_bad_to_good = p_bad_to_good
        self.loss_good = loss_good
        self.loss_bad = loss_bad
        self.bad = start_bad
        self._rng = rng

    @property
    def stationary_bad(self) -> float:
        """Long-run fraction of messages sent in the bad state."""
        total = self.p_good_to_bad + self.p_bad_to_good
        return self.p_good_to_bad / total if total > 0 else float(self.bad)

    @property
    def expected_loss_rate(self) -> float:
        pb = self.stationary_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad

    @property
    def expected_bad_run(self) -> float:
        """Mean number of consecutive messages in the bad state (= mean burst when loss_bad=1, loss_good=0)."""
        return 1.0 / self.p_bad_to_good if self.p_bad_to_good > 0 else math.inf

    def lost(self) -> bool:
        r = self._rng.random
        lost = r() < (self.loss_bad if self.bad else self.loss_good)
        if self.bad:
            if r() < self.p_bad_to_good:
                self.bad = False
        elif r() < self.p_good_to_bad:
            self.bad = True
        return lost


def make_loss_model(cfg: LossConfig, rng: random.Random) -> LossModel:
    """The loss model a `LossConfig` names."""
    if cfg.model == "bernoulli":
        return BernoulliLoss(cfg.p, rng)
    if cfg.model == "gilbert_elliott":
        return GilbertElliottLoss(cfg.p_good_to_bad, cfg.p_bad_to_good, cfg.loss_good, cfg.loss_bad, rng)
    return NoLoss()


def _loss_possible(cfg: LossConfig) -> bool:
    if cfg.model == "bernoulli":
        return cfg.p > 0
    if cfg.model == "gilbert_elliott":
        return cfg.loss_good > 0 or (cfg.loss_bad > 0 and cfg.p_good_to_bad > 0)
    return False


# --------------------------------------------------------------------------- outages


class OutageSchedule:
    """When a link is down: fixed [start, end) windows, random exponential up/down periods, or both.

    Times are absolute on the caller's clock; window times are relative to `origin` (the link's start).
    Random periods alternate up ~ Exp(mean_up_s), down ~ Exp(mean_down_s), starting up at `origin`;
    they are drawn lazily from `rng`, so the schedule is a pure function of the seed.
    """

    def __init__(
        self,
        windows: Iterable[tuple[float, float]] = (),
        mean_up_s: float = 0.0,
        mean_down_s: float = 0.0,
        rng: random.Random | None = None,
        origin: float = 0.0,
    ) -> None:
        if (mean_up_s > 0) != (mean_down_s > 0):
            raise ValueError("random outages need both mean_up_s and mean_down_s > 0")
        self.origin = origin
        merged: list[list[float]] = []
        for s, e in sorted((origin + float(s), origin + float(e)) for s, e in windows):
            if e <= s:
                continue
            if merged and s <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], e)
            else:
                merged.append([s, e])
        self._fixed_starts = [w[0] for w in merged]
        self._fixed_ends = [w[1] for w in merged]
        self.mean_up_s = mean_up_s
        self.mean_down_s = mean_down_s
        self._rng = rng or random.Random(0)
        self._rand_starts: list[float] = []
        self._rand_ends: list[float] = []
        self._rand_cursor = origin  # every random window starting before this time is generated

    @classmethod
    def from_config(cls, cfg: OutageConfig, rng: random.Random, origin: float = 0.0) -> OutageSchedule:
        return cls(cfg.schedule, cfg.mean_up_s, cfg.mean_down_s, rng, origin)

    @property
    def active(self) -> bool:
        """Whether the link ever goes down."""
        return bool(self._fixed_starts) or self.mean_up_s > 0

    def _extend(self, t: float) -> None:
        if self.mean_up_s <= 0:
            return
        while self._rand_cursor <= t:
            s = self._rand_cursor + self._rng.expovariate(1.0 / self.mean_up_s)
            e = s + self._rng.expovariate(1.0 / self.mean_down_s)
            if e > s:
                self._rand_starts.append(s)
                self._rand_ends.append(e)
            self._rand_cursor = e

    @staticmethod
    def _end_if_inside(starts: list[float], ends: list[float], t: float) -> float | None:
        i = bisect.bisect_right(starts, t) - 1
        return ends[i] if i >= 0 and t < ends[i] else None

    def _down_until(self, t: float) -> float | None:
        """If the link is down at t, when that down period ends; else None."""
        self._extend(t)
        ends = [
            e
            for e in (
                self._end_if_inside(self._fixed_starts, self._fixed_ends, t),
                self._end_if_inside(self._rand_starts, self._rand_ends, t),
            )
            if e is not None
        ]
        return max(ends) if ends else None

    def is_up(self, t: float) -> bool:
        """Whether the link is up at time t."""
        return self._down_until(t) is None

    def up_at(self, t: float) -> float:
        """The earliest time >= t at which the link is up."""
        while (end := self._down_until(t)) is not None:
            t = end
        return t

    def first_down(self, a: float, b: float, include_end: bool = False) -> float | None:
        """The first time in [a, b) (or [a, b] with include_end) at which the link is down, else None."""
        if self._down_until(a) is not None:
            return a
        self._extend(b)
        best: float | None = None
        for starts in (self._fixed_starts, self._rand_starts):
            i = bisect.bisect_right(starts, a)
            if i < len(starts) and (starts[i] < b or (include_end and starts[i] == b)):
                best = starts[i] if best is None else min(best, starts[i])
        return best

    def windows(self, until: float) -> list[tuple[float, float]]:
        """Every down window (absolute times, merged) that starts before `until`."""
        self._extend(until)
        spans = sorted(
            [(s, e) for s, e in zip(self._fixed_starts, self._fixed_ends, strict=True) if s < until]
            + [(s, e) for s, e in zip(self._rand_starts, self._rand_ends, strict=True) if s < until]
        )
        merged: list[tuple[float, float]] = []
        for s, e in spans:
            if merged and s <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(merged[-1][1], e))
            else:
                merged.append((s, e))
        return merged


# --------------------------------------------------------------------------- bandwidth


class TokenBucket:
    """Token-bucket shaper: `rate` bytes/s refill, `depth` bytes capacity, full at t0.

    Messages leave one after another: a message can start once the previous one has finished. It
    finishes at once if the bucket holds its bytes; otherwise it runs on credit and finishes when the
    bucket has refilled the missing bytes (so messages larger than the bucket pass too).
    """

    def __init__(self, rate_bytes_per_s: float, depth_bytes: int, t0: float = 0.0) -> None:
        if rate_bytes_per_s <= 0:
            raise ValueError(f"token bucket rate must be > 0 bytes/s, got {rate_bytes_per_s}")
        if depth_bytes < 1:
            raise ValueError(f"token bucket depth must be >= 1 byte, got {depth_bytes}")
        self.rate = float(rate_bytes_per_s)
        self.depth = float(depth_bytes)
        self._tokens = float(depth_bytes)
        self._t = t0  # time of `_tokens`; also the end of the last message

    def _plan(self, nbytes: int, t: float) -> tuple[float, float, float]:
        start = max(t, self._t)
        tokens = min(self.depth, self._tokens + self.rate * (start - self._t)) - nbytes
        finish = start if tokens >= 0 else start - tokens / self.rate
        return start, finish, tokens

    def finish_time(self, nbytes: int, t: float) -> float:
        """When a message of `nbytes` offered at t would finish serialisation (nothing is consumed)."""
        return self._plan(nbytes, t)[1]

    def consume(self, nbytes: int, t: float) -> float:
        """Send a message of `nbytes` offered at t; returns when it finishes serialisation."""
        start, finish, tokens = self._plan(nbytes, t)
        if tokens >= 0:
            self._t, self._tokens = start, tokens
        else:
            self._t, self._tokens = finish, 0.0
        return finish


# --------------------------------------------------------------------------- a shared cell


class SharedBucket:
    """One AP cell's capacity in one direction, shared by every process that sends in it (its robots up, its AP
    down): a `TokenBucket` whose state lives in a small file, read and written under an exclusive `flock`, so
    that messages of different processes take turns on one channel (time.monotonic is one clock for the
    processes of a host). Also counts what the cell carried: bytes, messages, the first start and the last end.

    A first-order model of 802.11 airtime: a message holds the channel for its bytes at the cell's rate, first
    come first served; see docs/deploy.md for what it leaves out."""

    _FMT = struct.Struct("<dddddd")  # tokens, t (last end), bytes, messages, first start, busy seconds

    def __init__(self, path: str | Path, rate_bytes_per_s: float, depth_bytes: int) -> None:
        if rate_bytes_per_s <= 0:
            raise ValueError(f"cell rate must be > 0 bytes/s, got {rate_bytes_per_s}")
        if depth_bytes < 1:
            raise ValueError(f"cell bucket depth must be >= 1 byte, got {depth_bytes}")
        self.path = Path(path)
        self.rate = float(rate_bytes_per_s)
        self.depth = float(depth_bytes)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        meta = self.path.with_suffix(self.path.suffix + ".json")
        if not meta.exists():
            with contextlib.suppress(OSError):
                meta.write_text(json.dumps({"rate_Bps": self.rate, "depth_B": self.depth}))

    @contextlib.contextmanager
    def _locked(self) -> Iterator[list[float]]:
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            raw = os.pread(self._fd, self._FMT.size, 0)
            state = list(self._FMT.unpack(raw)) if len(raw) == self._FMT.size else [self.depth, -math.inf, 0, 0,
                                                                                      math.inf, 0]
            yield state
            os.pwrite(self._fd, self._FMT.pack(*state), 0)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def consume(self, nbytes: int, t: float) -> tuple[float, float]:
        """Send `nbytes` offered at t on the cell: (start, end) of its time on the channel, after every message
        any process put on it before."""
        with self._locked() as st:
            tokens, last = st[0], st[1]
            start = max(t, last)
            if last == -math.inf:
                tokens = self.depth
            else:
                tokens = min(self.depth, tokens + self.rate * (start - last))
            tokens -= nbytes
            end = start if tokens >= 0 else start - tokens / self.rate
            st[0], st[1] = (tokens, start) if tokens >= 0 else (0.0, end)
            st[2] += nbytes
            st[3] += 1
            st[4] = min(st[4], start)
            st[5] += nbytes / self.rate
            return start, end

    def backlog_s(self, t: float) -> float:
        """Seconds of traffic the cell still has to carry at `t`, every sender's together (0: idle): what a
        sender that keeps the cell's queue short waits on. The bucket's tokens are not counted as backlog."""
        with self._locked() as st:
            return max(0.0, st[1] - t)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self._fd)


def read_cell(path: str | Path) -> dict[str, Any]:
    """What a cell's file says: bytes and messages it carried, its first start, its busy seconds, its rate."""
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) != SharedBucket._FMT.size:
        raise ValueError(f"{path}: not a cell bucket ({len(raw)} bytes)")
    _, last, nbytes, messages, first, busy = SharedBucket._FMT.unpack(raw)
    meta_path = path.with_suffix(path.suffix + ".json")
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    out: dict[str, Any] = {"bytes": int(nbytes), "messages": int(messages), "busy_s": round(busy, 4),
                           "rate_Bps": meta.get("rate_Bps")}
    if messages:
        span = last - first
        out["span_s"] = round(span, 4)
        out["utilisation"] = round(busy / span, 4) if span > 0 else None
    return out


def cell_dir(output_dir: str | None, mission: str) -> Path:
    """Where a mission's cell files are: the run folder's ``cells/``, else a temporary folder of the mission."""
    if output_dir:
        return Path(output_dir) / "cells"
    return Path(tempfile.gettempdir()) / f"bjot-cells-{mission}"


def cell_file(folder: Path, ap: int, direction: str, link: str) -> Path:
    """The file of AP `ap`'s cell on `link`, ``up`` (its robots to it) or ``down`` (it to its robots)."""
    if direction not in ("up", "down"):
        raise ValueError(f"cell direction must be 'up' or 'down', got {direction!r}")
    return folder / f"{link}-ap{int(ap)}-{direction}.cell"


def read_cells(folder: str | Path) -> dict[str, dict[str, Any]]:
    """Every cell file of a mission, by name (``wireless-ap0-up``): report.json's ``cells`` section."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    out = {}
    for path in sorted(folder.glob("*.cell")):
        with contextlib.suppress(OSError, ValueError):
            out[path.stem] = read_cell(path)
    return out


def link_rate_kbps(profile: LinkProfile) -> float:
    """The rate a sender can count on over a link, kbit/s (0: unlimited): the least of its own bandwidth, the
    rate the kernel enforces (netns) and its cell's capacity."""
    rates = [r for r in (profile.bandwidth_kbps, profile.kernel_kbps, profile.cell_kbps) if r > 0]
    return min(rates) if rates and profile.enabled else 0.0


def kbps_to_bytes_per_s(kbps: float) -> float:
    """kbit/s (1000 bit/s) to bytes/s."""
    return kbps * 1000.0 / 8.0


# --------------------------------------------------------------------------- the whole link, pure


@dataclass(frozen=True, slots=True)
class Decision:
    """The fate of one message, all in the link's clock: decided at submit."""

    verdict: Verdict
    release_at: float  # when `submit` returns (later than the submit time only under queue_policy "block")
    tx_start: float | None = None  # serialisation start (None if never sent)
    tx_end: float | None = None
    deliver_at: float | None = None  # None unless accepted


class LinkModel:
    """A link profile as pure, clock-injected decision logic: `decide(nbytes, now) -> Decision`.

    Not thread-safe (LinkEmulator locks around it). Calls must come with non-decreasing `now`.
    """

    def __init__(self, profile: LinkProfile, seed: int, name: str = "link", origin: float = 0.0,
                 cell: SharedBucket | None = None) -> None:
        self.profile = profile
        self.cell = cell  # the AP cell's shared capacity this sender takes turns on, if any
        self.name = name
        self.loss = make_loss_model(profile.loss, _rng(seed, name, "loss"))
        self.outages = OutageSchedule.from_config(profile.outages, _rng(seed, name, "outage"), origin)
        rate = kbps_to_bytes_per_s(profile.bandwidth_kbps)
        self.bucket = TokenBucket(rate, profile.burst_bytes, origin) if rate > 0 else None
        self.latency_s = profile.latency_ms / 1000.0
        self.jitter_s = profile.jitter_ms / 1000.0
        self._jitter_rng = _rng(seed, name, "jitter")
        self.queue_limit = profile.queue_limit_bytes
        self.block = profile.queue_policy == "block"
        self._queue: deque[tuple[float, int]] = deque()  # (serialisation end, bytes), in order
        self._queued = 0
        self._last_tx_end = origin
        self._last_deliver = -math.inf

    @property
    def timed(self) -> bool:
        """Whether messages can be delayed (else delivery is immediate and synchronous)."""
        return self.bucket is not None or self.cell is not None or self.latency_s > 0 or self.jitter_s > 0

    def is_up(self, t: float) -> bool:
        return self.outages.is_up(t)

    def _prune(self, now: float) -> None:
        q = self._queue
        while q and q[0][0] <= now:
            self._queued -= q.popleft()[1]

    def queue_bytes(self, now: float) -> int:
        """Bytes accepted and not yet serialised at `now`."""
        self._prune(now)
        return self._queued

    def _time_fits(self, nbytes: int) -> float:
        # Departures are known, so the first moment `nbytes` fits is the end of the departure that frees
        # enough room (or that empties the queue).
        left = self._queued
        t = -math.inf
        for end, n in self._queue:
            if left + nbytes <= self.queue_limit:
                break
            left -= n
            t = end
        return t

    def _serialise(self, nbytes: int, start: float) -> tuple[float, float]:
        outages = self.outages
        while True:
            start = outages.up_at(start)
            end = self.bucket.finish_time(nbytes, start) if self.bucket else start
            down = outages.first_down(start, end) if outages.active else None
            if down is None:
                break
            start = down  # the transmission would overlap an outage: start it again once the link is back
        if self.bucket:
            end = self.bucket.consume(nbytes, start)
        if self.cell is not None:
            # The cell's channel after this sender's own radio: the message waits for its turn there too (the
            # other robots of the cell); an outage during that wait is not checked again (a first-order model).
            _, cell_end = self.cell.consume(nbytes, start)
            end = max(end, cell_end)
        return start, end

    def decide(self, nbytes: int, now: float) -> Decision:
        """Decide the fate of a message of `nbytes` submitted at `now`, and commit it to the link."""
        lost = self.loss.lost()  # drawn for every message, so the loss pattern never depends on timing
        self._prune(now)
        release = now
        if not self.outages.is_up(now):
            return Decision(Verdict.OUTAGE, release)
        if self._queued and self._queued + nbytes > self.queue_limit:
            if not self.block:
                return Decision(Verdict.QUEUE, release)
            release = max(now, self._time_fits(nbytes))
            if not self.outages.is_up(release):
                return Decision(Verdict.OUTAGE, release)
        start, end = self._serialise(nbytes, max(release, self._last_tx_end))
        self._queue.append((end, nbytes))
        self._queued += nbytes
        self._last_tx_end = end
        delay = self.latency_s
        if self.jitter_s > 0:
            delay = max(0.0, delay + self._jitter_rng.uniform(-self.jitter_s, self.jitter_s))
        if lost:
            return Decision(Verdict.LOSS, release, start, end)
        deliver_at = max(end + delay, self._last_deliver)  # FIFO: jitter never reorders
        if self.outages.active and self.outages.first_down(end, deliver_at, include_end=True) is not None:
            return Decision(Verdict.OUTAGE, release, start, end)  # in the air when the link went down
        self._last_deliver = deliver_at
        return Decision(Verdict.ACCEPTED, release, start, end, deliver_at)


def is_passthrough(profile: LinkProfile) -> bool:
    """Whether a profile can neither delay nor drop anything (then the emulator costs nothing)."""
    if not profile.enabled:
        return True
    o = profile.outages
    return (
        profile.bandwidth_kbps == 0
        and profile.cell_kbps == 0
        and profile.latency_ms == 0
        and profile.jitter_ms == 0
        and not o.schedule
        and o.mean_up_s == 0
        and not _loss_possible(profile.loss)
    )


# --------------------------------------------------------------------------- the emulator, real time


@dataclass(slots=True)
class _Pending:
    deliver_at: float
    payload: bytes
    deliver: Callable[[bytes], object]
    msg_type: str
    nbytes: int


_COUNTER_NAMES = ("offered", "accepted", "delivered", "loss", "outage", "queue", "closed", "error")
_PASSED = ("offered", "accepted", "delivered")  # what one message through the pass-through path counts


class LinkEmulator:
    """One emulated link in the sending process: `submit` every message, `close` at the end.

    Thread-safe: any number of threads may submit. `clock` must advance in real seconds (waits sleep for
    real); use `LinkModel` with a fake clock to test the decisions without sleeping.
    """

    def __init__(
        self,
        profile: LinkProfile,
        seed: int,
        name: str,
        clock: Callable[[], float] = time.monotonic,
        *,
        meter: ByteMeter | None = None,
        origin: float | None = None,
        cell: Path | None = None,
    ) -> None:
        self.profile = profile
        self.name = name
        self.meter = meter if meter is not None else ByteMeter(process=name)
        self._clock = clock
        self.origin = clock() if origin is None else origin  # outage windows count from here
        self.passthrough = is_passthrough(profile)
        # `cell`: the file of the AP cell this sender shares (see SharedBucket); used when cell_kbps > 0
        self.cell = SharedBucket(cell, kbps_to_bytes_per_s(profile.cell_kbps), profile.burst_bytes) \
            if cell is not None and profile.cell_kbps > 0 and profile.enabled else None
        self._model = None if self.passthrough else LinkModel(profile, seed, name, self.origin, cell=self.cell)
        self.timed = self._model is not None and self._model.timed
        self._cond = threading.Condition(threading.Lock())
        self._pending: deque[_Pending] = deque()
        self._delivering = False
        self._closing = False
        self._stopped = False
        self._counts = {k: [0, 0] for k in _COUNTER_NAMES}
        self._passed = [0, 0]  # messages, bytes that went through the pass-through path
        self._thread: threading.Thread | None = None
        if self.timed:
            self._thread = threading.Thread(target=self._run, name=f"netem-{name}", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ sending

    def _count(self, key: str, nbytes: int) -> None:
        c = self._counts[key]
        c[0] += 1
        c[1] += nbytes

    def submit(
        self, payload: bytes, deliver: Callable[[bytes], object], msg_type: str, *, retransmit: bool = False
    ) -> Verdict:
        """Offer one message to the link; returns its verdict at once (after a wait under policy "block").

        ACCEPTED: `deliver(payload)` runs at the message's delivery time, on the delivery thread (or in
        this thread, before returning, when the link has no timing). Dropped verdicts never call it.
        If a synchronous `deliver` raises, the error is counted (reason error) and re-raised.
        """
        nbytes = len(payload)
        model = self._model
        if model is None:
            return self._pass(payload, deliver, msg_type, nbytes, retransmit)
        self.meter.count_offered(self.name, msg_type, nbytes, retransmit=retransmit)
        with self._cond:
            self._count("offered", nbytes)
            if self._closing:
                decision = Decision(Verdict.CLOSED, 0.0)
            else:
                decision = model.decide(nbytes, self._clock())
            verdict = decision.verdict
            self._count(verdict.value, nbytes)
            if verdict is Verdict.ACCEPTED and self.timed:
                assert decision.deliver_at is not None
                self._pending.append(_Pending(decision.deliver_at, payload, deliver, msg_type, nbytes))
                if len(self._pending) == 1:
                    self._cond.notify_all()
        if verdict is not Verdict.ACCEPTED:
            self.meter.count_dropped(self.name, msg_type, nbytes, verdict.value)
        elif not self.timed:
            self._deliver_now(payload, deliver, msg_type, nbytes, reraise=True)
        # Under policy "block" the sender waits for its turn even when the link turns out to be down by
        # then: reporting that drop early would let a sender spin through drops while the link is still up.
        if decision.release_at > self._clock():
            self._block_until(decision.release_at)
        return verdict

    def _pass(
        self, payload: bytes, deliver: Callable[[bytes], object], msg_type: str, nbytes: int, retransmit: bool
    ) -> Verdict:
        """A pass-through link: nothing can delay or drop the message, so there is no decision to make. It is
        delivered in the caller's thread and counted after (offered, accepted, delivered under one lock of
        each counter set): per message this path costs about a microsecond."""
        # Read without the lock: a submit racing close() may deliver, as it may when it takes the lock first.
        if self._closing:
            self._count_closed(msg_type, nbytes, retransmit)
            return Verdict.CLOSED
        try:
            deliver(payload)
        except Exception:
            self._count_error(msg_type, nbytes, retransmit)
            raise
        self._count_passed(msg_type, 1, nbytes, retransmit)
        return Verdict.ACCEPTED

    def _count_passed(self, msg_type: str, messages: int, nbytes: int, retransmit: bool) -> None:
        if messages:
            self.meter.count_passed(self.name, msg_type, nbytes, messages=messages, retransmit=retransmit)
            with self._cond:
                passed = self._passed  # offered, accepted and delivered at once: added in by counters()
                passed[0] += messages
                passed[1] += nbytes

    def _count_closed(self, msg_type: str, nbytes: int, retransmit: bool) -> None:
        self.meter.count_offered(self.name, msg_type, nbytes, retransmit=retransmit)
        self.meter.count_dropped(self.name, msg_type, nbytes, "closed")
        with self._cond:
            self._count("offered", nbytes)
            self._count("closed", nbytes)

    def _count_error(self, msg_type: str, nbytes: int, retransmit: bool) -> None:
        self.meter.count_offered(self.name, msg_type, nbytes, retransmit=retransmit)
        self.meter.count_dropped(self.name, msg_type, nbytes, "error")
        with self._cond:
            self._count("offered", nbytes)
            self._count("accepted", nbytes)
            self._count("error", nbytes)

    def submit_all(
        self, payloads: Sequence[bytes], deliver: Callable[[Any, bytes], object], msg_type: str, *,
        tags: Sequence[Any] | None = None, retransmit: bool = False,
    ) -> list[Verdict]:
        """`submit` each payload in order, with `deliver(tag, payload)` for the i-th, its tag being `tags[i]`
        (default: i); returns their verdicts.

        For a burst of messages (a model's chunks, tagged with their keys: `deliver` can then be the put itself,
        `partial(session.put, congestion_control=...)`, with no Python frame per message). A link that can delay
        or drop submits them one by one, as `submit` does, timing and all. On a pass-through link the burst is
        delivered in this thread and counted once at the end, so that a message costs its deliver call alone (a
        model of 1 KiB chunks: ~0.3 us a chunk instead of ~1.5); messages left after a close() are CLOSED; a
        deliver that raises is counted (reason error) after the ones before it, and re-raised (the ones after it
        are not offered)."""
        if tags is None:
            tags = range(len(payloads))
        elif len(tags) != len(payloads):
            raise ValueError(f"{len(tags)} tags for {len(payloads)} payloads")
        if self._model is not None:
            return [self.submit(p, partial(deliver, t), msg_type, retransmit=retransmit)
                    for t, p in zip(tags, payloads, strict=True)]
        sent = 0  # payloads delivered; their bytes are summed once at the end
        try:
            for tag, payload in zip(tags, payloads, strict=True):
                if self._closing:  # read without the lock, as in _pass
                    break
                deliver(tag, payload)
                sent += 1
        except Exception:
            self._count_passed(msg_type, sent, sum(map(len, payloads[:sent])), retransmit)
            self._count_error(msg_type, len(payloads[sent]), retransmit)
            raise
        self._count_passed(msg_type, sent, sum(map(len, payloads[:sent])), retransmit)
        for payload in payloads[sent:]:
            self._count_closed(msg_type, len(payload), retransmit)
        return [Verdict.ACCEPTED] * sent + [Verdict.CLOSED] * (len(payloads) - sent)

    def _deliver_now(
        self, payload: bytes, deliver: Callable[[bytes], object], msg_type: str, nbytes: int, reraise: bool
    ) -> None:
        try:
            deliver(payload)
        except Exception:
            self.meter.count_dropped(self.name, msg_type, nbytes, "error")
            with self._cond:
                self._count("error", nbytes)
            if reraise:
                raise
            log.exception("link %s: deliver of a %s message (%d bytes) failed", self.name, msg_type, nbytes)
            return
        self.meter.count_delivered(self.name, msg_type, nbytes)
        with self._cond:
            self._count("delivered", nbytes)

    def _block_until(self, t: float) -> None:
        # Backpressure for queue_policy "block": the slot is already reserved; the sender just waits for it.
        with self._cond:
            while not self._closing and (left := t - self._clock()) > 0:
                self._cond.wait(left)

    # ------------------------------------------------------------------ delivery thread

    def _run(self) -> None:
        cond = self._cond
        while True:
            with cond:
                while True:
                    if self._stopped:
                        return
                    if self._pending:
                        left = self._pending[0].deliver_at - self._clock()
                        if left <= 0:
                            break
                        cond.wait(left)
                    else:
                        cond.wait()
                item = self._pending.popleft()
                self._delivering = True
            try:
                self._deliver_now(item.payload, item.deliver, item.msg_type, item.nbytes, reraise=False)
            finally:
                with cond:
                    self._delivering = False
                    cond.notify_all()

    # ------------------------------------------------------------------ link state

    def _now(self, t: float | None) -> float:
        return self._clock() if t is None else t

    def is_up(self, t: float | None = None) -> bool:
        """Whether the link is up at clock time t (default: now)."""
        if self._model is None:
            return True
        with self._cond:
            return self._model.is_up(self._now(t))

    def up_at(self, t: float | None = None) -> float:
        """The earliest clock time >= t (default: now) at which the link is up."""
        t = self._now(t)
        if self._model is None:
            return t
        with self._cond:
            return self._model.outages.up_at(t)

    def wait_until_up(self, timeout: float | None = None) -> bool:
        """Sleep until the link is up (or timeout seconds, or close()); returns whether it is up."""
        deadline = None if timeout is None else self._clock() + timeout
        with self._cond:
            while not self._closing:
                now = self._clock()
                up = self._model.outages.up_at(now) if self._model is not None else now
                if up <= now:
                    return True
                wake = up if deadline is None else min(up, deadline)
                if wake <= now:
                    return False
                self._cond.wait(wake - now)
            return self._model is None or self._model.is_up(self._clock())

    def outage_windows(self, until: float | None = None) -> list[tuple[float, float]]:
        """The link's down windows (clock times) that start before `until` (default: now)."""
        if self._model is None:
            return []
        with self._cond:
            return self._model.outages.windows(self._now(until))

    def queue_bytes(self) -> int:
        """Bytes accepted and not yet serialised."""
        if self._model is None:
            return 0
        with self._cond:
            return self._model.queue_bytes(self._clock())

    def cell_backlog(self) -> tuple[float, float]:
        """(seconds of backlog, rate in bytes/s) of the shared cell this link sends in; (0, 0) without one."""
        if self.cell is None:
            return 0.0, 0.0
        return self.cell.backlog_s(self._clock()), self.cell.rate

    def pending_bytes(self) -> int:
        """Bytes accepted and not yet handed to the transport (serialising, or on their way: the link's latency)."""
        with self._cond:
            return sum(p.nbytes for p in self._pending)

    def pending(self) -> int:
        """Messages accepted and not yet delivered."""
        with self._cond:
            return len(self._pending) + int(self._delivering)

    def counters(self) -> dict[str, dict[str, int]]:
        """Messages and bytes per outcome: offered, accepted, delivered, loss, outage, queue, closed, error."""
        with self._cond:
            pm, pb = self._passed
            return {k: {"messages": m + pm * (k in _PASSED), "bytes": b + pb * (k in _PASSED)}
                    for k, (m, b) in self._counts.items()}

    # ------------------------------------------------------------------ shutdown

    def close(self, flush: bool = True, timeout: float | None = 10.0) -> int:
        """Stop the link: with flush, deliver what is pending (in real time, up to timeout s); discard the rest.

        Later submits return CLOSED; blocked senders are released. Returns how many messages were discarded
        (counted as dropped, reason closed). Idempotent.
        """
        with self._cond:
            if self._stopped:
                return 0
            self._closing = True
            self._cond.notify_all()
            # A deliver callback that closes its own link must not wait for itself.
            if flush and self._thread is not None and self._thread is not threading.current_thread():
                deadline = None if timeout is None else time.monotonic() + timeout
                while self._pending or self._delivering:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        break
                    self._cond.wait(left)
            discarded = list(self._pending)
            self._pending.clear()
            for item in discarded:
                self._count("closed", item.nbytes)
            self._stopped = True
            self._cond.notify_all()
        for item in discarded:
            self.meter.count_dropped(self.name, item.msg_type, item.nbytes, "closed")
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)  # a deliver stuck in the transport must not hang shutdown forever
        if self.cell is not None:
            self.cell.close()
        return len(discarded)

    def __enter__(self) -> LinkEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
