"""Zenoh security for bjot: per-process users, least-privilege access control, TLS certificates from a per-run CA,
and the router's refusal to listen beyond loopback unsecured. Users, the ACL and the files it writes:
docs/security.md, "The code: app/zenoh_security.py".
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.topology import Topology, ap_client_dial, check_topology, edge_dial
from common.errors import BjotError
from common.keys import Keys
from common.signing import METADATA_KEY, generate_keys, signing_metadata

__all__ = ["AUTH_MODES", "PORT", "ROUTER_CN", "SecureRun", "User", "acl_config", "client_cert_names", "client_config",
           "is_loopback", "make_certs", "mission_keys",
           "mission_users", "prepare_secure_run", "router_config", "router_dictionary", "router_is_secured",
           "router_users_file", "write_json5", "write_secrets"]

PORT = 7447
CONTAINER_TLS_DIR = "/etc/bjot/tls"
CONTAINER_SECRETS_DIR = "/etc/bjot/secrets"
MAKE_CERTS = Path(__file__).resolve().parents[1] / "deploy" / "tls" / "make_certs.sh"

# ACL message kinds (Zenoh 1.x access_control).
PUBLISH = ["put", "delete", "reply", "declare_queryable", "liveliness_token"]
OBSERVE = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
#: what the router hands a user on the keys it may read: data, replies, queries to its queryables, tokens
DELIVER = ["put", "delete", "query", "reply", "liveliness_token"]
#: declarations the router passes on (metadata: that a subscriber or queryable exists), mission-wide
DECLARATIONS = ["declare_subscriber", "declare_queryable", "liveliness_query", "declare_liveliness_subscriber"]
#: what one site router forwards to another (edge topology): every kind bjot's roles use; no role ever deletes a
#: key, so `delete` does not cross the mesh
FORWARD = sorted((set(PUBLISH) | set(OBSERVE) | set(DELIVER)) - {"delete"})
#: the common name of the router certificate deploy/tls/make_certs.sh signs; a site router that dialled another
#: knows it by this name (its TLS server certificate), not by a username
ROUTER_CN = "bjot-router"


class SecurityError(BjotError):
    """A secured deployment cannot be set up (no openssl, a certificate that will not sign) or is refused."""


@dataclass(frozen=True)
class User:
    """One process identity: its Zenoh username, the keys it may publish and the keys it may read."""

    mission: str
    role: str
    id: int | None = None

    @property
    def name(self) -> str:
        return f"{self.mission}.{self.role}" + ("" if self.id is None else f"-{self.id}")

    @property
    def is_router(self) -> bool:
        """A site router of the edge topology (``router-<a>``, a process of its own): it forwards for everyone, so
        its rule is one, the mesh's; it is no client and runs no role."""
        return self.role == "router"

    def _own(self) -> tuple[Keys, int]:
        return Keys(self.mission), 0 if self.id is None else self.id

    def publish_keys(self) -> list[str]:
        k, i = self._own()
        own = [k.alive(self.role, i), k.metrics(self.role, i)]
        if self.role == "robot":
            return [k.status(i), k.event(i), k.knowledge(i), k.models(i), *own]
        if self.role == "ap":
            return [k.tasks("*"), k.ap(i, "**"), *own]  # ap/i/**: its plan and its own control key
        if self.role == "scanner":
            return [k.poi(), *own]
        if self.role == "launcher":
            return [k.stop(), k.collected(), k.alive("launcher"), k.metrics("launcher")]
        raise ValueError(f"unknown role {self.role!r}")

    def read_keys(self) -> list[str]:
        """What this role subscribes to, queries, or is queried on (its queryables: in `publish_keys`)."""
        k, i = self._own()
        if self.role == "robot":
            return [k.tasks(i), k.knowledge("*"), k.plan("*"), k.poi(), k.stop(), k.alive("ap", "*"),
                    k.collected("robot", i), k.models(i)]
        if self.role == "ap":
            return [k.poi(), k.status("*"), k.event("*"), k.knowledge("*"), k.models("*"), k.plan("*"), k.stop(),
                    k.alive(), k.collected("ap", i), k.ap(i, "**")]
        if self.role == "scanner":
            return [k.poi(), k.stop(), k.collected("scanner", i)]
        if self.role == "launcher":
            # the live view (app/view) also follows the plans, tasks, the fleet map and the model uploads
            # every AP's control key, and the APs' tokens: the launcher takes the end of the mission from the lead
            return [k.all_metrics(), k.control("*"), k.alive("ap", "*"), k.status("*"), k.event("*"), k.collected(),
                    k.stop(), k.plan("*"), k.tasks("*"), k.knowledge("*"), k.models("*")]
        raise ValueError(f"unknown role {self.role!r}")


