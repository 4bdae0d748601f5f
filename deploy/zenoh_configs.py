#!/usr/bin/env python3
"""Zenoh json5 configs for a bjot deployment: plain, TLS, usrpwd authentication, access control.

    python deploy/zenoh_configs.py                 rewrite the committed configs in deploy/zenoh/
    python deploy/zenoh_configs.py secrets OUT     per-user credentials + configs for one deployment:
        [--mission m1 --robots 6 --aps 2]          OUT/users.txt (the router's dictionary), OUT/router-*.json5,
        [--connect tls/router:7447]                OUT/<mission>.<role>-<id>.json5 per user (mode 0600)
        [--tls-dir /etc/bjot/tls] [--dir-in-container /etc/bjot/secrets]

The committed files hold no secret: the router configs name a dictionary file, and the client
configs with credentials are made per deployment by `secrets`. The tests build their configs with
these same functions, so what is tested is what is deployed.

Users (one per process): ``<mission>.scanner``, ``<mission>.ap-<i>``, ``<mission>.robot-<i>``,
``<mission>.launcher`` (`bjot up`, an operator console). Access control (DESIGN §3 keys), default deny:
- every user of mission M may subscribe to / query / receive anything under ``bjot/M/**`` and nothing else;
- a user publishes (put, delete, reply, queryable, liveliness token) only its own keys:
  robot i: ``bjot/M/robot/i/{status,event,knowledge,model/**}``; AP i: ``bjot/M/robot/*/tasks``,
  ``bjot/M/ap/i/**``, ``bjot/M/control``; scanner: ``bjot/M/poi``; launcher: ``bjot/M/control``;
  each also its ``bjot/M/alive/<role>/<id>`` token and ``bjot/M/metrics/<role>/<id>``.
So a robot cannot pose as another robot, only APs send tasks, only the scanner publishes PoIs,
and two missions on one router never see each other's messages.
"""

from __future__ import annotations

import argparse
import json
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
CONFIG_DIR = HERE / "zenoh"
PORT = 7447
CONTAINER_TLS_DIR = "/etc/bjot/tls"
CONTAINER_SECRETS_DIR = "/etc/bjot/secrets"

# ACL message kinds (Zenoh 1.x access_control).
PUBLISH = ["put", "delete", "reply", "declare_queryable", "liveliness_token"]
OBSERVE = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
RECEIVE = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
           "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


@dataclass(frozen=True)
class User:
    """One process identity: its Zenoh username and the keys it may publish."""

    mission: str
    role: str
    id: int | None = None

    @property
    def name(self) -> str:
        return f"{self.mission}.{self.role}" + ("" if self.id is None else f"-{self.id}")

    def publish_keys(self) -> list[str]:
        root = f"bjot/{self.mission}"
        rid = 0 if self.id is None else self.id
        own = [f"{root}/alive/{self.role}/{rid}", f"{root}/metrics/{self.role}/{rid}"]
        if self.role == "robot":
            return [*(f"{root}/robot/{rid}/{leaf}" for leaf in ("status", "event", "knowledge", "model/**")), *own]
        if self.role == "ap":
            return [f"{root}/robot/*/tasks", f"{root}/ap/{rid}/**", f"{root}/control", *own]
        if self.role == "scanner":
            return [f"{root}/poi", *own]
        if self.role == "launcher":
            return [f"{root}/control", f"{root}/alive/launcher/**", f"{root}/metrics/launcher/**"]
        raise ValueError(f"unknown role {self.role!r}")


def mission_users(mission: str, robots: int, aps: int) -> list[User]:
    """Every user of one mission: scanner, APs, robots, launcher."""
    return [User(mission, "scanner"), *(User(mission, "ap", i) for i in range(aps)),
            *(User(mission, "robot", i) for i in range(robots)), User(mission, "launcher")]


