"""When to ask again for a model's chunks: repair that tells a late chunk from a lost one (pure, clock-free).

The AP (edge.model_receiver) keeps one `RepairPlanner` per open model and feeds it what it sees, each call
with the time (`now`), so that the whole decision logic runs under a fake clock in tests:

- `arrived(index, nbytes, now)`: a chunk came on the upload's stream (the subscription);
- `replied(index, nbytes, now)`: a chunk came as a reply to a repair query;
- `due(now)`: the missing data chunks to ask for now; `asked(indices, now)` records the request;
- `settled(now)`: nothing more is worth waiting for (every chunk in, or every missing one given up).

What the planner estimates, as transports do:

- the upload's **delivery rate** (bytes/s), measured from the stream's own arrivals (a prior, the link's
  configured rate, until enough have come);
- the **round-trip time** of a repair query, from its replies, as TCP's RTO (RFC 6298): SRTT, RTTVAR and
  RTO = SRTT + 4 * RTTVAR, only from requests whose chunks were asked for the first time (Karn), 1 s before
  any sample;
- the **lateness** of stream arrivals against their expected time, as an RTTVAR-like mean deviation.

The stream is FIFO (Zenoh over TCP; the emulator never reorders), so a missing chunk is judged by where it sits:

- **behind the front** (a later chunk of the stream has arrived): it was lost, once `floor_s` has passed since
  the first later chunk came (a FIFO stream has no reordering to wait for: RFC 9002's packet threshold);
- **beyond the front** (nothing after it has come yet): it is expected at front time + (its byte offset -
  the front's) / rate (RFC 9002's time threshold, in bytes instead of packets), and late, not lost, until
  that time plus a margin (max(9/8 RTT, 4 * lateness), within [floor_s, cap_s]). Past it, the first
  `PROBE_CHUNKS` are asked for (a probe, like QUIC's PTO: a stalled stream costs two chunks, not the whole
  tail); the rest count as lost only once the link has been shown to deliver after their expected time (a
  repair reply came later than that), since a stalled stream delays a reply as much as its own chunks.

A chunk asked for is not asked again while its reply can still be on the way: until ask time + RTO *
2^(asks-1) (back-off per chunk, RFC 6298 5.5) + the time the link needs to carry the chunks before it in
the same request. After `attempts` asks, and that deadline, it is given up (the receiver fills it by FEC,
peer mean or fallback). A robot that answers some requests gets more asks (`ask_limit`): on a lossy radio a chunk
whose request or reply was lost three times running is bad luck, not a dead robot (at 20 % loss each way, one lost
chunk in 21).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

#: RFC 6298 2.1: the RTO before any RTT sample.
INITIAL_RTO_S = 1.0
#: The RTT assumed before any sample, for the time threshold (RFC 9002 6.2.2 uses 333 ms).
INITIAL_RTT_S = 0.333
#: Missing chunks beyond the stream's front asked for by time alone when the stream goes quiet (a probe).
PROBE_CHUNKS = 2
#: Stream arrivals needed before the measured rate replaces the prior.
RATE_SAMPLES = 4
#: The shortest span of stream arrivals a rate is measured over (s): a burst read at once says nothing.
RATE_MIN_SPAN_S = 0.05
#: While the robot answers repairs, a chunk may be asked up to this many times `attempts` before it is given up.
PERSIST_FACTOR = 4
#: ...as often as it takes for a live robot's chunk to be given up this rarely (failures in a row at the measured
#: share of unanswered requests).
GIVE_UP_ODDS = 1e-4


@dataclass
class RttEstimator:
    """RFC 6298's smoothed RTT and its variation; `rto()` clamped to [floor_s, cap_s]."""

    srtt: float | None = None
    rttvar: float = 0.0
    samples: int = 0

    def sample(self, rtt: float) -> None:
        """One round-trip time (s); negative samples are ignored."""
        if rtt < 0:
            return
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2.0
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt)
            self.srtt = 0.875 * self.srtt + 0.125 * rtt
        self.samples += 1

    def rto(self, floor_s: float, cap_s: float) -> float:
        raw = INITIAL_RTO_S if self.srtt is None else self.srtt + 4.0 * self.rttvar
        return min(cap_s, max(floor_s, raw))

    @property
    def rtt(self) -> float:
        """SRTT, or the initial guess before any sample."""
        return INITIAL_RTT_S if self.srtt is None else self.srtt