def mission_users(mission: str, robots: int, aps: int, topology: Topology = "star") -> list[User]:
    """Every user of one mission: scanner, APs (each a client, in both topologies), in the edge each site's router
    (`router-<a>`, the site router process's identity, no AP's), robots, launcher."""
    routers = [User(mission, "router", a) for a in range(aps)] if check_topology(topology) == "edge" else []
    return [User(mission, "scanner"), *(User(mission, "ap", i) for i in range(aps)), *routers,
            *(User(mission, "robot", i) for i in range(robots)), User(mission, "launcher")]


def mission_keys(users: Sequence[User]) -> list[str]:
    """Every key expression some client of the mission may publish or read: all the mesh ever has to carry."""
    return sorted({k for u in users if not u.is_router for k in (*u.publish_keys(), *u.read_keys())})


#: How a secured deployment authenticates each process: `mtls`, a certificate per process whose common name is its
#: user name (no passwords anywhere: every TLS deployment, `bjot up --secure`), or `usrpwd`, a password per process
#: (a router without TLS).
Auth = str
AUTH_MODES = ("mtls", "usrpwd")


def _subject(names: Sequence[str], auth: Auth) -> dict[str, Any]:
    return {"cert_common_names" if auth == "mtls" else "usernames": list(names)}


def acl_config(missions: Mapping[str, tuple[int, int]], topology: Topology = "star",
               auth: Auth = "usrpwd") -> dict[str, Any]:
    """The `access_control` section of the router (star), or of every site's router (edge), for missions
    {id: (robots, aps)}; default deny. Subjects by user name (`usrpwd`) or by the certificate's common name, which
    is the same name (`mtls`)."""
    if auth not in AUTH_MODES:
        raise SecurityError(f"auth {auth!r}: one of {AUTH_MODES}")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for mission, (robots, aps) in missions.items():
        users = mission_users(mission, robots, aps, topology)
        everything = Keys(mission).everything()
        clients = [u for u in users if not u.is_router]
        rules.append({"id": f"{mission}/declarations", "messages": DECLARATIONS, "flows": ["egress"],
                      "permission": "allow", "key_exprs": [everything]})
        subjects.append({"id": f"{mission}/all", **_subject([u.name for u in clients], auth)})
        policies.append({"id": f"{mission}/members", "rules": [f"{mission}/declarations"],
                         "subjects": [f"{mission}/all"]})
        routers = [u.name for u in users if u.is_router]
        if routers:
            # The link from another site's router: by its user where it dialled us, by its certificate where we
            # dialled it (module docstring). Only what routing needs: the kinds the roles use, on the keys some
            # client of the mission may publish or read (every client was held to its own rules where it entered
            # the mesh), never delete; the router processes hold no role's credentials and run no role.
            rules.append({"id": f"{mission}/forward", "messages": FORWARD, "flows": ["ingress", "egress"],
                          "permission": "allow", "key_exprs": mission_keys(clients)})
            # each site router's certificate names it alone (CN = its user name): one site's key is not every
            # site's. With mTLS both ends of a router link see the other's certificate: the common names alone.
            mesh = [{"id": f"{mission}/router-certificates", "cert_common_names": routers}]
            if auth == "usrpwd":
                mesh.insert(0, {"id": f"{mission}/routers", "usernames": routers})
            subjects += mesh
            policies.append({"id": f"{mission}/mesh", "rules": [f"{mission}/forward"],
                             "subjects": [m["id"] for m in mesh]})
        for u in clients:
            rules += [
                {"id": f"{u.name}/publish", "messages": PUBLISH, "flows": ["ingress"], "permission": "allow",
                 "key_exprs": u.publish_keys()},
                {"id": f"{u.name}/observe", "messages": OBSERVE, "flows": ["ingress"], "permission": "allow",
                 "key_exprs": u.read_keys()},
                {"id": f"{u.name}/deliver", "messages": DELIVER, "flows": ["egress"], "permission": "allow",
                 "key_exprs": sorted(set(u.read_keys()) | set(u.publish_keys()))},
            ]
            subjects.append({"id": u.name, **_subject([u.name], auth)})
            policies.append({"id": f"{u.name}/own", "rules": [f"{u.name}/{r}" for r in ("publish", "observe",
                                                                                         "deliver")],
                             "subjects": [u.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _base(mode: str) -> dict[str, Any]:
    # Containers and CI have no multicast: explicit endpoints only (docs/contract.md §11). Shared memory off,
    # so every byte crosses the network and the byte counts mean what they say.
    return {"mode": mode, "scouting": {"multicast": {"enabled": False}},
            "transport": {"shared_memory": {"enabled": False}}}


def router_config(
    listen: Sequence[str] = (f"tcp/0.0.0.0:{PORT}",),
    *,
    tls_dir: str | None = None,
    mtls: bool = False,
    users_file: str | None = None,
    identity: tuple[str, str] | None = None,
    acl: Mapping[str, Any] | None = None,
    connect: Sequence[str] = (),
    cert: str = "router",
) -> dict[str, Any]:
    """A router: listens on `listen`; TLS with `tls_dir`/`cert`.{pem,key} (an edge site router: its own,
    `<mission>.router-<a>`); usrpwd with `users_file`; `acl` from `acl_config`; `connect` meshes it with other
    routers, as `identity` (user, password)."""
    cfg = _base("router")
    cfg["listen"] = {"endpoints": list(listen)}
    if connect:
        cfg["connect"] = {"endpoints": list(connect)}
    if tls_dir is not None:
        cfg["transport"]["link"] = {"tls": {
            "root_ca_certificate": f"{tls_dir}/ca.pem",
            "listen_certificate": f"{tls_dir}/{cert}.pem",
            "listen_private_key": f"{tls_dir}/{cert}.key",
            "connect_certificate": f"{tls_dir}/{cert}.pem",
            "connect_private_key": f"{tls_dir}/{cert}.key",
            "enable_mtls": mtls,
        }}
    if users_file is not None:
        usrpwd: dict[str, Any] = {"dictionary_file": users_file}
        if identity is not None:  # the router's own identity when it dials another router
            usrpwd.update(user=identity[0], password=identity[1])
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
    topology: Topology = "star",
    auth: Auth | None = None,
) -> dict[str, str]:
    """Random passwords for every user of the mission; users.txt, the router configs and one client config
    per user in `out` (files 0600), each with the mission's signing keys it may hold (`metadata.bjot_signing`:
    every public key; the launcher's the stop key, robot i's its model key). Returns {username: password}.

    Star: `connect` is the router's endpoints, `listen` the router's (default every address, port 7447);
    writes router.json5. Edge: `connect[a]` is site a's router as the others dial it, `listen[a]` what it
    listens on (default every address, that port); writes one `<mission>.router-<a>.json5` per site (the site
    router process's config, `bjot router --config`: it dials the site routers below it as
    `<mission>.router-<a>` and holds no signing key), one `<mission>.ap-<a>.json5` per AP (a client of its site's
    router first, then the others in ring order, `ap_client_dial`, under the AP's rules), and each other client's
    endpoints are the sites in `edge_dial` order.

    `auth` (default: `mtls` over TLS, `usrpwd` without): with `mtls` every process authenticates with a certificate
    of its own, `<tls_dir>/<user>.pem` and `.key` (CN = its user name; `client_cert_names` lists them for
    make_certs.sh), the ACL names certificates, and no password exists anywhere: no users.txt, no router
    dictionary, no process holding another's secret. Returns {} then."""
    topology = check_topology(topology)
    users = mission_users(mission, robots, aps, topology)
    use_tls = any(ep.startswith("tls/") for ep in connect)
    auth = auth or ("mtls" if use_tls else "usrpwd")
    if auth == "mtls" and (not use_tls or tls_dir is None):
        raise SecurityError("mTLS needs TLS endpoints (tls/...) and a tls_dir holding each process's certificate")
    mtls = auth == "mtls"
    pw = {} if mtls else {u.name: (passwords or {}).get(u.name) or secrets.token_urlsafe(18) for u in users}
    # The mission's signing keys (common/signing.py): the stop's and one per robot's models. Each role's config
    # carries every public key and only its own private one; nothing else keeps them.
    keys = generate_keys(mission, robots)
    out.mkdir(parents=True, exist_ok=True)
    if not mtls:
        (out / "users.txt").write_text("".join(f"{name}:{p}\n" for name, p in pw.items()))
        (out / "users.txt").chmod(0o600)
    (out / ".gitignore").write_text("*\n")
    proto = "tls" if use_tls else "tcp"
    tls = tls_dir if use_tls else None
    acl = acl_config({mission: (robots, aps)}, topology, auth)
    users_file = None if mtls else f"{dir_in_container}/users.txt"
    what = (f"{'mTLS (a certificate per process)' if mtls else 'usrpwd'} + access control"
            f"{' + TLS' if use_tls and not mtls else ''}")
    if topology == "star":
        router_listen = list(listen or [f"{proto}/0.0.0.0:{PORT}"])
        write_json5(out / "router.json5", router_config(router_listen, tls_dir=tls, mtls=mtls, users_file=users_file,
                                                        acl=acl),
                    f"bjot router for mission {mission!r}: {what}.", 0o600)
    elif len(connect) != aps or (listen is not None and len(listen) != aps):
        raise SecurityError(f"the edge topology needs one endpoint per AP ({aps}): connect {list(connect)}, "
                            f"listen {list(listen or [])}")
    for u in users:
        if u.is_router:
            a = int(u.id or 0)
            own = listen[a] if listen is not None else f"{proto}/0.0.0.0:{connect[a].rsplit(':', 1)[1]}"
            dial = [connect[b] for b in edge_dial("ap", a, aps)]  # the site routers below it
            if mtls:  # its certificate is its identity both ways: no dictionary, no password of anyone's
                cfg = router_config([own], tls_dir=tls, mtls=True, acl=acl, connect=dial, cert=u.name)
            else:
                # Its own dictionary: the users that log in to it, no other router's password it does not need.
                dictionary = out / router_users_file(u.name)
                dictionary.write_text("".join(f"{n}:{pw[n]}\n" for n in router_dictionary(users, a, aps)))
                dictionary.chmod(0o600)
                cfg = router_config([own], tls_dir=tls, users_file=f"{dir_in_container}/{router_users_file(u.name)}",
                                    identity=(u.name, pw[u.name]), acl=acl, connect=dial, cert=u.name)
            # no signing metadata: a router only forwards, it checks and signs nothing
            write_json5(out / f"{u.name}.json5", cfg, f"bjot site {a}'s router (`bjot router --config`) for mission "
                        f"{mission!r}: {what}; it dials the site routers below it as {u.name}.", 0o600)
            continue
        if topology == "star":
            endpoints = list(connect)
        else:  # an AP: its own site's router first; any other client: its home site first (app/topology.py)
            order = ap_client_dial(int(u.id or 0), aps) if u.role == "ap" else edge_dial(u.role, int(u.id or 0), aps)
            endpoints = [connect[b] for b in order]
        if mtls:
            cfg = client_config(endpoints, ca=f"{tls_dir}/ca.pem", cert=f"{tls_dir}/{u.name}.pem",
                                key=f"{tls_dir}/{u.name}.key")
        else:
            cfg = client_config(endpoints, ca=f"{tls_dir}/ca.pem" if use_tls and tls_dir else None,
                                user=u.name, password=pw[u.name])
        cfg["metadata"] = {METADATA_KEY: signing_metadata(keys, u.role, u.id)}  # its own private key, if any
        write_json5(out / f"{u.name}.json5", cfg, f"bjot {u.role} credentials: "
                    f"{'its certificate, CN' if mtls else 'user'} {u.name}.", 0o600)
    return pw


def client_cert_names(mission: str, robots: int, aps: int, topology: Topology = "star") -> list[str]:
    """The client certificates an mTLS deployment needs (make_certs.sh's CLIENT_NAME arguments): one per process
    that is not a site router (those are AP_ROUTERS), APs included, CN = its user name."""
    return [u.name for u in mission_users(mission, robots, aps, topology) if not u.is_router]


def router_users_file(router_user: str) -> str:
    """The file name of an edge site router's own usrpwd dictionary (`m1.router-0.users.txt`)."""
    return f"{router_user}.users.txt"


def router_dictionary(users: Sequence[User], a: int, aps: int) -> list[str]:
    """The users site `a`'s router must know (edge topology): every client (APs, robots, the scanner and the
    launcher dial every site, their home one first: any may fail over to it) and the routers that dial it (those
    above it), never its own or another router's identity that never logs in to it."""
    diallers = {f"{users[0].mission}.router-{b}" for b in range(aps) if a in edge_dial("ap", b, aps)}
    return [u.name for u in users if not u.is_router or u.name in diallers]


# --------------------------------------------------------------------------- certificates


def make_certs(out: Path, ca_dir: Path, sans: str | None = None, clients: Sequence[str] = (),
               routers: Mapping[str, str] | None = None) -> None:
    """deploy/tls/make_certs.sh: the CA's key in `ca_dir`, the CA certificate and the router's in `out`;
    `routers`: {router user: SANS} for one certificate per site router (the edge topology)."""
    if shutil.which("openssl") is None:
        raise SecurityError("openssl is not installed: it makes the TLS certificates")
    if not MAKE_CERTS.exists():
        raise SecurityError(f"{MAKE_CERTS} is missing (run from a bjot checkout)")
    env = dict(os.environ, CA_DIR=str(ca_dir), FORCE="1")
    if sans:
        env["ROUTER_SANS"] = sans
    if routers:
        env["AP_ROUTERS"] = " ".join(f"{name}={s}" for name, s in routers.items())
    done = subprocess.run(["bash", str(MAKE_CERTS), str(out), *clients], env=env, capture_output=True, text=True,
                          timeout=120)
    if done.returncode != 0:
        raise SecurityError(f"make_certs.sh failed: {done.stderr.strip()[-500:]}")


@dataclass(frozen=True)
class SecureRun:
    """What `bjot up --secure` hands its processes: a folder of their configs (the CA's key is not in it)."""

    dir: Path
    mission: str
    endpoints: tuple[str, ...]
    """star: the router's endpoint; edge: AP a's router at index a"""
    topology: Topology = "star"

    @property
    def endpoint(self) -> str:
        """The star's router (edge: AP 0's)."""
        return self.endpoints[0]

    @property
    def router_config(self) -> Path:
        """The star router's config (edge: each AP's is `user_config("ap", a)`)."""
        return self.dir / "router.json5"

    def user_config(self, role: str, pid: int | None) -> Path:
        """The config a process runs with: its user's credentials (an AP's are an AP client's in both topologies;
        ("router", a): site a's router process's, edge only)."""
        if role == "router" and self.topology != "edge":
            raise SecurityError("the star's router has no user: its config is `router_config`")
        return self.dir / f"{User(self.mission, role, None if role in ('scanner', 'launcher') else pid).name}.json5"


def prepare_secure_run(secrets_dir: Path, mission: str, robots: int, aps: int, port: int,
                       topology: Topology = "star") -> SecureRun:
    """A per-run CA (its key made in a private temporary folder and destroyed once the router's certificate is
    signed: no process of the run, and nothing left behind, holds it), the router's certificate for 127.0.0.1,
    one user and password per process, the ACL, and every process's config, in `secrets_dir` (mode 0700).
    Star: the router on 127.0.0.1:`port`; edge: site a's router (a process of its own) on 127.0.0.1:`port`+a,
    each with a certificate of its own (CN `<mission>.router-<a>`; its SANs name 127.0.0.1, where every site
    router listens here), and each AP a client with its AP certificate."""
    topology = check_topology(topology)
    secrets_dir.mkdir(parents=True, exist_ok=True)
    secrets_dir.chmod(0o700)
    tls = secrets_dir / "tls"
    # edge: a certificate per site router, CN its router user (every site router listens on 127.0.0.1 here, so
    # they share the SANs; in compose and Kubernetes each names its own site's host alone)
    routers = {u.name: "DNS:localhost,IP:127.0.0.1" for u in mission_users(mission, robots, aps, topology)
               if u.is_router}
    with tempfile.TemporaryDirectory(prefix="bjot-ca-") as ca_dir:  # and a client certificate per process (mTLS)
        make_certs(tls, Path(ca_dir), sans="DNS:localhost,IP:127.0.0.1", routers=routers,
                   clients=client_cert_names(mission, robots, aps, topology))
    endpoints = [f"tls/127.0.0.1:{port + a}" for a in range(aps if topology == "edge" else 1)]
    write_secrets(secrets_dir, mission, robots, aps, connect=endpoints, tls_dir=str(tls),
                  dir_in_container=str(secrets_dir), listen=endpoints, topology=topology)
    return SecureRun(secrets_dir, mission, tuple(endpoints), topology)


# --------------------------------------------------------------------------- the router's own check


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (`tcp/127.0.0.1:7447`, `tls/[::1]:7447`, `unixsock-stream/...`) is reachable
    from this host only."""
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock") or proto == "unixpipe":
        return True
    host = address.rsplit(":", 1)[0].strip("[]").split("#", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: whatever it resolves to, maybe not this host only


def router_is_secured(config: Mapping[str, Any]) -> tuple[bool, str]:
    """Whether a router config authenticates every client (usrpwd or mTLS) and enforces an ACL that denies by
    default; (False, what is missing) otherwise."""
    transport = config.get("transport") or {}
    auth = (transport.get("auth") or {}).get("usrpwd") or {}
    mtls = ((transport.get("link") or {}).get("tls") or {}).get("enable_mtls") is True
    acl = config.get("access_control") or {}
    missing = []
    if not auth.get("dictionary_file") and not mtls:
        missing.append("authentication (transport.auth.usrpwd.dictionary_file, or mTLS)")
    if acl.get("enabled") is not True or acl.get("default_permission") != "deny":
        missing.append("access control (access_control.enabled, default_permission deny)")
    return not missing, " and ".join(missing)