def acl_config(missions: Mapping[str, tuple[int, int]]) -> dict[str, Any]:
    """The router's `access_control` section for missions {id: (robots, aps)}; default deny."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for mission, (robots, aps) in missions.items():
        users = mission_users(mission, robots, aps)
        root = f"bjot/{mission}/**"
        rules += [
            {"id": f"{mission}/receive", "messages": RECEIVE, "flows": ["egress"], "permission": "allow",
             "key_exprs": [root]},
            {"id": f"{mission}/observe", "messages": OBSERVE, "flows": ["ingress"], "permission": "allow",
             "key_exprs": [root]},
        ]
        subjects.append({"id": f"{mission}/all", "usernames": [u.name for u in users]})
        policies.append({"id": f"{mission}/members", "rules": [f"{mission}/receive", f"{mission}/observe"],
                         "subjects": [f"{mission}/all"]})
        for u in users:
            rules.append({"id": f"{u.name}/publish", "messages": PUBLISH, "flows": ["ingress"],
                          "permission": "allow", "key_exprs": u.publish_keys()})
            subjects.append({"id": u.name, "usernames": [u.name]})
            policies.append({"id": f"{u.name}/own", "rules": [f"{u.name}/publish"], "subjects": [u.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _base(mode: str) -> dict[str, Any]:
    # Containers and CI have no multicast: explicit endpoints only (DESIGN §11). Shared memory off,
    # so every byte crosses the network and the byte counts mean what they say.
    return {"mode": mode, "scouting": {"multicast": {"enabled": False}},
            "transport": {"shared_memory": {"enabled": False}}}


def router_config(
    listen: Sequence[str] = (f"tcp/0.0.0.0:{PORT}",),
    *,
    tls_dir: str | None = None,
    mtls: bool = False,
    users_file: str | None = None,
    router_password: str | None = None,
    acl: Mapping[str, Any] | None = None,
    connect: Sequence[str] = (),
) -> dict[str, Any]:
    """A router: listens on `listen`; TLS with `tls_dir`/router.{pem,key}; usrpwd with `users_file`;
    `acl` from `acl_config`; `connect` meshes it with other routers."""
    cfg = _base("router")
    cfg["listen"] = {"endpoints": list(listen)}
    if connect:
        cfg["connect"] = {"endpoints": list(connect)}
    if tls_dir is not None:
        cfg["transport"]["link"] = {"tls": {
            "root_ca_certificate": f"{tls_dir}/ca.pem",
            "listen_certificate": f"{tls_dir}/router.pem",
            "listen_private_key": f"{tls_dir}/router.key",
            "connect_certificate": f"{tls_dir}/router.pem",
            "connect_private_key": f"{tls_dir}/router.key",
            "enable_mtls": mtls,
        }}
    if users_file is not None:
        usrpwd: dict[str, Any] = {"dictionary_file": users_file}
        if router_password is not None:  # the router's own identity when it connects to another router
            usrpwd.update(user="router", password=router_password)
        cfg["transport"]["auth"] = {"usrpwd": usrpwd}
    if acl is not None:
        cfg["access_control"] = dict(acl)
    return cfg


def client_config(
    connect: Sequence[str] = (f"tcp/router:{PORT}",),
    *,
    ca: str | None = None,
    cert: str | None = None,
    key: str | None = None,
    user: str | None = None,
    password: str | None = None,
    timeout_ms: int | None = None,
) -> dict[str, Any]:
    """A role's client session: `ca` to trust the router's TLS certificate, `cert`/`key` for mTLS,
    `user`/`password` for usrpwd. `bjot <role> --connect` still overrides the endpoints."""
    cfg = _base("client")
    cfg["connect"] = {"endpoints": list(connect)}
    if timeout_ms is not None:
        cfg["connect"]["timeout_ms"] = timeout_ms
    tls: dict[str, Any] = {}
    if ca is not None:
        tls["root_ca_certificate"] = ca
    if cert is not None and key is not None:
        tls.update(connect_certificate=cert, connect_private_key=key, enable_mtls=True)
    if tls:
        cfg["transport"]["link"] = {"tls": tls}
    if user is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"user": user, "password": password or ""}}
    return cfg


def write_json5(path: Path, cfg: Mapping[str, Any], comment: str, mode: int = 0o644) -> Path:
    """Write `cfg` as json5 (JSON is json5) under a comment header."""
    header = "".join(f"// {line}\n" for line in comment.strip().splitlines())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + json.dumps(cfg, indent=2) + "\n")
    path.chmod(mode)
    return path


def committed_configs(mission: str = "m1", robots: int = 6, aps: int = 2) -> dict[str, tuple[dict[str, Any], str]]:
    """File name -> (config, comment) for deploy/zenoh/: container paths, no secret in any of them."""
    tls = CONTAINER_TLS_DIR
    users = f"{CONTAINER_SECRETS_DIR}/users.txt"
    acl = acl_config({mission: (robots, aps)})
    gen = "Generated by deploy/zenoh_configs.py: edit that script, not this file."
    return {
        "router.json5": (router_config(), f"bjot router, plain TCP on :{PORT}.\n{gen}"),
        "router-tls.json5": (router_config([f"tls/0.0.0.0:{PORT}"], tls_dir=tls),
                             f"bjot router, TLS on :{PORT}; certificates from deploy/tls/make_certs.sh in {tls}.\n"
                             f"{gen}"),
        "router-auth.json5": (router_config(users_file=users),
                              f"bjot router, plain TCP + usrpwd authentication ({users}: user:password lines,\n"
                              f"made by `deploy/zenoh_configs.py secrets`).\n{gen}"),
        "router-acl.json5": (router_config(users_file=users, acl=acl),
                             f"bjot router, TCP + usrpwd + access control for mission {mission!r} "
                             f"({robots} robots, {aps} APs).\n{gen}"),
        "router-secure.json5": (router_config([f"tls/0.0.0.0:{PORT}"], tls_dir=tls, users_file=users, acl=acl),
                                f"bjot router, TLS + usrpwd + access control for mission {mission!r} "
                                f"({robots} robots, {aps} APs).\n{gen}"),
        "client.json5": (client_config(), f"Any bjot role (scanner, ap, robot), plain TCP to host `router`.\n{gen}"),
        "client-tls.json5": (client_config([f"tls/router:{PORT}"], ca=f"{tls}/ca.pem"),
                             f"Any bjot role over TLS, trusting only the bjot CA ({tls}/ca.pem).\n{gen}"),
    }


def write_committed(out: Path = CONFIG_DIR) -> list[Path]:
    return [write_json5(out / name, cfg, comment) for name, (cfg, comment) in committed_configs().items()]


def write_secrets(
    out: Path,
    mission: str = "m1",
    robots: int = 6,
    aps: int = 2,
    *,
    connect: Sequence[str] = (f"tls/router:{PORT}",),
    tls_dir: str | None = CONTAINER_TLS_DIR,
    dir_in_container: str = CONTAINER_SECRETS_DIR,
    listen: Sequence[str] | None = None,
    passwords: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """Random passwords for every user of the mission; users.txt, router configs and one client config
    per user in `out` (files 0600). Returns {username: password}."""
    users = mission_users(mission, robots, aps)
    pw = {u.name: (passwords or {}).get(u.name) or secrets.token_urlsafe(18) for u in users}
    out.mkdir(parents=True, exist_ok=True)
    (out / "users.txt").write_text("".join(f"{name}:{p}\n" for name, p in pw.items()))
    (out / "users.txt").chmod(0o600)
    (out / ".gitignore").write_text("*\n")
    use_tls = any(ep.startswith("tls/") for ep in connect)
    listen = list(listen or [f"{'tls' if use_tls else 'tcp'}/0.0.0.0:{PORT}"])
    acl = acl_config({mission: (robots, aps)})
    users_file = f"{dir_in_container}/users.txt"
    write_json5(out / "router.json5", router_config(listen, tls_dir=tls_dir if use_tls else None,
                                                    users_file=users_file, acl=acl),
                f"bjot router for mission {mission!r}: usrpwd + access control{' + TLS' if use_tls else ''}.",
                0o600)
    for u in users:
        cfg = client_config(connect, ca=f"{tls_dir}/ca.pem" if use_tls and tls_dir else None,
                            user=u.name, password=pw[u.name])
        write_json5(out / f"{u.name}.json5", cfg, f"bjot {u.role} credentials: user {u.name}.", 0o600)
    return pw


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zenoh_configs.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("committed", help="rewrite deploy/zenoh/ (the default)")
    p.add_argument("--out", type=Path, default=CONFIG_DIR)
    p = sub.add_parser("secrets", help="credentials and per-user configs for one deployment")
    p.add_argument("out", type=Path)
    p.add_argument("--mission", default="m1")
    p.add_argument("--robots", type=int, default=6)
    p.add_argument("--aps", type=int, default=2)
    p.add_argument("--connect", action="append", help=f"router endpoint the roles dial (default tls/router:{PORT})")
    p.add_argument("--tls-dir", default=CONTAINER_TLS_DIR, help="where ca.pem/router.pem/.key are, as seen by the"
                   " processes")
    p.add_argument("--dir-in-container", default=CONTAINER_SECRETS_DIR,
                   help="where OUT is mounted, as the router sees it (its users.txt path)")
    args = parser.parse_args(argv)
    if args.command == "secrets":
        pw = write_secrets(args.out, args.mission, args.robots, args.aps,
                           connect=args.connect or [f"tls/router:{PORT}"], tls_dir=args.tls_dir,
                           dir_in_container=args.dir_in_container)
        print(f"{len(pw)} users, configs in {args.out} (keep it secret; mount it at {args.dir_in_container})")
    else:
        for path in write_committed(getattr(args, "out", CONFIG_DIR)):
            print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
