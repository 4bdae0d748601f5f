"""The `bjot` command: one subcommand per role, plus `up`, `collect`, `view`, `report` and `experiment`.

A user error (bad config, missing map, unreachable router) prints one line naming the problem
and exits with code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import logging
import secrets
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from app.launcher import DEFAULT_SPAWNER, SPAWNERS, StopSignal, collect_mission, run_mission
from app.report import load_report, print_report
from app.roles import ROLES, RoleSpec
from app.topology import DEFAULT_TOPOLOGY, TOPOLOGIES, edge_dial
from app.view import DEFAULT_PORT as DEFAULT_VIEW_PORT
from app.zenoh_security import is_loopback, router_is_secured
from common.config import MissionConfig, config_from_json, load_config
from common.errors import BjotError, ConfigError, InfeasibleError
from common.names import ALLOCATORS, MAP_KINDS, PATHFINDERS
from common.role import role_title, set_process_title, tie_to_launcher
from common.signing import load_signing
from common.transport import ZenohBus
from common.zenoh_cli import (
    DEFAULT_PORT,
    ZenohOptions,
    add_zenoh_arguments,
    build_zenoh_config,
    open_session,
    options_from_args,
)
from experiments import EXPERIMENTS

log = logging.getLogger("bjot")

EXIT_CODES = ("exit codes: 0 done (a mission: completed), 1 a mission that ended incomplete (timeout, stall), "
              "2 refused input (one line says why), 130 Ctrl-C, 143 SIGTERM, 129 SIGHUP (a mission stopped by a "
              "signal still writes its whole run folder; stop_reason names the signal)")



def setup_logging(level: str = "INFO") -> None:
    """The one logging setup: timestamped lines on stderr."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", datefmt="%H:%M:%S")


