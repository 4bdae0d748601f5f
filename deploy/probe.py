#!/usr/bin/env python3
"""A small Zenoh probe to check a bjot deployment (and used by the deploy/security/netns tests).

    probe.py router --config router.json5                  a router (Zenoh router mode from Python)
    probe.py sub    --config client.json5 --key 'bjot/m1/**' --seconds 5
    probe.py pub    --config client.json5 --key bjot/m1/robot/0/status --count 3
    probe.py sink   --config router.json5 --key bjot/m1/probe --bytes N   router + timed receiver
    probe.py stream --config client.json5 --key bjot/m1/probe --bytes N   timed BLOCK put stream

Every command prints one JSON line per event on stdout (`{"event": "ready"}` once the session is
open) so a script can follow it; a session that cannot open prints `{"event": "refused", ...}` and
exits 3. Extra config entries: `--cfg KEY:JSON5` (repeatable), as Zenoh's own examples take them.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

import zenoh


def emit(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def load_config(args: argparse.Namespace) -> zenoh.Config:
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    for item in args.cfg:
        key, _, value = item.partition(":")
        conf.insert_json5(key, value)
    return conf


def open_or_exit(args: argparse.Namespace) -> zenoh.Session:
    try:
        return zenoh.open(load_config(args))
    except zenoh.ZError as e:
        emit("refused", error=str(e).split(" at ")[0])
        sys.exit(3)


def cmd_router(args: argparse.Namespace) -> None:
    with open_or_exit(args):
        emit("ready")
        time.sleep(args.seconds)


def cmd_sub(args: argparse.Namespace) -> None:
    with open_or_exit(args) as session:
        sub = session.declare_subscriber(args.key)
        emit("ready")
        end = time.monotonic() + args.seconds
        got = 0
        while time.monotonic() < end and (args.count <= 0 or got < args.count):
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            got += 1
            emit("sample", key=str(sample.key_expr), bytes=len(sample.payload.to_bytes()))
        emit("done", samples=got)


def cmd_pub(args: argparse.Namespace) -> None:
    with open_or_exit(args) as session:
        emit("ready")
        time.sleep(args.delay)
        for i in range(args.count):
            session.put(args.key, f"probe {i}".encode(), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(args.linger)
        emit("done", puts=args.count)


def cmd_sink(args: argparse.Namespace) -> None:
    """Count bytes arriving on `key` until `bytes` have come; report the monotonic time of the last one.

    CLOCK_MONOTONIC is one clock for the whole host (network namespaces do not change it), so the
    test subtracts the sender's `t_start` from this `t_end` to time a transfer across processes.
    """
    state: dict[str, Any] = {"first": None, "end": None, "bytes": 0, "messages": 0}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        state["first"] = state["first"] or now
        state["bytes"] += len(sample.payload.to_bytes())
        state["messages"] += 1
        state["end"] = now
        if state["bytes"] >= args.bytes:
            done.set()

    with open_or_exit(args) as session:
        sub = session.declare_subscriber(args.key, on_sample)
        emit("ready")
        done.wait(args.seconds)
        sub.undeclare()
        result = {"bytes": state["bytes"], "messages": state["messages"], "t_first": state["first"],
                  "t_end": state["end"]}
        session.put(f"{args.key}/ack", json.dumps(result).encode())  # the sender may close now
        emit("done", **result)
        time.sleep(args.linger)


def cmd_stream(args: argparse.Namespace) -> None:
    """`bytes` in `chunk`-sized BLOCK puts (how a model upload leaves a robot), timed from the first put.

    A put returns once Zenoh has queued it, long before a slow link has carried it: the stream keeps
    its session open until the sink's ack (or `--seconds`), so closing cannot cut the transfer short.
    """
    acked = threading.Event()
    with open_or_exit(args) as session:
        ack = session.declare_subscriber(f"{args.key}/ack", lambda _sample: acked.set())
        pub = session.declare_publisher(args.key, congestion_control=zenoh.CongestionControl.BLOCK)
        emit("ready")
        time.sleep(args.delay)
        sent = 0
        chunk = bytes(args.chunk)
        t_start = time.monotonic()
        while sent < args.bytes:
            n = min(args.chunk, args.bytes - sent)
            pub.put(chunk[:n])
            sent += n
        emit("sent", bytes=sent, t_start=t_start, t_queued=time.monotonic())
        emit("acked" if acked.wait(args.seconds) else "no-ack")
        time.sleep(args.linger)
        pub.undeclare()
        ack.undeclare()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="probe.py", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, fn in (("router", cmd_router), ("sub", cmd_sub), ("pub", cmd_pub), ("sink", cmd_sink),
                     ("stream", cmd_stream)):
        p = sub.add_parser(name)
        p.set_defaults(fn=fn)
        p.add_argument("--config", help="Zenoh json5 config file")
        p.add_argument("--cfg", action="append", default=[], metavar="KEY:JSON5", help="extra config entry")
        p.add_argument("--seconds", type=float, default=30.0, help="how long to run / wait at most")
        p.add_argument("--key", default="bjot/probe", help="key expression")
        p.add_argument("--count", type=int, default=1, help="pub: puts; sub: stop after this many (0 = no limit)")
        p.add_argument("--bytes", type=int, default=1_000_000, help="sink/stream: bytes to transfer")
        p.add_argument("--chunk", type=int, default=16_384, help="stream: bytes per put")
        p.add_argument("--delay", type=float, default=0.5, help="pub/stream: wait before sending (s)")
        p.add_argument("--linger", type=float, default=0.5, help="wait after the last send (s)")
    args = parser.parse_args(argv)
    zenoh.init_log_from_env_or("error")  # RUST_LOG=zenoh=debug shows, e.g., access-control denials
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    args.fn(args)


if __name__ == "__main__":
    main()
