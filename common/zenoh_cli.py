"""One set of Zenoh command-line flags for every role, and the Zenoh config built from them."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.errors import TransportError

DEFAULT_PORT = 7447
BLOCK_WAIT_BEFORE_CLOSE_US = 120_000_000


@dataclass
class ZenohOptions:
    """Where and how a process joins the Zenoh network."""

    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: [f"tcp/127.0.0.1:{DEFAULT_PORT}"])
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    shared_memory: bool = False
    extra: list[str] = field(default_factory=list)  # --cfg KEY:JSON5 pairs


def add_zenoh_arguments(parser: argparse.ArgumentParser, with_mission: bool = True) -> None:
    """Add --connect/--listen/--mode/--zenoh-config/--cfg (and --mission) to a role's parser."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"router endpoint to connect to (repeatable; default tcp/127.0.0.1:{DEFAULT_PORT})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=["client", "peer", "router"], help="Zenoh session mode (default client)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh json5 config file (TLS, auth, ...)")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:JSON5",
                   help="extra Zenoh config entry, e.g. 'transport/link/tx/lease:5000'")
    g.add_argument("--shm", action="store_true", help="allow Zenoh shared memory (off by default)")
    if with_mission:
        parser.add_argument("--mission", metavar="ID", help="mission id: the key namespace bjot/<ID>/")


def options_from_args(args: argparse.Namespace, default_mode: str = "client") -> ZenohOptions:
    opts = ZenohOptions(mode=args.mode or default_mode)
    if args.connect:
        opts.connect = list(args.connect)
    elif opts.mode == "router":
        opts.connect = []
    if args.listen:
        opts.listen = list(args.listen)
    opts.config_file = args.zenoh_config
    opts.shared_memory = bool(getattr(args, "shm", False))
    opts.extra = list(args.cfg or [])
    return opts


def build_zenoh_config(opts: ZenohOptions) -> zenoh.Config:
    """A Zenoh config with multicast scouting off and explicit endpoints (containers have no multicast)."""
    if opts.config_file:
        if not Path(opts.config_file).exists():
            raise TransportError(f"zenoh config file {opts.config_file!r} does not exist")
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except Exception as e:  # zenoh raises ZError with the parser message
            raise TransportError(f"zenoh config file {opts.config_file!r} is invalid: {e}") from None
        _drop_private_keys(conf)
    else:
        conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(opts.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(opts.connect))
        if opts.listen:
            conf.insert_json5("listen/endpoints", json.dumps(opts.listen))
        if not opts.shared_memory:
            conf.insert_json5("transport/shared_memory/enabled", "false")
        # BLOCK puts (model chunks) may wait for a slow radio (tc tbf at 250 kbit/s: 140 KB = 4.5 s). Zenoh
        # closes a transport whose put blocked longer than this (default 5 s), losing what was queued.
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                          str(BLOCK_WAIT_BEFORE_CLOSE_US))
        for item in opts.extra:
            key, _, value = item.partition(":")
            conf.insert_json5(key, value)
    except Exception as e:
        raise TransportError(f"invalid zenoh option: {e}") from None
    return conf


def _drop_private_keys(conf: zenoh.Config) -> None:
    """The session never holds a role's signing key (common/signing.py): bjot reads it from the file itself, and
    Zenoh is given the config's `metadata` without it."""
    from common.signing import strip_private

    try:
        stripped = strip_private(conf.get_json("metadata"))
        if stripped is not None:
            conf.insert_json5("metadata", stripped)
    except Exception as e:
        raise TransportError(f"zenoh config metadata: {e}") from None


def open_session(opts: ZenohOptions) -> zenoh.Session:
    """Open a Zenoh session; an unreachable router becomes a one-line TransportError."""
    conf = build_zenoh_config(opts)
    try:
        return zenoh.open(conf)
    except Exception as e:
        where = ", ".join(opts.connect) or ", ".join(opts.listen) or "(no endpoint)"
        raise TransportError(f"cannot open a Zenoh session ({opts.mode}) with {where}: {str(e).split(' at ')[0]}") \
            from None
