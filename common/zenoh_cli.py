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
    bulk_tos: int = 0
    """> 0: model transfers get a TCP link of their own to each router dialled (Zenoh priorities data_low and
    background; everything else on the first link), its packets marked with this IP TOS byte, so that a
    radio's queue can hold them behind small messages (`bulk_link_endpoints`); a router accepts two links
    per session. 0: one link."""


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


#: Zenoh priorities (0 control .. 7 background) of the first link and of the bulk link: model chunks, their
#: manifests and repair queries go at DATA_LOW (6, `common.transport.MODEL_PRIORITY`).
MAIN_PRIORITIES, BULK_PRIORITIES = "0-5", "6-7"
_MULTILINK_PROTOS = ("tcp", "tls")


def bulk_link_endpoints(endpoints: list[str], tos: int) -> list[str | dict[str, object]]:
    """Zenoh's connect list for `endpoints` (first preferred) with a bulk link to each router: every TCP or TLS
    endpoint becomes a group of two links to it that Zenoh opens together (``allOf``), one for priorities
    0-5 and one for 6-7 whose socket sets IP_TOS `tos` (Zenoh's endpoint config ``dscp`` takes the TOS byte).
    Other endpoints (a Unix socket) stay single. Zenoh's transport sends each message on the link of its
    priority, or on any link it has when none matches (after a reconnection a client holds only one)."""
    if not 0 < tos < 256:
        raise TransportError(f"bulk link TOS must be 1..255, got {tos}")
    out: list[str | dict[str, object]] = []
    for ep in endpoints:
        if ep.split("/", 1)[0] not in _MULTILINK_PROTOS:
            out.append(ep)
            continue
        locator, _, config = ep.partition("#")
        address, _, metadata = locator.partition("?")
        if "prio=" in metadata or "dscp=" in config:
            raise TransportError(f"endpoint {ep!r} already sets its priorities or DSCP: no bulk link added")

        def with_(extra: str, base: str) -> str:
            return f"{base};{extra}" if base else extra

        main = f"{address}?{with_('prio=' + MAIN_PRIORITIES, metadata)}" + (f"#{config}" if config else "")
        bulk = f"{address}?{with_('prio=' + BULK_PRIORITIES, metadata)}#{with_(f'dscp={tos:#04x}', config)}"
        out.append({"strategy": "allOf", "locators": [main, bulk]})
    return out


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
            connect: list[str | dict[str, object]] = list(opts.connect)
            if opts.bulk_tos and opts.mode == "client":
                connect = bulk_link_endpoints(opts.connect, opts.bulk_tos)
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if opts.bulk_tos:
            conf.insert_json5("transport/unicast/max_links", "2")  # a client's two links to this router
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
