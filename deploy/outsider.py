#!/usr/bin/env python3
"""An outsider on a deployment's network: try to open a Zenoh session with a secured router the ways someone
without credentials could, and say whether any got one.

    outsider.py --host router [--host ap-1] [--port 7447] [--ca /ca.pem] [--seconds 3]
    outsider.py --host router --config /etc/bjot/secrets/m1.scanner.json5 --expect-session   (the control)

Attempts per host: plain TCP; TLS trusting the deployment's CA (a public certificate: an outsider may have it)
with no user; TLS with a made-up user and password. An attempt that opens a session then subscribes to
`bjot/**` for --seconds and counts what it hears. Prints one JSON line per attempt and a summary; exit 0
when every attempt was refused (or, with --expect-session, when the one with --config got a session), 1 if
not, 2 on bad arguments. Runs inside the bjot image (only eclipse-zenoh needed), on the compose network.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

import zenoh


def attempt(name: str, entries: dict[str, Any], seconds: float, config_file: str | None = None) -> dict[str, Any]:
    """Open a client session with `entries` (key -> JSON value); report whether it opened and what it heard."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in entries.items():
        conf.insert_json5(key, json.dumps(value))
    t0 = time.monotonic()
    try:
        session = zenoh.open(conf)
    except Exception as e:  # Zenoh raises ZError; its message says why (no route, auth failed, TLS)
        return {"attempt": name, "session": False, "error": str(e).split(" at ")[0][:200],
                "took_s": round(time.monotonic() - t0, 2)}
    heard = 0
    lock = threading.Lock()

    def on_sample(_sample: zenoh.Sample) -> None:
        nonlocal heard
        with lock:
            heard += 1

    try:
        sub = session.declare_subscriber("bjot/**", on_sample)
        time.sleep(seconds)
        sub.undeclare()
    finally:
        session.close()
    return {"attempt": name, "session": True, "samples_heard": heard, "took_s": round(time.monotonic() - t0, 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", action="append", required=True, help="a router's host name (repeatable)")
    p.add_argument("--port", type=int, default=7447)
    p.add_argument("--ca", default=None, help="the deployment's CA certificate (public), for the TLS attempts")
    p.add_argument("--seconds", type=float, default=3.0, help="how long an opened session listens")
    p.add_argument("--config", help="a member's Zenoh config: the control attempt, which must get a session")
    p.add_argument("--expect-session", action="store_true", help="only the control attempt, --config required")
    args = p.parse_args(argv)
    if not 0 < args.port < 65536 or args.seconds < 0:
        p.error("--port must be 1-65535 and --seconds >= 0")
    if args.expect_session and not args.config:
        p.error("--expect-session needs --config")
    tls = {"transport/link/tls/root_ca_certificate": args.ca} if args.ca else {}
    results = []
    for host in args.host:
        tcp, tls_ep = [f"tcp/{host}:{args.port}"], [f"tls/{host}:{args.port}"]
        if args.expect_session:
            results.append(attempt(f"member {host}", {"connect/endpoints": tls_ep if args.ca else tcp},
                                   args.seconds, args.config))
            continue
        results.append(attempt(f"plain tcp {host}", {"connect/endpoints": tcp}, args.seconds))
        if args.ca:
            results.append(attempt(f"tls, no user {host}", {"connect/endpoints": tls_ep, **tls}, args.seconds))
            results.append(attempt(f"tls, made-up user {host}", {
                "connect/endpoints": tls_ep, **tls, "transport/auth/usrpwd/user": "m1.robot-0",
                "transport/auth/usrpwd/password": "not-the-password"}, args.seconds))
            # mTLS (the secured deployments): a session needs a certificate of the deployment's CA; none here
            results.append(attempt(f"tls with mtls, no certificate {host}", {
                "connect/endpoints": tls_ep, **tls, "transport/link/tls/enable_mtls": True}, args.seconds))
    for r in results:
        print(json.dumps(r), flush=True)
    opened = [r["attempt"] for r in results if r["session"]]
    ok = len(opened) == len(results) if args.expect_session else not opened
    print(json.dumps({"summary": "ok" if ok else "FAILED", "attempts": len(results), "sessions": opened}), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
