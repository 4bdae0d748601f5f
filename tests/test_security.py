"""Secured Zenoh against a real router: TLS with the generated CA, usrpwd authentication, access
control per role, and mission isolation on one router.

The router is `deploy/probe.py router` (Zenoh router mode from Python) in a subprocess on
127.0.0.1 with a random free port and multicast scouting off; its configs come from
`deploy/zenoh_configs.py`, the generator of the committed deploy/zenoh/ files. Clients are
sessions in this process. A refused client only sees a connect timeout (docs/contract.md §11), so the
refusal tests use a 1 s connect timeout.

Whether a denied message was dropped is decided without sleeping: after the denied puts, the
same session puts an allowed "fence" message; Zenoh keeps one session's messages in order, so
once the fence has arrived, anything allowed before it would have arrived too.
"""

from __future__ import annotations

import importlib.util
import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh
from warm_cli import bjot

from common.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
PROBE = ROOT / "deploy" / "probe.py"
MAKE_CERTS = ROOT / "deploy" / "tls" / "make_certs.sh"


def _load_generator() -> Any:
    spec = importlib.util.spec_from_file_location("bjot_zenoh_configs", ROOT / "deploy" / "zenoh_configs.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


zc = _load_generator()


@contextmanager
def router(tmp: Path, cfg: dict[str, Any] | Path) -> Iterator[None]:
    """A real router process with `cfg` (or the config file `cfg`); stopped (then killed) on exit."""
    if isinstance(cfg, Path):
        path = cfg
    else:
        path = tmp / f"router-{free_port()}.json5"
        path.write_text(json.dumps(cfg))
    proc = subprocess.Popen([sys.executable, str(PROBE), "router", "--config", str(path), "--seconds", "120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if json.loads(line or '{"event": "eof"}')["event"] != "ready":
            proc.kill()
            raise AssertionError(f"router did not start: {line} {proc.communicate()[1][-2000:]}")
        yield
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def open_client(cfg: dict[str, Any]) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


def assert_refused(*cfgs: dict[str, Any]) -> None:
    """Every config's session is refused. A refusal ends at the client's open timeout, so the configs are tried at
    once, each on a thread of its own: one timeout's wait for all of them."""
    def refused(cfg: dict[str, Any]) -> bool:
        try:
            session = open_client(cfg)
        except zenoh.ZError:
            return True
        session.close()
        return False

    with ThreadPoolExecutor(len(cfgs)) as pool:
        outcomes = list(pool.map(refused, cfgs))
    assert all(outcomes), [cfg for cfg, ok in zip(cfgs, outcomes, strict=True) if not ok]


class Inbox:
    """A subscriber's received (key, payload) pairs, with a wait for a given key."""

    def __init__(self, session: zenoh.Session, *key_exprs: str) -> None:
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.subs = [session.declare_subscriber(k, lambda s: self.q.put((str(s.key_expr), s.payload.to_bytes())))
                     for k in key_exprs]
        self.seen: list[tuple[str, bytes]] = []

    def until(self, key: str, payload: bytes, timeout: float = 30.0) -> list[tuple[str, bytes]]:
        """Everything received up to and including (key, payload); fails if it does not come."""
        if (key, payload) in self.seen:
            return list(self.seen)
        while True:
            try:
                item = self.q.get(timeout=timeout)
            except queue.Empty:
                raise AssertionError(f"never received {key} {payload!r}; got {self.seen}") from None
            self.seen.append(item)
            if item == (key, payload):
                return list(self.seen)


def fence_through(pub: zenoh.Session, inbox: Inbox, key: str, within_s: float = 60.0) -> list[tuple[str, bytes]]:
    """Put the fence until the subscriber (whose declaration may still be propagating) gets it."""
    deadline = time.monotonic() + within_s
    i = 0
    while time.monotonic() < deadline:
        i += 1
        pub.put(key, f"fence {i}".encode())
        try:
            return inbox.until(key, f"fence {i}".encode(), timeout=0.25)
        except AssertionError:
            continue
    raise AssertionError(f"fence on {key} never arrived; got {inbox.seen}")


def assert_only_end_arrives(inbox: Inbox, by: zenoh.Session, key: str, end: bytes,
                            dropped: list[tuple[zenoh.Session, str, bytes]]) -> None:
    """Once a fence from `by` on `key` got through: the `dropped` puts, then `by`'s `end` on `key`; the inbox
    gets `end` and nothing before it (the `dropped` ones were refused or kept apart on the way)."""
    fence_through(by, inbox, key)
    inbox.seen.clear()
    for session, k, payload in dropped:
        session.put(k, payload)
    by.put(key, end)
    assert inbox.until(key, end) == [(key, end)]


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed: cannot make certificates")
    out: dict[str, Path] = {}
    # ours: a client certificate per process of the edge fixture's mission (mTLS: CN = its user name); foreign: a
    # CA of someone else's, with a robot 0 certificate of its own
    ours = zc.client_cert_names("m1", 2, 2, "edge")
    for name, clients in (("ours", ours), ("foreign", ["m1.robot-0"])):
        d = tmp_path_factory.mktemp(f"certs-{name}")
        # the edge's AP routers: a certificate each, CN its router user (every AP here on 127.0.0.1)
        env = dict(os.environ, CA_DIR=str(d / "ca"),
                   AP_ROUTERS=" ".join(f"m1.router-{a}=DNS:localhost,IP:127.0.0.1" for a in range(2)))
        subprocess.run(["bash", str(MAKE_CERTS), str(d / "out"), *clients], check=True, capture_output=True,
                       timeout=60, env=env)
        out[name] = d / "out"
        out[f"{name}-ca"] = d / "ca"
    return out


# --------------------------------------------------------------------------- TLS


def test_make_certs_outputs_verify(certs: dict[str, Path]) -> None:
    d = certs["ours"]
    for f in ("ca.pem", "router.pem", "router.key", "m1.robot-0.pem", "m1.robot-0.key", "m1.router-0.pem",
              "m1.router-1.key"):
        assert (d / f).stat().st_size > 0, f
    subject = subprocess.run(["openssl", "x509", "-in", str(d / "m1.router-1.pem"), "-noout", "-subject"],
                             capture_output=True, text=True, check=True).stdout
    assert "CN = m1.router-1" in subject or "CN=m1.router-1" in subject, subject  # each AP router's names it alone
    assert (d / "router.key").stat().st_mode & 0o077 == 0, "private keys must not be world-readable"
    # the CA's key is made outside the folder a deployment hands its nodes
    assert not (d / "ca.key").exists() and (certs["ours-ca"] / "ca.key").stat().st_mode & 0o077 == 0
    text = subprocess.run(["openssl", "x509", "-in", str(d / "router.pem"), "-noout", "-ext", "subjectAltName"],
                          capture_output=True, text=True, check=True).stdout
    assert "localhost" in text and "127.0.0.1" in text and "bjot-router" in text
    foreign = subprocess.run(["openssl", "verify", "-CAfile", str(certs["foreign"] / "ca.pem"), str(d / "router.pem")],
                             capture_output=True, text=True)
    assert foreign.returncode != 0


def test_tls_router_accepts_our_ca_and_refuses_others(tmp_path: Path, certs: dict[str, Path]) -> None:
    port = free_port()
    ours, foreign = certs["ours"], certs["foreign"]
    with router(tmp_path, zc.router_config([f"tls/127.0.0.1:{port}"], tls_dir=str(ours))):
        good = zc.client_config([f"tls/localhost:{port}"], ca=str(ours / "ca.pem"), timeout_ms=3000)
        with open_client(good) as sub_s, open_client(good) as pub_s:
            inbox = Inbox(sub_s, "bjot/m1/**")
            fence_through(pub_s, inbox, "bjot/m1/robot/0/status")
        assert_refused(zc.client_config([f"tls/localhost:{port}"], timeout_ms=1000),  # no CA: system roots
                       zc.client_config([f"tls/localhost:{port}"], ca=str(foreign / "ca.pem"), timeout_ms=1000),
                       zc.client_config([f"tcp/127.0.0.1:{port}"], timeout_ms=1000))  # plain TCP to a TLS port


def test_mtls_router_requires_a_client_certificate(tmp_path: Path, certs: dict[str, Path]) -> None:
    port = free_port()
    d = certs["ours"]
    with router(tmp_path, zc.router_config([f"tls/127.0.0.1:{port}"], tls_dir=str(d), mtls=True)):
        with_cert = zc.client_config([f"tls/localhost:{port}"], ca=str(d / "ca.pem"), cert=str(d / "m1.robot-0.pem"),
                                     key=str(d / "m1.robot-0.key"), timeout_ms=3000)
        with open_client(with_cert):
            pass
        assert_refused(zc.client_config([f"tls/localhost:{port}"], ca=str(d / "ca.pem"), timeout_ms=1000))


# --------------------------------------------------------------------------- usrpwd + access control


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One router with usrpwd + ACL for missions m1 and m2 (2 robots, 1 AP each), over TCP."""
    tmp = tmp_path_factory.mktemp("secured")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    pw: dict[str, str] = {}
    for mission in ("m1", "m2"):
        pw.update(zc.write_secrets(tmp / mission, mission, robots=2, aps=1, connect=[endpoint], tls_dir=None,
                                   dir_in_container=str(tmp / mission)))
    users = tmp / "users.txt"
    users.write_text((tmp / "m1" / "users.txt").read_text() + (tmp / "m2" / "users.txt").read_text())
    cfg = zc.router_config([endpoint], users_file=str(users), acl=zc.acl_config({"m1": (2, 1), "m2": (2, 1)}))
    with router(tmp, cfg):
        yield {"endpoint": endpoint, "pw": pw, "dir": tmp}


def user_cfg(secured: dict[str, Any], user: str, password: str | None = None, timeout_ms: int = 3000) -> dict[str, Any]:
    return zc.client_config([secured["endpoint"]], user=user,
                            password=secured["pw"][user] if password is None else password, timeout_ms=timeout_ms)


def test_generated_client_configs_connect(secured: dict[str, Any]) -> None:
    path = secured["dir"] / "m1" / "m1.robot-1.json5"
    assert path.stat().st_mode & 0o077 == 0
    with zenoh.open(zenoh.Config.from_file(str(path))):
        pass


def test_usrpwd_refuses_missing_wrong_or_unknown_credentials(secured: dict[str, Any]) -> None:
    ep = [secured["endpoint"]]
    assert_refused(zc.client_config(ep, timeout_ms=1000),
                   user_cfg(secured, "m1.robot-0", password="not-the-password", timeout_ms=1000),
                   zc.client_config(ep, user="m1.robot-7", password=secured["pw"]["m1.robot-0"], timeout_ms=1000))
    with open_client(user_cfg(secured, "m1.robot-0")):
        pass


#: What an AP subscribes to (a subscription on more than its role reads, `bjot/m1/**`, is refused whole).
AP_READS = ("bjot/m1/poi", "bjot/m1/robot/*/status", "bjot/m1/robot/*/event", "bjot/m1/robot/*/model/**",
            "bjot/m1/ap/*/plan", "bjot/m1/stop")


def test_acl_robot_publishes_only_its_own_keys(secured: dict[str, Any]) -> None:
    with ExitStack() as stack:
        ap = stack.enter_context(open_client(user_cfg(secured, "m1.ap-0")))
        launcher = stack.enter_context(open_client(user_cfg(secured, "m1.launcher")))
        robot0 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-0")))
        inbox = Inbox(ap, *AP_READS)
        control = Inbox(launcher, "bjot/m1/ap/*/control")
        # every subscription live (each propagates on its own); robot 0's own keys pass
        for key in ("bjot/m1/robot/0/status", "bjot/m1/robot/0/event", "bjot/m1/robot/0/model/0/manifest"):
            fence_through(robot0, inbox, key)
        fence_through(ap, control, "bjot/m1/ap/0/control")
        inbox.seen.clear()
        control.seen.clear()
        robot0.put("bjot/m1/robot/1/status", b"spoofed status of robot 1")
        robot0.put("bjot/m1/robot/1/model/1/0", b"spoofed chunk")
        robot0.put("bjot/m1/poi", b"robot posing as the scanner")
        robot0.put("bjot/m1/ap/0/plan", b"robot posing as the lead AP")
        robot0.put("bjot/m1/ap/0/control", b"robot declaring the mission complete")
        robot0.put("bjot/m1/stop", b"robot stopping the mission")
        robot0.put("bjot/m1/robot/0/event", b"own event")
        robot0.put("bjot/m1/robot/0/model/1/manifest", b"own manifest")
        # each subscriber's callbacks run on a thread of their own: an end fence through every subscription
        ends = [("bjot/m1/robot/0/status", b"end"), ("bjot/m1/robot/0/event", b"end"),
                ("bjot/m1/robot/0/model/0/manifest", b"end")]
        for key, payload in ends:
            robot0.put(key, payload)
        for key, payload in ends:
            inbox.until(key, payload)
        keys = sorted({k for k, p in inbox.seen if p != b"end"})
        assert keys == ["bjot/m1/robot/0/event", "bjot/m1/robot/0/model/1/manifest"]
        ap.put("bjot/m1/ap/0/control", b"control-end")
        assert [p for _, p in control.until("bjot/m1/ap/0/control", b"control-end")] == [b"control-end"]


def test_acl_only_aps_publish_tasks_only_scanner_publishes_poi(secured: dict[str, Any]) -> None:
    with ExitStack() as stack:
        robot1 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-1")))
        ap = stack.enter_context(open_client(user_cfg(secured, "m1.ap-0")))
        scanner = stack.enter_context(open_client(user_cfg(secured, "m1.scanner")))
        robot0 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-0")))
        assert_only_writer(Inbox(robot1, "bjot/m1/robot/1/tasks"), "bjot/m1/robot/1/tasks", ap,
                           (scanner, robot0))  # an AP sends tasks
        assert_only_writer(Inbox(ap, "bjot/m1/poi"), "bjot/m1/poi", scanner,
                           (robot0, robot1))  # the scanner publishes PoIs


def test_two_missions_on_one_router_never_see_each_other(secured: dict[str, Any]) -> None:
    with ExitStack() as stack:
        ap1 = stack.enter_context(open_client(user_cfg(secured, "m1.ap-0")))
        ap2 = stack.enter_context(open_client(user_cfg(secured, "m2.ap-0")))
        r1 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-0")))
        r2 = stack.enter_context(open_client(user_cfg(secured, "m2.robot-0")))
        in1, in2 = Inbox(ap1, "bjot/m1/robot/*/status"), Inbox(ap2, "bjot/m2/robot/*/status")
        greedy = Inbox(ap2, "bjot/**")  # an m2 user asking for everything gets nothing of m1
        fence_through(r1, in1, "bjot/m1/robot/0/status")
        fence_through(r2, in2, "bjot/m2/robot/0/status")
        in1.seen.clear()
        in2.seen.clear()
        r2.put("bjot/m1/robot/0/status", b"m2 robot writing into m1")
        r1.put("bjot/m2/robot/0/status", b"m1 robot writing into m2")
        # each end marker is sent after the router has handled the other mission's forged put
        r2.put("bjot/m2/robot/0/status", b"m2 end")
        in2.until("bjot/m2/robot/0/status", b"m2 end")
        r1.put("bjot/m1/robot/0/status", b"m1 end")
        assert in1.until("bjot/m1/robot/0/status", b"m1 end") == [("bjot/m1/robot/0/status", b"m1 end")]
        r2.put("bjot/m2/robot/0/status", b"m2 end 2")
        assert [p for _, p in in2.until("bjot/m2/robot/0/status", b"m2 end 2")] == [b"m2 end", b"m2 end 2"]
        leaked = [k for k, _ in greedy.seen + _drain(greedy) if k.startswith("bjot/m1/")]
        assert leaked == []


def assert_only_writer(inbox: Inbox, key: str, writer: zenoh.Session, forgers: tuple[zenoh.Session, ...]) -> None:
    """Once `writer`'s fence reaches `inbox`, the forgers' puts on `key` are dropped and the writer's next gets
    through alone."""
    fence_through(writer, inbox, key)
    inbox.seen.clear()
    for who in forgers:
        who.put(key, b"forged")
    writer.put(key, b"real")
    assert [p for _, p in inbox.until(key, b"real")] == [b"real"]


def test_acl_only_robot_r_publishes_robot_rs_model_and_metrics(secured: dict[str, Any]) -> None:
    """Issue 24: a model for robot 1 (manifest, chunk) and robot 1's final report come from robot 1's credentials
    alone: robot 0's, an AP's, the scanner's and the launcher's puts there never reach the AP or the launcher."""
    with ExitStack() as stack:
        robot1 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-1")))
        robot0 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-0")))
        ap = stack.enter_context(open_client(user_cfg(secured, "m1.ap-0")))
        scanner = stack.enter_context(open_client(user_cfg(secured, "m1.scanner")))
        launcher = stack.enter_context(open_client(user_cfg(secured, "m1.launcher")))
        for key in ("bjot/m1/robot/1/model/7/manifest", "bjot/m1/robot/1/model/7/0"):
            # (a session hears its own puts without any router: each forger's put is watched from another one)
            assert_only_writer(Inbox(ap, key), key, robot1, (robot0, scanner, launcher))
            assert_only_writer(Inbox(launcher, key), key, robot1, (ap,))
        key = "bjot/m1/metrics/robot/1"
        assert_only_writer(Inbox(launcher, key), key, robot1, (robot0, ap, scanner))


def _drain(inbox: Inbox) -> list[tuple[str, bytes]]:
    out = []
    while True:
        try:
            out.append(inbox.q.get_nowait())
        except queue.Empty:
            return out


def test_zenoh_namespace_isolates_same_mission_id(tmp_path: Path) -> None:
    """Two deployments both using mission `m1` on one router, kept apart by Zenoh's `namespace`."""
    port = free_port()
    with router(tmp_path, zc.router_config([f"tcp/127.0.0.1:{port}"])):
        def tenant(ns: str) -> dict[str, Any]:
            cfg = zc.client_config([f"tcp/127.0.0.1:{port}"], timeout_ms=3000)
            cfg["namespace"] = ns
            return cfg

        with ExitStack() as stack:
            a_sub = stack.enter_context(open_client(tenant("site-a")))
            a_pub = stack.enter_context(open_client(tenant("site-a")))
            b_pub = stack.enter_context(open_client(tenant("site-b")))
            assert_only_end_arrives(Inbox(a_sub, "bjot/m1/**"), a_pub, "bjot/m1/robot/0/status", b"site a",
                                    [(b_pub, "bjot/m1/robot/0/status", b"site b")])


def test_acl_reads_are_least_privilege(secured: dict[str, Any]) -> None:
    """Robot 0 asking for everything of its mission gets its own tasks, but not robot 1's tasks, statuses,
    models or metrics."""
    with ExitStack() as stack:
        ap = stack.enter_context(open_client(user_cfg(secured, "m1.ap-0")))
        robot0 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-0")))
        robot1 = stack.enter_context(open_client(user_cfg(secured, "m1.robot-1")))
        greedy = Inbox(robot0, "bjot/m1/**")
        own = Inbox(robot0, "bjot/m1/robot/0/tasks")
        fence_through(ap, own, "bjot/m1/robot/0/tasks")
        ap.put("bjot/m1/robot/1/tasks", b"robot 1's tasks")
        robot1.put("bjot/m1/robot/1/status", b"robot 1's status")
        robot1.put("bjot/m1/robot/1/model/1/0", b"robot 1's model")
        robot1.put("bjot/m1/metrics/robot/1", b"robot 1's metrics")
        ap.put("bjot/m1/robot/0/tasks", b"fence-end")
        own.until("bjot/m1/robot/0/tasks", b"fence-end")
        # the greedy subscription saw nothing of robot 1 (each session's messages keep their order: robot 1's
        # were put before the end fence of robot 1's own, which the AP sees)
        watch = Inbox(ap, "bjot/m1/robot/1/status")
        fence_through(robot1, watch, "bjot/m1/robot/1/status")
        leaked = [k for k, _ in greedy.seen + _drain(greedy) if "/robot/1/" in k or "/metrics/" in k]
        assert leaked == []


def test_stop_is_the_launchers_alone_and_complete_the_aps(secured: dict[str, Any]) -> None:
    with ExitStack() as stack:
        scanner = stack.enter_context(open_client(user_cfg(secured, "m1.scanner")))
        ap = stack.enter_context(open_client(user_cfg(secured, "m1.ap-0")))
        launcher = stack.enter_context(open_client(user_cfg(secured, "m1.launcher")))
        # a second launcher session listens: a session's own puts reach its own subscribers without the router
        watcher = stack.enter_context(open_client(user_cfg(secured, "m1.launcher")))
        assert_only_writer(Inbox(scanner, "bjot/m1/stop"), "bjot/m1/stop", launcher, (ap,))  # the launcher stops
        # an AP declares the mission complete, on its own control key
        assert_only_writer(Inbox(watcher, "bjot/m1/ap/0/control"), "bjot/m1/ap/0/control", ap, (launcher,))


def test_router_refuses_to_listen_beyond_loopback_unsecured(tmp_path: Path, secured: dict[str, Any]) -> None:
    def router_cli(*args: str) -> subprocess.CompletedProcess:
        return bjot("router", *args, timeout=60)  # a process of its own, forked from a warm one (tests/warm_cli.py)

    done = router_cli("--listen", f"tcp/0.0.0.0:{free_port()}")
    assert done.returncode == 2 and "refusing to listen on tcp/0.0.0.0" in done.stderr and "--insecure" in done.stderr
    auth_only = tmp_path / "auth-only.json5"
    auth_only.write_text(json.dumps(zc.router_config(users_file=str(secured["dir"] / "users.txt"))))
    done = router_cli("--config", str(auth_only), "--listen", f"tcp/0.0.0.0:{free_port()}")
    assert done.returncode == 2 and "access control" in done.stderr


# --------------------------------------------------------------------------- the edge topology: a router per AP


@pytest.fixture(scope="module")
def edge(tmp_path_factory: pytest.TempPathFactory, certs: dict[str, Path]) -> Iterator[dict[str, Any]]:
    """The edge topology's two AP routers for mission m1 (2 robots), each with its generated config (TLS with mTLS:
    a certificate per process, the ACL by certificate common name), AP 1 dialling AP 0 over mTLS, as `bjot up
    --secure` runs them."""
    tmp = tmp_path_factory.mktemp("edge")
    endpoints = [f"tls/127.0.0.1:{free_port()}" for _ in range(2)]
    pw = zc.write_secrets(tmp, "m1", robots=2, aps=2, connect=endpoints, listen=endpoints,
                          tls_dir=str(certs["ours"]), dir_in_container=str(tmp), topology="edge")
    assert pw == {} and not list(tmp.glob("*users.txt"))  # mTLS: no password exists
    with router(tmp, tmp / "m1.router-0.json5"), router(tmp, tmp / "m1.router-1.json5"):
        yield {"endpoints": endpoints, "dir": tmp, "certs": certs["ours"], "ca": str(certs["ours"] / "ca.pem"),
               "foreign": certs["foreign"], "foreign_ca": str(certs["foreign"] / "ca.pem")}


def at_ap(edge: dict[str, Any], ap: int, user: str | None, timeout_ms: int = 3000, certs: Path | None = None,
          **tls: Any) -> dict[str, Any]:
    """A client of AP `ap`'s router with `user`'s certificate (from `certs`, default the run's; None: no
    certificate), trusting the run's CA."""
    tls = tls or {"ca": edge["ca"]}
    if user is None:
        return zc.client_config([edge["endpoints"][ap]], timeout_ms=timeout_ms, **tls)
    d = certs or edge["certs"]
    return zc.client_config([edge["endpoints"][ap]], timeout_ms=timeout_ms, cert=str(d / f"{user}.pem"),
                            key=str(d / f"{user}.key"), **tls)


def test_edge_ap_routers_forward_between_them_and_each_enforces_the_acl(edge: dict[str, Any]) -> None:
    """Robot 0 on AP 1's router (the one it fails over to), the launcher on AP 0's: robot 0's own status
    crosses the AP routers' TLS link, its puts on robot 1's keys are dropped at AP 1; the launcher's stop
    crosses the other way, robot 1's stop (on AP 0) is dropped."""
    with ExitStack() as stack:
        launcher = stack.enter_context(open_client(at_ap(edge, 0, "m1.launcher")))
        robot0 = stack.enter_context(open_client(at_ap(edge, 1, "m1.robot-0")))
        robot1 = stack.enter_context(open_client(at_ap(edge, 0, "m1.robot-1")))
        assert_only_end_arrives(Inbox(launcher, "bjot/m1/robot/*/status"), robot0, "bjot/m1/robot/0/status", b"end",
                                [(robot0, "bjot/m1/robot/1/status", b"robot 0 posing as robot 1")])
        assert_only_writer(Inbox(robot0, "bjot/m1/stop"), "bjot/m1/stop", launcher, (robot1,))


def test_edge_ap_credentials_are_an_ap_clients_not_a_routers(edge: dict[str, Any]) -> None:
    """Issue 24, least privilege in the secured edge: each site's router is a process of its own, and AP 0's own
    certificate at its site's router is an AP client's. Its puts on robot 1's status and model keys and on the
    stop key are dropped at that router's ingress (the launcher, on the other site's router, gets none of them,
    only AP 0's own mission_complete after them and the genuine writers' fences after that), and its
    subscription to `bjot/m1/**` is refused whole, while robot 1's status, which an AP reads, reaches AP 0's own
    subscription across the mesh."""
    with ExitStack() as stack:
        ap0 = stack.enter_context(open_client(at_ap(edge, 0, "m1.ap-0")))
        launcher = stack.enter_context(open_client(at_ap(edge, 1, "m1.launcher")))
        # the genuine writers of those keys, at AP 0's site (so their fences take the forgeries' path, after them)
        robot1 = stack.enter_context(open_client(at_ap(edge, 0, "m1.robot-1")))
        stopper = stack.enter_context(open_client(at_ap(edge, 0, "m1.launcher")))
        watched = {"bjot/m1/robot/1/status": robot1, "bjot/m1/robot/1/model/5/manifest": robot1,
                   "bjot/m1/robot/1/model/5/0": robot1, "bjot/m1/stop": stopper, "bjot/m1/ap/0/control": ap0}
        inboxes = {key: Inbox(launcher, key) for key in watched}
        for key, writer in watched.items():  # every subscription has reached AP 0's router
            fence_through(writer, inboxes[key], key)
            inboxes[key].seen.clear()
        for key in watched:
            if key != "bjot/m1/ap/0/control":
                ap0.put(key, b"forged by AP 0's credentials")
        control = "bjot/m1/ap/0/control"
        ap0.put(control, b"end")
        assert inboxes[control].until(control, b"end") == [(control, b"end")]
        for key, writer in watched.items():
            if key != "bjot/m1/ap/0/control":  # put after the forgery arrived or not: it comes after it either way
                writer.put(key, b"after")
                assert inboxes[key].until(key, b"after") == [(key, b"after")], key
        # a session of its own: a session hands what it receives for one subscription to its every matching one
        greedy = Inbox(stack.enter_context(open_client(at_ap(edge, 0, "m1.ap-0"))), "bjot/m1/**")
        own = Inbox(ap0, "bjot/m1/robot/*/status")
        robot1_far = stack.enter_context(open_client(at_ap(edge, 1, "m1.robot-1")))
        fence_through(robot1_far, own, "bjot/m1/robot/1/status")
        assert greedy.seen + _drain(greedy) == []


def test_edge_an_ap_puts_only_on_its_own_control_key(edge: dict[str, Any]) -> None:
    """Issue 24, the end of the mission from the lead alone: AP 1's own certificate, at either site's router, cannot
    put on AP 0's control key (dropped at ingress: the launcher, on the other site, gets only AP 0's own put after
    them), while AP 1's put on its own key crosses the mesh to the launcher (which then weighs who leads:
    app/completion.py LeadWatch). AP 0 likewise cannot speak on AP 1's key."""
    with ExitStack() as stack:
        launcher = stack.enter_context(open_client(at_ap(edge, 1, "m1.launcher")))
        ap0 = stack.enter_context(open_client(at_ap(edge, 0, "m1.ap-0")))
        ap1_at_0 = stack.enter_context(open_client(at_ap(edge, 0, "m1.ap-1")))
        ap1 = stack.enter_context(open_client(at_ap(edge, 1, "m1.ap-1")))
        ap0_at_1 = stack.enter_context(open_client(at_ap(edge, 1, "m1.ap-0")))
        lead_key, own_key = "bjot/m1/ap/0/control", "bjot/m1/ap/1/control"
        # each forger beside the genuine writer at one router: the writer's put takes the forgery's path, after it
        for writer, forger, key in ((ap0, ap1_at_0, lead_key), (ap0_at_1, ap1, lead_key), (ap1, ap0_at_1, own_key),
                                    (ap1_at_0, ap0, own_key)):  # the last: AP 1's own claim across the mesh
            assert_only_writer(Inbox(launcher, key), key, writer, (forger,))


def test_edge_ap_router_refuses_clients_without_valid_credentials(edge: dict[str, Any]) -> None:
    """mTLS: no certificate, a certificate of another CA (same CN), plain TCP, or a router we do not trust."""
    assert_refused(at_ap(edge, 1, None, timeout_ms=1000),
                   at_ap(edge, 1, "m1.robot-0", timeout_ms=1000, certs=edge["foreign"]),  # CN right, CA not ours
                   zc.client_config([edge["endpoints"][1].replace("tls/", "tcp/")], timeout_ms=1000),  # TCP to TLS
                   at_ap(edge, 1, "m1.robot-0", timeout_ms=1000, ca=edge["foreign_ca"]))  # a router we don't trust
    # the generated client config: robot 1 dials its home AP (1) first, then AP 0
    path = edge["dir"] / "m1.robot-1.json5"
    assert json.loads(zenoh.Config.from_file(str(path)).get_json("connect/endpoints")) == edge["endpoints"][::-1]
    with zenoh.open(zenoh.Config.from_file(str(path))):
        pass


def test_edge_ap_refuses_to_listen_beyond_loopback_unsecured(edge: dict[str, Any]) -> None:
    """`bjot ap` in router mode (the edge's AP) follows `bjot router`'s rule: beyond loopback only with usrpwd
    and a deny-by-default ACL (its generated config), or with --insecure said out loud."""
    mission = ["--mission", "m1", "--robots", "2", "--aps", "2", "--victims", "4", "--map-size", "16"]

    def ap(*args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "app.cli", "ap", "--id", "0", *mission, *args],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)

    for args in (["--mode", "router", "--listen", f"tcp/0.0.0.0:{free_port()}"], ["--edge", "tcp/ap-{}:7447"]):
        done = bjot("ap", "--id", "0", *mission, *args, cwd=ROOT)  # forked from a warm interpreter
        out = done.stdout + done.stderr
        assert done.returncode == 2 and "refusing to listen on tcp/0.0.0.0" in out and "--insecure" in out, out
    port = free_port()
    secured = ap("--mode", "router", "--listen", f"tls/0.0.0.0:{port}",
                 "--zenoh-config", str(edge["dir"] / "m1.router-0.json5"))
    try:
        wait_for_listen(port, secured)
    finally:
        secured.terminate()
        secured.communicate(timeout=30)


def wait_for_listen(port: int, proc: subprocess.Popen, within_s: float = 60.0) -> None:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[0][-2000:]
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listened on {port} within {within_s} s")


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("topology", ["edge", "star"])
def test_bjot_up_secure_runs_the_whole_mission_over_tls_usrpwd_and_acl(tmp_path: Path, topology: str) -> None:
    """`bjot up --secure`: a per-run CA, one user per process, the ACL, on the star's router or on every AP's
    router (edge, the default); every bjot process logs in as itself over TLS, and the rules allow all the
    framework needs (a key they forgot would stall the mission or lose a role's metrics; in the edge, a link
    between AP routers that the ACL did not let through would too). Nothing of the run's secrets is left
    behind, and the CA's key never was in the run."""
    run = tmp_path / "run"
    aps = "2" if topology == "edge" else "1"
    done = subprocess.run([sys.executable, "-m", "app.cli", "up", "--secure", "--topology", topology, "--robots", "3",
                           "--aps", aps, "--victims", "8", "--map-size", "24", "--seed", "1", "--allocator", "greedy",
                           "--no-live", "--no-view", "--run-dir", str(run), "--set", "timeout_s=600",
                           "--set", "join_timeout_s=20"],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    report = json.loads((run / "report.json").read_text())
    ms = report["mission"]
    assert done.returncode == 0 and ms["completed"] and ms["victims_rescued"] == 8, (ms, done.stderr[-3000:])
    assert all(p["reported"] for p in report["processes"]), report["processes"]
    assert report["security"] == {"tls": True, "per_process_users": True, "mtls": True, "access_control": True}
    assert report["topology"] == topology
    routers = report["router"].split(", ")
    assert len(routers) == int(aps) and all(r.startswith("tls/127.0.0.1:") for r in routers), routers
    assert ms["id"].startswith("m1-"), "a default mission id is unique per run"
    assert not (run / "secrets").exists()
    assert "ca.key" not in subprocess.run(["ls", "-R", str(run)], capture_output=True, text=True).stdout
    logs = "".join(p.read_text() for p in (run / "logs").glob("*.log"))
    assert "refused" not in logs and "Traceback" not in logs
    assert "final report confirmed" in logs  # the launcher's answers on collected/* pass the ACL


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the per-run CA")
@pytest.mark.parametrize("topology", ["edge", "star"])
def test_secure_run_gives_every_process_its_own_certificate_and_no_password(tmp_path: Path, topology: str) -> None:
    """Issue 24: `bjot up --secure`'s secrets hold no password at all (no users.txt, no router dictionary): each
    process's config names its own certificate and key, whose CN is its user name (the ACL's subject), and an AP's
    router certificate names that AP alone."""
    import app.zenoh_security as zs

    run = zs.prepare_secure_run(tmp_path / "secrets", "m1", 3, 2, free_port(), topology)
    assert not list(run.dir.rglob("*.txt")) and not list(run.dir.rglob("ca.key"))
    for user in zs.mission_users("m1", 3, 2, topology):
        path = run.dir / f"{user.name}.json5"
        text = path.read_text()
        assert "password" not in text and "usrpwd" not in text, user.name
        tls = json.loads(zenoh.Config.from_file(str(path)).get_json("transport/link/tls"))
        cert = Path(tls["connect_certificate"])
        assert tls["enable_mtls"] is True and cert.name == f"{user.name}.pem", user.name
        subject = subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", "-subject"], capture_output=True,
                                 text=True, check=True).stdout
        assert subject.strip().endswith(f"CN = {user.name}"), (user.name, subject)


@pytest.mark.parametrize("auth", ["mtls", "usrpwd"])
def test_edge_mesh_rule_names_the_routers_and_forwards_no_delete(auth: str) -> None:
    """The mesh rule's subjects are the AP routers alone (by certificate; with usrpwd also by user), and it grants
    the kinds bjot's roles use: no role ever deletes a key, so no delete crosses the mesh."""
    acl = zc.acl_config({"m1": (3, 2)}, "edge", auth)
    [mesh] = [p for p in acl["policies"] if p["id"] == "m1/mesh"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    names = {n for sid in mesh["subjects"] for key in ("cert_common_names", "usernames")
             for n in subjects[sid].get(key, [])}
    assert names == {"m1.router-0", "m1.router-1"}
    assert ("usernames" in str([subjects[sid] for sid in mesh["subjects"]])) == (auth == "usrpwd")
    [forward] = [r for r in acl["rules"] if r["id"] == "m1/forward"]
    assert "delete" not in forward["messages"] and {"put", "query", "reply", "liveliness_token"} <= set(
        forward["messages"])
    # only what routing needs: the keys some client may publish or read (not `bjot/m1/**`), and no router is a
    # client: every AP has a rule of its own, the star's
    assert "bjot/m1/**" not in forward["key_exprs"] and "bjot/m1/robot/2/status" in forward["key_exprs"]
    clients = {n for s in acl["subjects"] if s["id"] == "m1/all" for key in ("cert_common_names", "usernames")
               for n in s.get(key, [])}
    assert {"m1.ap-0", "m1.ap-1"} <= clients and not {"m1.router-0", "m1.router-1"} & clients


@pytest.mark.parametrize("topology", ["star", "edge"])
def test_acl_gives_each_ap_its_own_control_key_and_the_launcher_the_aps_tokens(topology: str) -> None:
    """Issue 24: AP a publishes on `ap/a/**` (its plan and its own control key), no AP on the old shared `control`
    key or another AP's; the launcher reads every AP's control key and the APs' liveliness tokens (who leads), and
    the edge's mesh carries both."""
    acl = zc.acl_config({"m1": (3, 3)}, topology, "mtls")
    rules = {r["id"]: r for r in acl["rules"]}
    for a in range(3):
        published = rules[f"m1.ap-{a}/publish"]["key_exprs"]
        assert f"bjot/m1/ap/{a}/**" in published and "bjot/m1/control" not in published
        assert not [k for k in published if k.startswith("bjot/m1/ap/") and not k.startswith(f"bjot/m1/ap/{a}/")]
    for user in ("robot-0", "scanner", "launcher"):
        assert not [k for k in rules[f"m1.{user}/publish"]["key_exprs"] if k.endswith("/control")], user
    reads = rules["m1.launcher/observe"]["key_exprs"]
    assert {"bjot/m1/ap/*/control", "bjot/m1/alive/ap/*"} <= set(reads) and "bjot/m1/control" not in reads
    assert "declare_liveliness_subscriber" in rules["m1.launcher/observe"]["messages"]
    assert "liveliness_token" in rules["m1.launcher/deliver"]["messages"]
    if topology == "edge":
        assert {"bjot/m1/ap/*/control", "bjot/m1/alive/ap/*"} <= set(rules["m1/forward"]["key_exprs"])


def test_secured_edge_configs_give_each_ap_a_client_and_each_site_router_its_own(tmp_path: Path) -> None:
    """Issue 24: the secured edge's secrets: AP a's config is a client's, with its own certificate (CN m1.ap-a),
    dialling its own site's router first; site a's router config listens, holds site a's router certificate and
    no signing key at all; no AP config names a router certificate."""
    ends = [f"tls/127.0.0.1:{7000 + a}" for a in range(3)]
    zc.write_secrets(tmp_path, "m1", robots=3, aps=3, connect=ends, listen=ends, tls_dir="/t", topology="edge")
    for a in range(3):
        ap = _json5(tmp_path / f"m1.ap-{a}.json5")
        assert ap["mode"] == "client" and "listen" not in ap
        assert ap["connect"]["endpoints"] == [ends[(a + k) % 3] for k in range(3)]
        assert ap["transport"]["link"]["tls"]["connect_certificate"] == f"/t/m1.ap-{a}.pem"
        assert "router" not in json.dumps(ap["transport"])
        site = _json5(tmp_path / f"m1.router-{a}.json5")
        assert site["mode"] == "router" and site["listen"]["endpoints"] == [ends[a]]
        assert site["transport"]["link"]["tls"]["listen_certificate"] == f"/t/m1.router-{a}.pem"
        assert site.get("connect", {}).get("endpoints", []) == ends[:a]  # the site routers below it
        assert "metadata" not in site  # a router signs and checks nothing: no key, not even a public one


def _json5(path: Path) -> dict[str, Any]:
    """A generated config (JSON under a `//` comment header)."""
    return json.loads("".join(line for line in path.read_text().splitlines(True) if not line.startswith("//")))