# --------------------------------------------------------------------------- shared option groups


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """`--help` with every default: argparse's "(default: X)", except where the help already names it or
    there is none to name (a flag that is off, an unset option the config decides)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, [], argparse.SUPPRESS) or not action.option_strings:
            return text
        return super()._get_help_string(action)


def add_mission_arguments(p: argparse.ArgumentParser) -> None:
    d = MissionConfig()  # the defaults, named in each flag's help (the flag itself stays unset: the config decides)
    g = p.add_argument_group("mission (unset flags: the --config file's values, else these defaults)")
    g.add_argument("--config", metavar="FILE", help="mission config (TOML, or the config.json of a run folder)")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config field by its dotted path, e.g. links.wireless.loss.p=0.2")
    g.add_argument("--seed", type=int, help=f"mission seed (default {d.seed})")
    g.add_argument("--robots", type=int, help=f"number of robots (default {d.robots})")
    g.add_argument("--aps", type=int, help=f"number of APs (default {d.aps})")
    g.add_argument("--victims", type=int, help=f"number of victims (default {d.victims})")
    g.add_argument("--stations", type=int, help="number of charging stations (default: as many as robots)")
    g.add_argument("--map", metavar="PATH", help="map file (Moving AI .map, ROS .yaml/.pgm, .npy, .png; docs/maps.md) "
                                                "instead of the generator")
    g.add_argument("--map-size", type=int, help=f"side of the generated map (default {d.world.size})")
    g.add_argument("--map-kind", choices=MAP_KINDS, help=f"map generator (default {d.world.kind})")
    # no argparse choices: a wrong name is the config's one-line error, as with --set
    g.add_argument("--allocator", help=f"allocation algorithm: {', '.join(ALLOCATORS)} "
                                       f"(default {d.allocation.algorithm})")
    g.add_argument("--pathfinder", help=f"robot pathfinder: {', '.join(PATHFINDERS)} (default {d.robot.pathfinder})")


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port (0-65535; 0 = any free port)")
    return port


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("live view (docs/view.md)")
    g.add_argument("--view-port", type=_port, default=None,
                   help=f"port of the live page on 127.0.0.1 (default {DEFAULT_VIEW_PORT}, or any free port if "
                        "taken; 0 = any)")
    g.add_argument("--no-view", action="store_true", help="no live page")


def mission_config(args: argparse.Namespace) -> MissionConfig:
    """The one place CLI flags become a validated MissionConfig."""
    overrides = list(args.set or [])
    flag_paths = {"seed": "seed", "robots": "robots", "aps": "aps", "victims": "victims", "stations": "stations",
                  "map_size": "world.size", "mission": "mission"}
    for attr, path in flag_paths.items():
        value = getattr(args, attr, None)
        if value is not None:
            overrides.append(f"{path}={value}")
    for attr, path in (("map", "world.map"), ("map_kind", "world.kind"), ("allocator", "allocation.algorithm"),
                       ("pathfinder", "robot.pathfinder")):
        value = getattr(args, attr, None)
        if value is not None:
            overrides.append(f'{path}="{value}"')
    path = getattr(args, "config", None)
    if path and path.endswith(".json"):
        try:
            base = config_from_json(Path(path).read_text()).model_dump()
        except OSError as e:
            raise ConfigError(f"config file {path!r} cannot be read: {e}") from None
        return load_config(None, overrides, base=base)
    return load_config(path, overrides)


def edge_options(role: str, pid: int, aps: int, pattern: str) -> tuple[str, list[str], list[str]]:
    """(mode, listen, connect) of process (`role`, `pid`) in the edge topology (app.topology), AP `a`'s router
    at `pattern` with ``{}`` replaced by `a`, e.g. ``tcp/ap-{}:7447``: an AP hosts a router listening on that
    port on every address and dials the APs below it; any other role dials its APs in `edge_dial` order."""
    if pattern.count("{}") != 1 or ":" not in pattern.rsplit("{}", 1)[1]:
        raise ConfigError(f"--edge {pattern!r}: expected an endpoint with {{}} for the AP id and a port, "
                          "e.g. tcp/ap-{}:7447")
    connect = [pattern.replace("{}", str(a)) for a in edge_dial(role, pid, aps)]
    if role != "ap":
        return "client", [], connect
    proto = pattern.split("/", 1)[0]
    port = pattern.rsplit(":", 1)[1]
    return "router", [f"{proto}/0.0.0.0:{port}"], connect


def role_options(args: argparse.Namespace, cfg: MissionConfig, role: str = "", pid: int = 0) -> ZenohOptions:
    """Zenoh options: CLI flags first (`--edge` stands for the edge topology's mode, listen and connect), then
    the mission config's [zenoh] table."""
    if getattr(args, "edge", None):
        if args.connect or args.mode:
            raise ConfigError("--edge sets the mode and the endpoints to dial: drop --connect and --mode")
        args.mode, listen, args.connect = edge_options(role, pid, cfg.aps, args.edge)
        args.listen = args.listen or listen or None
    opts = options_from_args(args)
    # A router (an AP of the edge topology) dials only the routers named on its command line (none: it waits
    # to be dialled); the mission's default endpoint is for clients.
    if not args.connect and opts.mode != "router":
        opts.connect = list(cfg.zenoh.connect)
    if not args.listen:
        opts.listen = list(cfg.zenoh.listen)
    if not args.mode:
        opts.mode = cfg.zenoh.mode
    if not args.zenoh_config:
        opts.config_file = cfg.zenoh.config_file
    opts.shared_memory = opts.shared_memory or cfg.zenoh.shared_memory
    opts.bulk_tos = opts.bulk_tos or cfg.zenoh.bulk_tos
    return opts


# --------------------------------------------------------------------------- subcommands


def _listen_of(conf: zenoh.Config, mode: str) -> list[str]:
    """The endpoints a built Zenoh config listens on in `mode` (Zenoh allows a per-mode object there)."""
    value = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(ep) for ep in value] if isinstance(value, list) else []


