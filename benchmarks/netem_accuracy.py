"""How closely the link emulator keeps its profile: configured vs measured, printed as JSON.

    .venv/bin/python benchmarks/netem_accuracy.py [--seconds 2] [--messages 100000] [--seed 1]

Per profile:
- loss rate and mean loss-burst length from `LinkModel` over --messages messages (decisions only);
- bandwidth from a real-time `LinkEmulator` run (loss and latency off, 1 KiB messages offered faster
  than the link, --seconds long): delivered bytes after the first over the first-to-last delivery time;
- latency and jitter from a real-time run at a low rate (messages further apart than twice the jitter,
  so FIFO ordering never adds delay): delivery - submit, minus the serialisation time;
- fraction of time down, for profiles with outages, over 10 000 s of schedule.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout, not the installed one

from common.config import LinkProfile  # noqa: E402
from common.netem import GilbertElliottLoss, LinkEmulator, LinkModel, Verdict, kbps_to_bytes_per_s  # noqa: E402

PROFILES: dict[str, dict[str, Any]] = {
    "wireless-250k-bern10": {
        "bandwidth_kbps": 250, "burst_bytes": 1024, "latency_ms": 50, "jitter_ms": 20, "loss": {"p": 0.1},
    },
    "wireless-100k-ge": {
        "bandwidth_kbps": 100, "burst_bytes": 1024, "latency_ms": 200, "jitter_ms": 0,
        "loss": {"model": "gilbert_elliott", "p_good_to_bad": 0.02, "p_bad_to_good": 0.25},
    },
    "lte-2000k-ge-partial": {
        "bandwidth_kbps": 2000, "burst_bytes": 4096, "latency_ms": 30, "jitter_ms": 10,
        "loss": {"model": "gilbert_elliott", "p_good_to_bad": 0.05, "p_bad_to_good": 0.3,
                 "loss_good": 0.01, "loss_bad": 0.6},
    },
    "flaky-50k-outages": {
        "bandwidth_kbps": 50, "burst_bytes": 512, "latency_ms": 10, "jitter_ms": 5, "loss": {"p": 0.3},
        "outages": {"mean_up_s": 4.0, "mean_down_s": 1.0},
    },
}  # fmt: skip


def _runs(flags: list[bool]) -> list[int]:
    runs, cur = [], 0
    for f in flags:
        if f:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    return runs + ([cur] if cur else [])


def measure_loss(prof: LinkProfile, seed: int, messages: int) -> dict[str, float]:
    """Loss rate and mean burst length from the decisions alone (no outages, no timing)."""
    quiet = prof.model_copy(update={"outages": type(prof.outages)(), "bandwidth_kbps": 0.0})
    m = LinkModel(quiet, seed, "bench")
    flags = [m.decide(1024, 0.0).verdict is Verdict.LOSS for _ in range(messages)]
    runs = _runs(flags)
    return {"loss_rate": sum(flags) / messages, "mean_burst": statistics.fmean(runs) if runs else 0.0}


def measure_bandwidth(prof: LinkProfile, seed: int, seconds: float) -> float:
    """Delivered kbit/s on a real emulator with loss, latency and outages off."""
    size = 1024
    clean = LinkProfile(bandwidth_kbps=prof.bandwidth_kbps, burst_bytes=size, queue_limit_bytes=10**9)
    n = max(3, int(seconds * kbps_to_bytes_per_s(prof.bandwidth_kbps) / size) + 1)
    times: list[float] = []
    emu = LinkEmulator(clean, seed, "bench")
    for _ in range(n):
        emu.submit(bytes(size), lambda _b: times.append(time.monotonic()), "bench")
    emu.close(timeout=seconds * 2 + 5)
    return (len(times) - 1) * size * 8 / 1000 / (times[-1] - times[0])


def _index(b: bytes) -> int:
    return int.from_bytes(b[:4], "little")


def measure_latency(prof: LinkProfile, seed: int, seconds: float) -> dict[str, float]:
    """Delay stats (ms) on a real emulator at a rate low enough that nothing queues."""
    size = 64
    clean = LinkProfile(
        bandwidth_kbps=prof.bandwidth_kbps, burst_bytes=max(prof.burst_bytes, size),
        latency_ms=prof.latency_ms, jitter_ms=prof.jitter_ms,
    )  # fmt: skip
    gap = max(0.01, 2.5 * prof.jitter_ms / 1000)
    sent: dict[int, float] = {}
    delays: list[float] = []
    emu = LinkEmulator(clean, seed, "bench")
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < seconds:
        target = t0 + i * gap
        while (left := target - time.monotonic()) > 0:
            time.sleep(left)
        sent[i] = time.monotonic()
        emu.submit(i.to_bytes(4, "little"), lambda b: delays.append(time.monotonic() - sent[_index(b)]), "bench")
        i += 1
    emu.close(timeout=5)
    ms = [d * 1000 for d in delays]
    return {
        "latency_ms_mean": statistics.fmean(ms),
        "delay_ms_min": min(ms),
        "delay_ms_max": max(ms),
        "jitter_ms_measured_halfrange": (max(ms) - min(ms)) / 2,
        "samples": len(ms),
    }


def expected_burst(prof: LinkProfile) -> float | None:
    loss = prof.loss
    if loss.model == "bernoulli":
        return 1.0 / (1.0 - loss.p) if loss.p < 1 else None  # geometric run length of independent losses
    if loss.model == "gilbert_elliott" and loss.loss_good == 0 and loss.loss_bad == 1:
        return 1.0 / loss.p_bad_to_good
    return None  # no closed form worth quoting for partial GE losses


def expected_loss(prof: LinkProfile) -> float:
    loss = prof.loss
    if loss.model == "bernoulli":
        return loss.p
    if loss.model == "gilbert_elliott":
        ge = GilbertElliottLoss(loss.p_good_to_bad, loss.p_bad_to_good, loss.loss_good, loss.loss_bad, random.Random())
        return ge.expected_loss_rate
    return 0.0


def measure_overhead(n: int = 20_000) -> dict[str, float]:
    """Microseconds per submit: pass-through, synchronous lossy, and timed (thread-scheduled) links."""
    out = {}
    for label, spec in (
        ("passthrough", {}),
        ("sync_loss", {"loss": {"p": 0.1}}),
        ("timed", {"latency_ms": 1, "loss": {"p": 0.1}, "queue_limit_bytes": 10**9}),
    ):
        emu = LinkEmulator(LinkProfile.model_validate(spec), 1, "bench")
        payload = bytes(100)
        t0 = time.perf_counter()
        for _ in range(n):
            emu.submit(payload, lambda _b: None, "bench")
        out[label] = round((time.perf_counter() - t0) / n * 1e6, 2)
        emu.close(timeout=10)
    return out


def measure_upload(seconds_hint: float = 17.6) -> dict[str, float]:
    """docs/contract.md §6's example in real time: a 550 KB model in 1 KiB chunks over a 250 kbit/s link."""
    prof = LinkProfile(bandwidth_kbps=250, burst_bytes=1024)
    done: list[float] = []
    emu = LinkEmulator(prof, 1, "bench")
    t0 = time.monotonic()
    for _ in range(550_000 // 1024):
        emu.submit(bytes(1024), lambda _b: done.append(time.monotonic()), "model_chunk")
    emu.close(timeout=seconds_hint * 2)
    return {"chunks": len(done), "expected_s": round((550_000 // 1024 - 1) * 1024 / 31_250, 2),
            "measured_s": round(done[-1] - t0, 2)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="real-time length of each bandwidth/latency run")
    ap.add_argument("--messages", type=int, default=100_000, help="messages for the loss statistics")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", nargs="*", help="profile names to run (default: all)")
    ap.add_argument("--upload", action="store_true", help="also time a 550 KB model over 250 kbit/s (~18 s)")
    args = ap.parse_args()
    out: dict[str, Any] = {"seed": args.seed, "seconds": args.seconds, "messages": args.messages, "profiles": {}}
    for name, spec in PROFILES.items():
        if args.only and name not in args.only:
            continue
        prof = LinkProfile.model_validate(spec)
        loss = measure_loss(prof, args.seed, args.messages)
        bw = measure_bandwidth(prof, args.seed, args.seconds)
        lat = measure_latency(prof, args.seed, args.seconds)
        row: dict[str, Any] = {
            "configured": {
                "bandwidth_kbps": prof.bandwidth_kbps,
                "loss_rate": expected_loss(prof),
                "mean_burst": expected_burst(prof),
                "latency_ms": prof.latency_ms,
                "jitter_ms": prof.jitter_ms,
            },
            "measured": {
                "bandwidth_kbps": round(bw, 2),
                **{k: round(v, 4) for k, v in loss.items()},
                **{k: round(v, 2) for k, v in lat.items()},
            },
        }
        row["bandwidth_error_pct"] = round(100 * (bw / prof.bandwidth_kbps - 1), 2)
        # 64-byte probes always fit the refilled bucket, so the delay is latency + jitter alone; the 99 %
        # interval of the mean delay is set by the jitter (uniform: sd = jitter / sqrt(3)).
        row["latency_error_ms"] = round(lat["latency_ms_mean"] - prof.latency_ms, 2)
        row["latency_ci99_ms"] = round(2.5758 * prof.jitter_ms / math.sqrt(3) / math.sqrt(lat["samples"]), 2)
        o = prof.outages
        if o.mean_up_s > 0 or o.schedule:
            m = LinkModel(prof, args.seed, "bench")
            w = m.outages.windows(10_000.0)
            row["configured"]["down_fraction"] = o.mean_down_s / (o.mean_up_s + o.mean_down_s) if o.mean_up_s else None
            row["measured"]["down_fraction"] = round(sum(e - s for s, e in w) / 10_000.0, 4)
        out["profiles"][name] = row
    out["submit_overhead_us"] = measure_overhead()
    if args.upload:
        out["model_upload_250kbps"] = measure_upload()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