@dataclass
class _Ask:
    count: int = 0
    deadline: float = 0.0  # the reply may still come until then
    first_at: float = 0.0


@dataclass
class RepairPlanner:
    """The repair decisions for one model upload; see the module docstring. Calls must come with a
    non-decreasing `now`.

    `sizes`: the wire size of every chunk in send order (data chunks, then parity); `n_data`: how many are
    data (only those are asked for); `opened_at`: when the manifest came (the stream's start);
    `prior_rate`: bytes/s assumed before the rate is measured (None: unknown); `attempts`: asks per chunk
    (0: never ask, only decide when a chunk counts as lost); `floor_s` / `cap_s`: the bounds of every
    derived wait; `reply_cap_s`: the bound of the RTO; `defer_s`: added to when a chunk counts as lost (an AP that
    leaves the asking to the robot's home AP, which forwards what it repairs)."""

    sizes: Sequence[int]
    n_data: int
    opened_at: float
    prior_rate: float | None = None
    attempts: int = 3
    floor_s: float = 0.2
    cap_s: float = 30.0
    reply_cap_s: float = 5.0
    defer_s: float = 0.0
    rtt: RttEstimator = field(default_factory=RttEstimator)

    def __post_init__(self) -> None:
        if not 0 <= self.n_data <= len(self.sizes):
            raise ValueError(f"n_data {self.n_data} must be within the {len(self.sizes)} chunks")
        if self.attempts < 0:
            raise ValueError(f"attempts must be >= 0, got {self.attempts}")
        if self.prior_rate is not None and self.prior_rate <= 0:
            raise ValueError(f"prior_rate must be > 0 bytes/s, got {self.prior_rate}")
        self.floor_s = max(0.0, min(self.floor_s, self.cap_s))
        self.offsets: list[int] = []
        total = 0
        for n in self.sizes:
            self.offsets.append(total)
            total += int(n)
        self.have = bytearray(len(self.sizes))
        self.n_have_data = 0
        self.front = -1  # the highest index that came on the stream
        self.front_at = self.opened_at
        self.passed_at: dict[int, float] = {}  # a missing index behind the front -> when the stream passed it
        self.asks: dict[int, _Ask] = {}
        self.given_up: set[int] = set()
        self.repaired: set[int] = set()  # data chunks that came by a repair reply before the stream
        self.last_reply_at: float | None = None
        self.answered = 0  # repair requests some reply came for
        self.lateness = 0.0  # mean deviation of stream arrivals from their expected time (s)
        self._stream_n = 0
        self._stream_bytes = 0
        self._stream_first: tuple[float, int] | None = None  # (time, bytes) of the first stream arrival
        self._stream_last = self.opened_at
        self._requests: list[tuple[float, frozenset[int], bool]] = []  # (time, indices, Karn-clean) not sampled yet
        self.counts = {"asked": 0, "asks": 0, "requests": 0, "spurious": 0, "repaired": 0, "probes": 0}

    # ----------------------------------------------------------------- what the receiver saw

    @property
    def rate(self) -> float | None:
        """Bytes/s the stream delivers: measured once RATE_SAMPLES chunks came over RATE_MIN_SPAN_S, else the prior."""
        if self._stream_first is not None and self._stream_n >= RATE_SAMPLES:
            t0, b0 = self._stream_first
            span = self._stream_last - t0
            if span >= RATE_MIN_SPAN_S:
                return (self._stream_bytes - b0) / span
        return self.prior_rate

    def _take(self, index: int) -> bool:
        if not 0 <= index < len(self.sizes) or self.have[index]:
            return False
        self.have[index] = 1
        if index < self.n_data:
            self.n_have_data += 1
        self.passed_at.pop(index, None)
        self.given_up.discard(index)
        return True

    def arrived(self, index: int, nbytes: int, now: float) -> None:
        """A chunk came on the upload's stream at `now`."""
        if not 0 <= index < len(self.sizes):
            return
        if index in self.asks and not self.have[index]:
            self.counts["spurious"] += 1  # asked for, yet it came on the stream: it was late, not lost
        if not self._take(index):
            return
        rate = self.rate
        if rate and index > self.front:
            expected = self.front_at + (self.offsets[index] - self.offsets[max(self.front, 0)]) / rate \
                if self.front >= 0 else None
            if expected is not None:
                self.lateness = 0.75 * self.lateness + 0.25 * abs(now - expected)
        self._stream_n += 1
        self._stream_bytes += int(nbytes)
        if self._stream_first is None:
            self._stream_first = (now, int(nbytes))
        self._stream_last = now
        if index > self.front:
            for i in range(self.front + 1, index):
                if not self.have[i]:
                    self.passed_at.setdefault(i, now)
            self.front, self.front_at = index, now

    def replied(self, items: Sequence[tuple[int, int]], now: float) -> None:
        """The replies of one repair request came by `now`, as (index, nbytes): one RTT sample for the request
        (Karn: only when each of its chunks was asked for the first time), and evidence that the link works."""
        if not items:
            return
        self.last_reply_at = now if self.last_reply_at is None else max(self.last_reply_at, now)
        self.answered += 1
        first = items[0][0]
        for k, (t, indices, clean) in enumerate(self._requests):
            if first in indices:
                ask = self.asks.get(first)
                if clean and ask is not None and ask.count == 1:  # Karn: an ambiguous reply is no sample
                    rate = self.rate
                    carried = sum(n for _, n in items)
                    self.rtt.sample(now - t - (carried / rate if rate else 0.0))
                del self._requests[k]
                break
        for index, _ in items:
            if self._take(index):
                self.counts["repaired"] += 1
                self.repaired.add(index)

    # ----------------------------------------------------------------- decisions

    def margin(self) -> float:
        """How late past its expected arrival a chunk may be before it counts as lost."""
        return min(self.cap_s, max(self.floor_s, 1.125 * self.rtt.rtt, 4.0 * self.lateness))

    def expected_at(self, index: int) -> float:
        """When a chunk beyond the front is expected, from the front's arrival and the delivery rate."""
        rate = self.rate
        if not rate:
            return self.front_at
        base = self.offsets[self.front] + self.sizes[self.front] if self.front >= 0 else 0
        return self.front_at + (self.offsets[index] + self.sizes[index] - base) / rate

    def _dead_at(self) -> float | None:
        """When the stream counts as ended: a repair reply came after its last arrival (the link works) and the
        stream's next chunk did not follow within the margin (a stalled TCP stream releases both together)."""
        if self.last_reply_at is None or self.last_reply_at < self.front_at or self.front + 1 >= len(self.sizes):
            return None
        rate = self.rate
        return self.last_reply_at + self.margin() + self.defer_s + (self.sizes[self.front + 1] / rate if rate else 0.0)

    def _lost_at(self, index: int) -> float:
        """When a never-asked missing chunk is overdue: behind the front, `floor_s` after the stream passed it;
        beyond, its expected arrival plus the margin."""
        if index in self.passed_at:
            return self.passed_at[index] + self.floor_s + self.defer_s
        return self.expected_at(index) + self.margin() + self.defer_s

    def missing(self) -> list[int]:
        return [i for i in range(self.n_data) if not self.have[i]]

    def ask_limit(self) -> int:
        """Asks per chunk before it is given up: `attempts`, and more while the robot answers (at most
        `PERSIST_FACTOR` times as many): as many as it takes for that many failures in a row, at the share of
        requests this model's replies answered, to be as unlikely as `GIVE_UP_ODDS`. A robot that never answered
        gets `attempts`; one that answers every request, too."""
        if self.attempts == 0 or self.counts["requests"] == 0 or self.answered == 0:
            return self.attempts
        unanswered = 1.0 - self.answered / self.counts["requests"]
        if unanswered <= 0.0:
            return self.attempts
        needed = math.ceil(math.log(GIVE_UP_ODDS) / math.log(unanswered))
        return max(self.attempts, min(self.attempts * PERSIST_FACTOR, needed))

    def due(self, now: float) -> list[int]:
        """The missing data chunks to ask for at `now` (none asked again while its reply can be on the way)."""
        if self.attempts == 0:
            return []
        out: list[int] = []
        # Probes beyond the front still unanswered count against the budget: a stalled stream costs PROBE_CHUNKS.
        probes = sum(1 for i, a in self.asks.items() if not self.have[i] and i > self.front and i not in self.passed_at
                     and i not in self.given_up)
        dead_at = self._dead_at()
        limit = self.ask_limit()
        for i in self.missing():
            if i in self.given_up:
                continue
            ask = self.asks.get(i)
            if ask is not None:
                if ask.count < limit and now >= ask.deadline:
                    out.append(i)
                continue
            lost_at = self._lost_at(i)
            if i in self.passed_at:
                if now >= lost_at:
                    out.append(i)
                continue
            if now < lost_at:
                break  # beyond the front, in order: the later ones are expected later still
            if dead_at is not None and now >= dead_at:
                out.append(i)  # the link delivers replies, yet the stream did not go on after them: lost
            elif probes < PROBE_CHUNKS:
                probes += 1
                out.append(i)
        return out

    def asked(self, indices: Iterable[int], now: float) -> None:
        """The chunks were asked for at `now` in one request (replies come in this order)."""
        wanted = sorted(set(indices))
        if not wanted:
            return
        rate = self.rate
        rto_base = self.rtt.rto(self.floor_s, self.reply_cap_s)
        carried = 0
        clean = True
        probes = sum(1 for i in wanted if i not in self.asks and i not in self.passed_at)
        for i in wanted:
            ask = self.asks.setdefault(i, _Ask(first_at=now))
            clean = clean and ask.count == 0
            ask.count += 1
            carried += self.sizes[i] if 0 <= i < len(self.sizes) else 0
            backoff = rto_base * 2 ** (ask.count - 1)
            ask.deadline = now + min(self.cap_s, backoff) + (carried / rate if rate else 0.0)
            self.counts["asks"] += 1
            if ask.count == 1:
                self.counts["asked"] += 1
        self.counts["requests"] += 1
        self.counts["probes"] += probes
        self._requests.append((now, frozenset(wanted), clean))
        del self._requests[:-16]  # old requests whose replies never came are no samples

    def _give_up(self, now: float) -> None:
        # In index order: once a chunk beyond the front is given up (asked `attempts` times, no reply), the link
        # delivers nothing, so the never-asked ones after it are given up too once they are overdue.
        dead = False
        limit = self.ask_limit()
        for i in self.missing():
            if i in self.given_up:
                dead = dead or i not in self.passed_at
                continue
            ask = self.asks.get(i)
            if ask is not None:
                if ask.count >= limit and now >= ask.deadline:
                    self.given_up.add(i)
                    dead = dead or i not in self.passed_at
            elif (self.attempts == 0 or dead) and now >= self._lost_at(i):
                self.given_up.add(i)

    def settled(self, now: float) -> bool:
        """Every data chunk is in, or every missing one was given up: finish the model now."""
        if self.n_have_data == self.n_data:
            return True
        self._give_up(now)
        if self.attempts > 0 and not self.given_up:
            return False
        return all(i in self.given_up for i in self.missing())

    def next_due(self, now: float) -> float | None:
        """The earliest time after `now` at which `due` or `settled` may change without a new arrival."""
        times = [a.deadline for i, a in self.asks.items() if not self.have[i] and a.deadline > now]
        for i in self.missing():
            if i not in self.asks:
                t = self._lost_at(i)
                if t > now:
                    times.append(t)
                break
        return min(times) if times else None

    def summary(self) -> dict[str, object]:
        """For report.json: what was asked, what was late (spurious) or repaired, and the estimates."""
        rate = self.rate
        return {**self.counts, "given_up": len(self.given_up),
                "rate_Bps": None if rate is None else round(rate, 1),
                "srtt_s": None if self.rtt.srtt is None else round(self.rtt.srtt, 4),
                "rttvar_s": round(self.rtt.rttvar, 4), "rto_s": round(self.rtt.rto(self.floor_s, self.reply_cap_s), 4),
                "lateness_s": round(self.lateness, 4), "margin_s": round(self.margin(), 4),
                # when the stream's first and last chunks came (the receiver's clock) and its bytes: a cell's
                # use while uploads overlap is measured from these
                "stream_first": None if self._stream_first is None else round(self._stream_first[0], 4),
                "stream_last": round(self._stream_last, 4), "stream_bytes": self._stream_bytes}