def router_listen_checked(opts: ZenohOptions, insecure: bool) -> list[str]:
    """What a session in router or peer mode really listens on, checked: every way of setting it (`--listen`,
    `--cfg listen/...`, `--zenoh-config`/`--config`, the mission's [zenoh] table) ends in one built config, and
    that config's endpoints are what is checked, returned and printed. Nothing set: loopback only (Zenoh's own
    default is every address). Beyond loopback a router or peer must authenticate every client and enforce an
    ACL (docs/security.md), unless `insecure` says so explicitly. A client does not listen: nothing to check."""
    if opts.mode == "client":
        return list(opts.listen)
    conf = build_zenoh_config(opts)
    listen = _listen_of(conf, opts.mode)
    bare = zenoh.Config()
    bare.insert_json5("mode", json.dumps(opts.mode))
    if not opts.config_file and listen == _listen_of(bare, opts.mode):  # nobody chose: Zenoh's default
        listen = [f"tcp/127.0.0.1:{DEFAULT_PORT}" if opts.mode == "router" else "tcp/127.0.0.1:0"]
    listen = listen or [f"tcp/127.0.0.1:{DEFAULT_PORT}" if opts.mode == "router" else "tcp/127.0.0.1:0"]
    # From here on the list is the one word on listening: a --cfg of listen/... is folded into it, not re-applied.
    opts.listen = listen
    opts.extra = [e for e in opts.extra if not e.partition(":")[0].strip().strip("/").startswith("listen")]
    exposed = [ep for ep in listen if not is_loopback(ep)]
    if not exposed:
        return listen
    mtls = json.loads(conf.get_json("transport/link/tls/enable_mtls"))
    section = {"transport": {"auth": {"usrpwd": json.loads(conf.get_json("transport/auth/usrpwd"))},
                             "link": {"tls": {"enable_mtls": mtls}}},
               "access_control": json.loads(conf.get_json("access_control"))}
    secured, missing = router_is_secured(section)
    if secured:
        return listen
    if not insecure:
        raise ConfigError(f"refusing to listen on {', '.join(exposed)} without {missing}: any client that reaches "
                          f"it could read and forge every message. Give a --config with mTLS (or usrpwd) and access "
                          f"control (deploy/zenoh_configs.py secrets, docs/security.md), listen on 127.0.0.1, or pass "
                          f"--insecure to accept it")
    log.warning("INSECURE: %s listening on %s without %s (--insecure)", opts.mode, ", ".join(exposed), missing)
    return listen


def cmd_router(args: argparse.Namespace) -> int:
    opts = options_from_args(args, default_mode="router")
    opts.mode = "router"
    opts.config_file = args.config or args.zenoh_config
    opts.listen = router_listen_checked(opts, args.insecure)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    set_process_title(f"bjot router {' '.join(opts.listen)}")
    tie_to_launcher()
    session = open_session(opts)
    log.info("router listening on %s", ", ".join(opts.listen))
    print(f"bjot router ready on {', '.join(opts.listen)}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def _run_role(args: argparse.Namespace, spec: RoleSpec) -> int:
    cfg = mission_config(args)
    pid = args.id if spec.has_id else 0
    set_process_title(role_title(spec.name, pid if spec.has_id else None, cfg.mission))
    tie_to_launcher()  # started by `bjot up`: end with it, even if it is killed -9 (by hand: nothing changes)
    opts = role_options(args, cfg, spec.name, pid)
    spec.process.check_id(cfg, pid)  # a wrong id is a config error, before any session is opened
    if opts.mode in ("router", "peer"):  # an AP's router, any role as a peer: the same rule as `bjot router`
        opts.listen = router_listen_checked(opts, args.insecure)
    signing = load_signing(opts.config_file, cfg.mission)  # a secured mission's keys, before any session opens
    proc = spec.process(cfg, pid, ZenohBus(cfg, spec.name, pid, opts))
    if signing is not None:
        proc.use_signing(signing)
    return proc.run()


def unique_mission(cfg: MissionConfig) -> MissionConfig:
    """A mission id nobody chose (the default) gets a random suffix, so that two default deployments on one
    router never share keys. Only keys carry it: no seed or RNG reads the mission id, plans stay per-seed."""
    if "mission" in cfg.model_fields_set:
        return cfg
    return cfg.model_copy(update={"mission": f"{cfg.mission}-{secrets.token_hex(4)}"})


def cmd_up(args: argparse.Namespace) -> int:
    cfg = unique_mission(mission_config(args))
    if args.secure and args.netns:
        raise ConfigError("--secure and --netns together are not supported yet")
    set_process_title(f"bjot up [{cfg.mission}]")  # its roles: `bjot robot 3 [MISSION]`, ...
    report = run_mission(cfg, run_dir=Path(args.run_dir) if args.run_dir else None, live=not args.no_live,
                         netns=args.netns, port=args.port, topology=args.topology, secure=args.secure,
                         view=not args.no_view, view_port=args.view_port, spawner=args.spawn)
    return 0 if report["mission"]["completed"] else 1


def cmd_collect(args: argparse.Namespace) -> int:
    cfg = mission_config(args)
    set_process_title(f"bjot collect [{cfg.mission}]")
    # The collector's own session: with a secured router, the launcher user's config (its credentials, the CA).
    report = collect_mission(cfg, list(args.connect or cfg.zenoh.connect),
                             run_dir=Path(args.run_dir) if args.run_dir else None, live=not args.no_live,
                             zenoh_config=args.zenoh_config or cfg.zenoh.config_file,
                             view=not args.no_view, view_port=args.view_port)
    return 0 if report["mission"]["completed"] else 1


def cmd_view(args: argparse.Namespace) -> int:
    from app.view.server import replay  # the web server is loaded by the commands that serve a page only

    port = args.view_port
    if args.port is not None:  # the old spelling: --port is the router's in every other command
        log.warning("bjot view --port is deprecated: use --view-port")
        if port is None:
            port = args.port
    replay(Path(args.run_dir), port)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    report = load_report(Path(args.run_dir))
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print_report(report)
    return 0


def cmd_ps(args: argparse.Namespace) -> int:
    from app.ps import running_missions

    missions = running_missions()
    if args.json:
        json.dump(missions, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    if not missions:
        print("no bjot mission is running on this host (for this user)")
        return 0
    from rich.table import Table

    from app.report import report_console

    t = Table(title="bjot missions on this host")
    for col in ("pid", "command", "mission", "phase", "rescued", "since launch", "roles", "run folder"):
        t.add_column(col)
    for m in missions:
        roles = m.get("roles", [])
        alive = sum(1 for r in roles if r.get("alive"))
        t.add_row(str(m["pid"]), f"bjot {m.get('command', '?')}", m.get("mission", "?"), m.get("phase", ""),
                  f"{m.get('rescued', 0)}/{m.get('victims', '?')}", f"{m.get('since_launch_s', 0):.0f} s",
                  f"{alive}/{len(roles)} alive", m.get("run_dir", ""))
    console = report_console()
    console.print(t)
    if args.roles:
        for m in missions:
            console.print(f"{m['run_dir']}:")
            for r in m.get("roles", []):
                console.print(f"  {r['role']} {r['id']}: pid {r['pid']}{'' if r.get('alive') else ' (exited)'}")
    return 0


def cmd_stop(args: argparse.Namespace) -> int:
    from app.ps import stop_run

    run_dir = Path(args.run_dir).resolve()
    record = stop_run(run_dir, timeout_s=args.timeout)
    print(f"stopped mission {record.get('mission')} (launcher pid {record['pid']}); its report: "
          f"{run_dir / 'report.json'}")
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    from app.mapcheck import format_report, inspect_map, write_map_png

    if args.file:
        if args.map and args.map != args.file:
            raise ConfigError(f"bjot map {args.file}: --map {args.map} names another map; give one")
        args.map = args.file
    cfg = mission_config(args)
    report = inspect_map(cfg)
    print(format_report(report, cfg))
    if args.png:
        print(f"  png:          {write_map_png(report, args.png)}")
    if report.placement_error is not None:
        # what the mission would do: refuse before any process starts (launcher's build_world)
        raise InfeasibleError(report.placement_error)
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    module_name, func_name = EXPERIMENTS[args.name]
    # by name: an experiment's module (and torch) is loaded only when that experiment runs
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as e:
        raise BjotError(f"experiment {args.name} is not available: {e}") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kwargs = {"quick": args.quick}
    if args.seeds is not None:
        kwargs["seeds"] = args.seeds
    if args.map:
        kwargs["maps"] = args.map
    if args.corner_cutting:
        if "corner_cutting" not in inspect.signature(func).parameters:
            raise BjotError(f"experiment {args.name} makes no moves: --corner-cutting does not apply to it")
        kwargs["corner_cutting"] = True
    from experiments.output import WRITTEN

    before = _files_with_mtime(out)
    first = len(WRITTEN)  # what earlier runs in this process recorded is not this run's
    with _Heartbeat(f"experiment {args.name}", out, sys.stderr.isatty()):
        func(out, **kwargs)
    # every file the run wrote: those the writers recorded, and anything else new or changed in the folder
    changed = [p for p, m in _files_with_mtime(out).items() if before.get(p) != m]
    written = list(dict.fromkeys([*(p.resolve() for p in WRITTEN[first:]), *changed]))
    print(f"experiment {args.name}: wrote {len(written)} files")
    for path in written:
        print(f"  {path}")
    return 0


def _files_with_mtime(folder: Path) -> dict[Path, int]:
    return {p.resolve(): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


class _Heartbeat:
    """While a long command runs: on a terminal a rich status line (elapsed time, files written so far, the last
    one); otherwise a plain line every HEARTBEAT_S. The experiments have no step count to give, so no ETA."""

    HEARTBEAT_S = 15.0

    def __init__(self, what: str, out: Path, tty: bool) -> None:
        self.what, self.out, self.tty = what, out, tty
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)
        self.started = 0.0

    def __enter__(self) -> _Heartbeat:
        self.started = time.monotonic()
        print(f"{self.what}: running, output in {self.out}", file=sys.stderr, flush=True)
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)

    def _line(self) -> str:
        from experiments.output import WRITTEN

        last = f", last {WRITTEN[-1].name}" if WRITTEN else ""
        return f"{self.what}: {time.monotonic() - self.started:.0f} s, {len(WRITTEN)} files written{last}"

    def _run(self) -> None:
        if not self.tty:
            while not self.stop.wait(self.HEARTBEAT_S):
                print(self._line(), file=sys.stderr, flush=True)
            return
        from rich.console import Console

        with Console(stderr=True).status(self._line()) as status:
            while not self.stop.wait(0.5):
                status.update(self._line())


# --------------------------------------------------------------------------- parser


def build_parser(roles: tuple[RoleSpec, ...] = ROLES) -> argparse.ArgumentParser:
    """The `bjot` parser; `roles`: the registry rows that get a subcommand each (default: every role)."""
    parser = argparse.ArgumentParser(prog="bjot", description=__doc__.splitlines()[0], formatter_class=HelpFormatter,
                                     epilog=EXIT_CODES)
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="the least severe log lines shown (on stderr)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("router", help="run a Zenoh router (Zenoh router mode, from Python)")
    p.add_argument("--config", metavar="FILE", help="a Zenoh json5 config for the router")
    p.add_argument("--insecure", action="store_true",
                   help="listen beyond loopback without authentication and access control (anyone reaching the "
                        "port reads and forges every message)")
    add_zenoh_arguments(p, with_mission=False)
    p.set_defaults(func=cmd_router)

    for spec in roles:
        p = sub.add_parser(spec.name, help=spec.help)
        if spec.has_id:
            p.add_argument("--id", type=int, required=True, help=f"{spec.name} id (0-based)")
        add_mission_arguments(p)
        add_zenoh_arguments(p)
        p.add_argument("--edge", metavar="PATTERN",
                       help="the edge topology by its rule: AP I's router at PATTERN with {} = I (e.g. "
                            "tcp/ap-{}:7447); an AP hosts its router there, other roles dial their APs in order")
        p.add_argument("--insecure", action="store_true",
                       help="in router or peer mode (an AP of the edge topology), listen beyond loopback without "
                            "authentication and access control (anyone reaching the port reads and forges every "
                            "message)")
        p.set_defaults(func=lambda a, s=spec: _run_role(a, s))

    p = sub.add_parser("up", help="run a whole mission: every role (and its routers) as separate processes",
                       epilog=EXIT_CODES)
    add_mission_arguments(p)
    p.add_argument("--mission", metavar="ID", help="mission id")
    p.add_argument("--run-dir", metavar="DIR", help="run folder (default runs/<time>-<mission>)")
    p.add_argument("--topology", choices=TOPOLOGIES, default=DEFAULT_TOPOLOGY,
                   help="edge (default): a Zenoh router in every AP, robots on their AP's router, the APs' routers "
                        "peered; star: one central router, every role its client")
    p.add_argument("--port", type=_port, default=0,
                   help="the routers' port (edge: AP 0's, AP I listens on PORT+I; star: the router's; default 0: "
                        "free ones; --netns: 7447); the page's port is --view-port")
    p.add_argument("--no-live", action="store_true", help="no live status table (plain log lines)")
    p.add_argument("--netns", action="store_true",
                   help="put every role in its own network namespace, links shaped by tc tbf (root)")
    p.add_argument("--secure", action="store_true",
                   help="a per-run CA, a certificate per process, access control: the whole mission over TLS + "
                        "mTLS + ACL, enforced by the star's router or by every AP's router (needs openssl)")
    p.add_argument("--spawn", choices=SPAWNERS, default=DEFAULT_SPAWNER,
                   help="fork (default): every role forked from one fork server that has imported torch and the "
                        "roles once (a CCQ robot then shares ~200 MB of pages with the others); exec: each role "
                        "a fresh interpreter")
    add_view_arguments(p)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("collect", help="follow a mission whose roles run elsewhere, stop it when complete, "
                                       "gather every role's counters into a run folder", epilog=EXIT_CODES)
    add_mission_arguments(p)
    p.add_argument("--mission", metavar="ID", help="mission id")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="a router, or an AP's router in the edge topology (repeatable: the first that answers; "
                        "default from the config)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="the collector's Zenoh config: for a secured router the launcher user's (m1.launcher.json5)")
    p.add_argument("--run-dir", metavar="DIR", help="run folder (default runs/<time>-<mission>)")
    p.add_argument("--no-live", action="store_true", help="no live status table")
    add_view_arguments(p)
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("view", help="replay a finished run in the browser (its timeline, to scrub)")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--view-port", type=_port, default=None,
                   help=f"port of the page on 127.0.0.1 (default {DEFAULT_VIEW_PORT}, or any free port if taken; "
                        "0 = any), as in bjot up")
    p.add_argument("--port", type=_port, default=None, help=argparse.SUPPRESS)  # deprecated: --view-port
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("report", help="print the tables of a finished run (full width also when piped)")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--json", action="store_true", help="print report.json itself (for jq and scripts)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("map", help="what a mission would see of a map: size, free areas, where stations, victims "
                                   "and robots go (or why they cannot), and a PNG (docs/maps.md)",
                       description="Read a map file as a mission does (Moving AI .map, ROS .yaml/.pgm, .npy, .png; "
                                   "world.crop and world.downsample applied) and print its size, free cells, "
                                   "connected free areas under the move rule and the PoI placement of the config.")
    p.add_argument("file", nargs="?", metavar="FILE", help="the map file (default: the config's world.map, or the "
                                                           "generated map)")
    add_mission_arguments(p)
    p.add_argument("--png", metavar="OUT", help="write the map, its areas and the PoIs to this PNG")
    p.set_defaults(func=cmd_map)

    p = sub.add_parser("ps", help="list the missions running on this host: run folder, mission, phase, roles")
    p.add_argument("--json", action="store_true", help="every launcher's record as JSON")
    p.add_argument("--roles", action="store_true", help="every role of each mission with its pid")
    p.set_defaults(func=cmd_ps)

    p = sub.add_parser("stop", help="stop the mission running from RUN_DIR cleanly (SIGTERM to its launcher: "
                                    "every role stops, the report is written), and wait for it")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="seconds to wait for it to end")
    p.set_defaults(func=cmd_stop)

    p = sub.add_parser("experiment", help="reproduce a figure or table of the paper (CSV + PNG)")
    p.add_argument("name", choices=sorted(EXPERIMENTS))
    p.add_argument("--quick", action="store_true", help="a small, fast version")
    p.add_argument("--seeds", type=int, help="number of seeds")
    p.add_argument("--map", action="append", metavar="PATH",
                   help="a user map (.map, .yaml, .pgm, .npy, .png; fig5b: a .scen or a .map with its .scen beside "
                        "it gives the benchmark's tasks), repeatable")
    p.add_argument("--out", default="out", metavar="DIR", help="output folder")
    p.add_argument("--corner-cutting", action="store_true",
                   help="the paper's move rule: a diagonal may pass between two obstacles (default: it may not)")
    p.set_defaults(func=cmd_experiment)
    for sp in sub.choices.values():  # every subcommand's --help shows its defaults
        sp.formatter_class = HelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        return int(args.func(args) or 0)
    except BjotError as e:
        print(f"bjot {args.command}: error: {e}", file=sys.stderr)
        return 2
    except StopSignal as e:  # SIGTERM, SIGHUP: the mission was stopped and its report written, as with Ctrl-C
        print(f"bjot {args.command}: stopped by {e.name}", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
