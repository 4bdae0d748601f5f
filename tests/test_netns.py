"""Network-namespace launcher: topology, teardown, tbf shaping measured with real Zenoh traffic, and
a whole `bjot up --netns` mission.

The shaping tests (through `deploy/netns.py`) run a Zenoh router (Python, router mode) in the router
namespace and a client in a node namespace: a plain put stream and a real CCQ model upload go
through a tbf-limited veth (BLOCK puts, shared memory off), timed against bytes / rate. Tests that
touch the kernel need root and are skipped with the reason otherwise (CI runs as root).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from app.netns import (
    BULK_TOS,
    NS_PREFIX,
    CounterSampler,
    EdgeNetnsTopology,
    LinkCounters,
    NetnsCellReader,
    NetnsError,
    NetnsTopology,
    NodeSpec,
    cells_section,
    emulator_cell_reader,
    link_report,
    list_namespaces,
    netns_available,
    plan_netns,
    run_in_netns,
    write_cell_samples,
)
from common.config import load_config
from common.netem import SharedBucket, cell_dir, cell_file

ROOT = Path(__file__).resolve().parents[1]
NETNS_OK, NETNS_WHY = netns_available()
needs_netns = pytest.mark.skipif(not NETNS_OK, reason=f"netns tests skipped: {NETNS_WHY}")


def _load_netns_script() -> Any:
    spec = importlib.util.spec_from_file_location("bjot_deploy_netns", ROOT / "deploy" / "netns.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _ours(tag: str) -> list[str]:
    return [ns for ns in list_namespaces() if ns.startswith(tag)]


# --------------------------------------------------------------------------- pure logic (no root)


def test_plan_moves_bandwidth_from_emulator_to_tbf() -> None:
    cfg = load_config(None, ["robots=3", "aps=2", "links.wireless.bandwidth_kbps=250",
                             "links.wireless.loss.p=0.1", "links.cable.bandwidth_kbps=10000"])
    plan = plan_netns(cfg)
    names = [n.name for n in plan.nodes]
    assert names == ["scanner", "ap-0", "ap-1", "robot-0", "robot-1", "robot-2"]
    rates = {n.name: n.rate_kbit for n in plan.nodes}
    assert rates["robot-2"] == 250 and rates["ap-0"] == 10000 and rates["scanner"] == 10000
    assert plan.kernel_links == {"wireless": 250, "cable": 10000}
    # the children's emulator no longer limits bandwidth but still loses messages
    assert plan.child_config.links["wireless"].bandwidth_kbps == 0
    assert plan.child_config.links["wireless"].loss.p == pytest.approx(0.1)
    assert plan.child_config.zenoh.shared_memory is False
    assert cfg.links["wireless"].bandwidth_kbps == 250  # the caller's config is untouched


def test_edge_plan_puts_each_robot_radio_on_its_home_ap() -> None:
    cfg = load_config(None, ["robots=5", "aps=2", "links.wireless.bandwidth_kbps=250"])
    assert plan_netns(cfg, "star").home is None
    # model transfers on a marked link of their own where the routers are APs (they read the config); the star's
    # `bjot router` does not, so there every role keeps one link
    assert plan_netns(cfg, "edge").child_config.zenoh.bulk_tos == BULK_TOS and cfg.zenoh.bulk_tos == 0
    assert plan_netns(cfg, "star").child_config.zenoh.bulk_tos == 0
    home = plan_netns(cfg, "edge").home
    assert home == {"robot-0": "ap-0", "robot-1": "ap-1", "robot-2": "ap-0", "robot-3": "ap-1", "robot-4": "ap-0"}
    with pytest.raises(NetnsError, match="on the cable"):
        EdgeNetnsTopology(["ap-0", "robot-0", "robot-1"], {"robot-0": "robot-1", "robot-1": "ap-0"})


def test_plan_moves_the_cell_to_the_kernel_and_paces_robots_to_their_share() -> None:
    cfg = load_config(None, ["robots=6", "aps=1", "links.wireless.cell_kbps=1000",
                             "links.wireless.loss.p=0.1"])
    plan = plan_netns(cfg)
    assert plan.cell_kbit == 1000
    child = plan.child_config.links["wireless"]
    assert child.cell_kbps == 0 and child.kernel_kbps == pytest.approx(1000 / 6) and child.loss.p == 0.1
    assert child.kernel_cell_kbps == 1000  # the whole cell, for a robot that sees its own TCP queue
    both = plan_netns(load_config(None, ["robots=4", "aps=2", "links.wireless.cell_kbps=1000",
                                         "links.wireless.bandwidth_kbps=250"]))
    assert both.child_config.links["wireless"].kernel_kbps == 250  # its own radio is slower than its share
    assert both.child_config.links["wireless"].kernel_cell_kbps == 250  # ... and than the cell
    assert plan_netns(load_config(None, ["links.wireless.bandwidth_kbps=250"])).child_config.links[
        "wireless"].kernel_cell_kbps == 0  # private radios: no cell to fill
    with pytest.raises(NetnsError, match="edge topology"):
        plan_netns(cfg, "star")
    with pytest.raises(NetnsError, match=">= 0"):
        EdgeNetnsTopology(["ap-0", "robot-0"], {"robot-0": "ap-0"}, cell_kbit=-1)


def test_cells_section_reads_each_cell_and_its_robots(tmp_path: Path) -> None:
    cfg = load_config(None, ["robots=3", "aps=2", "links.wireless.cell_kbps=800", "mission='c1'",
                             f"output_dir={str(tmp_path)!r}"])
    up0 = SharedBucket(cell_file(cell_dir(cfg.output_dir, cfg.mission), 0, "up", "wireless"), 100_000, 1000)
    up0.consume(3000, 0.0)
    up0.consume(2000, 0.0)
    report = {"processes": [{"role": "robot", "id": r, "app_bytes": {"sent": 100 * (r + 1), "received": 7}}
                            for r in range(3)]}
    section = cells_section(cfg, report)
    assert section is not None and set(section["cells"]) == {"ap-0", "ap-1"}
    ap0 = section["cells"]["ap-0"]
    assert set(ap0["robots"]) == {"robot-0", "robot-2"} and ap0["robots"]["robot-2"]["app_tx_bytes"] == 300
    assert ap0["emulator"]["up"]["bytes"] == 5000 and ap0["emulator"]["up"]["messages"] == 2
    assert ap0["emulator"]["down"] is None and section["cells"]["ap-1"]["emulator"]["up"] is None
    assert cells_section(load_config(None, ["robots=3"]), report) is None  # no cell, no section


def test_link_report_ratios() -> None:
    c = LinkCounters("robot-0", "robot", tx_bytes=10_450, rx_bytes=2_000, tx_packets=9, rx_packets=8,
                     tx_dropped=0, router_tx_dropped=0, up_rate_kbit=250, down_rate_kbit=250)
    rep = link_report({"robot-0": c}, app_tx_bytes={"robot-0": 10_000}, app_rx_bytes={"robot-0": 0})
    link = rep["links"]["robot-0"]
    assert link["tx_wire_over_app"] == pytest.approx(1.045)
    assert link["rx_wire_over_app"] is None and link["app_tx_bytes"] == 10_000
    json.dumps(rep)  # report.json-ready


def test_bad_node_names_rejected() -> None:
    with pytest.raises(NetnsError, match="bad node name"):
        NetnsTopology(["router"])
    with pytest.raises(NetnsError, match="unique"):
        NetnsTopology(["a", "a"])
    with pytest.raises(NetnsError, match="bad node name"):
        NetnsTopology(["has space"])


def test_netns_unavailable_without_root_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    import app.netns as netns_mod

    monkeypatch.setattr(netns_mod.os, "geteuid", lambda: 1000)
    ok, why = netns_available()
    assert not ok and "root" in why
    with pytest.raises(NetnsError, match="root"):
        with run_in_netns(["robot-0"]):
            pass


# --------------------------------------------------------------------------- kernel (root)


@needs_netns
def test_topology_addresses_only_inside_and_teardown_always() -> None:
    host_before = subprocess.run(["ip", "-j", "addr"], capture_output=True, text=True, check=True).stdout
    tag = ""
    sleeper: subprocess.Popen[bytes] | None = None
    with pytest.raises(RuntimeError, match="boom"):
        with run_in_netns([NodeSpec("robot-0", rate_kbit=1000), "ap-0"]) as net:
            tag = net.tag
            assert sorted(_ours(tag)) == sorted([net.router_ns, tag + "robot-0", tag + "ap-0"])
            # the router is reachable from a node, at the one address every node dials
            # (a closed port answers with a reset: reachable; a timeout would mean no route)
            probe = ("import socket, sys\ns = socket.create_connection\ntry: s((sys.argv[1], 9), timeout=2)\n"
                     "except ConnectionRefusedError: print('reachable')")
            out = subprocess.run(net.wrap("ap-0", [sys.executable, "-c", probe, net.router_addr]),
                                 capture_output=True, text=True, timeout=20)
            assert out.stdout.strip() == "reachable", out.stderr
            qdisc = subprocess.run(["tc", "-n", tag + "robot-0", "qdisc", "show", "dev", "eth0"],
                                   capture_output=True, text=True, check=True).stdout
            assert "tbf" in qdisc and "1Mbit" in qdisc
            # nothing was added to the host's own interfaces
            host_now = subprocess.run(["ip", "-j", "addr"], capture_output=True, text=True, check=True).stdout
            assert net.router_addr not in host_now and host_now == host_before
            sleeper = net.popen("robot-0", ["sleep", "60"])
            raise RuntimeError("boom")
    assert tag and _ours(tag) == []
    assert sleeper is not None and sleeper.poll() is not None


@needs_netns
def test_tbf_limits_zenoh_put_stream_to_rate() -> None:
    """A 600 kB put stream (router in one namespace, client in another, BLOCK puts, shared memory off)
    through a 2 Mbit/s tbf link takes bytes/rate within 10 %."""
    result = _load_netns_script().bench(2000.0, 600_000, 16_384)
    print("tbf put stream:", result)
    assert result["received"] == 600_000
    assert abs(result["time_ratio"] - 1) < 0.10, result
    # the veth counts every byte plus Ethernet/IP/TCP/Zenoh framing: a few percent more, not less
    assert 1.0 < result["wire_over_app"] < 1.12, result


@needs_netns
def test_edge_topology_radio_to_its_ap_cable_between_sites() -> None:
    """Edge wiring: a robot reaches its AP over its radio veth and another AP's cable address through its AP's
    site; tbf on both radio ends, on the cable only where a site sends."""
    nodes = [NodeSpec("ap-0", role="ap"), NodeSpec("ap-1", rate_kbit=5000, role="ap"),
             NodeSpec("robot-0", rate_kbit=1000, role="robot")]
    probe = ("import socket, sys\ntry: socket.create_connection((sys.argv[1], 9), timeout=5)\n"
             "except ConnectionRefusedError: print('reachable')")
    with run_in_netns(nodes, home={"robot-0": "ap-1"}) as net:
        assert isinstance(net, EdgeNetnsTopology)
        radio, cable = net.links["robot-0"], net.links["ap-1"]
        assert (radio.kind, radio.peer, radio.far_netns) == ("radio", "ap-1", net.tag + "ap-1")
        assert (cable.kind, cable.peer) == ("cable", "cable")
        assert net.ap_endpoint("robot-0", "ap-1") == f"tcp/{radio.router_addr}:7447"
        assert net.ap_endpoint("robot-0", "ap-0") == f"tcp/{net.links['ap-0'].node_addr}:7447"
        for target in (radio.router_addr, net.links["ap-0"].node_addr):  # its AP, and the other site
            out = subprocess.run(net.wrap("robot-0", [sys.executable, "-c", probe, target]),
                                 capture_output=True, text=True, timeout=20)
            assert out.stdout.strip() == "reachable", (target, out.stderr)

        def qdisc(node: str, dev: str) -> str:
            return subprocess.run(["tc", "-n", net.tag + node, "qdisc", "show", "dev", dev],
                                  capture_output=True, text=True, check=True).stdout

        assert "tbf" in qdisc("robot-0", "eth0") and "tbf" in qdisc("ap-1", radio.router_if)
        assert "tbf" in qdisc("ap-1", "eth0") and "5Mbit" in qdisc("ap-1", "eth0")
        cable_side = subprocess.run(["tc", "-n", net.router_ns, "qdisc", "show", "dev", cable.router_if],
                                    capture_output=True, text=True, check=True).stdout
        assert "tbf" not in cable_side, "a cable byte must be shaped once, where it leaves its site"
        counters = net.counters()
        assert counters["robot-0"].kind == "radio" and counters["robot-0"].tx_bytes > 0
        tag = net.tag
    assert _ours(tag) == []


@needs_netns
def test_a_cell_bridges_its_robots_to_their_ap_through_one_tbf_per_direction() -> None:
    """Cell mode: both robots of AP 0 on one bridge, one tbf each way on the bridge's link to the AP; they
    reach their AP and the other site; the cell's counters are read."""
    nodes = [NodeSpec("ap-0", role="ap"), NodeSpec("ap-1", role="ap"), NodeSpec("robot-0", role="robot"),
             NodeSpec("robot-1", role="robot"), NodeSpec("robot-2", role="robot")]
    home = {"robot-0": "ap-0", "robot-1": "ap-1", "robot-2": "ap-0"}
    probe = ("import socket, sys\ntry: socket.create_connection((sys.argv[1], 9), timeout=5)\n"
             "except ConnectionRefusedError: print('reachable')")
    with run_in_netns(nodes, home=home, cell_kbit=1000) as net:
        assert isinstance(net, EdgeNetnsTopology)
        r0, r2 = net.links["robot-0"], net.links["robot-2"]
        assert r0.router_addr == r2.router_addr and r0.far_netns == r2.far_netns == net.cells["ap-0"]
        assert net.ap_endpoint("robot-2", "ap-0") == f"tcp/{r0.router_addr}:7447"
        for target in (r0.router_addr, net.links["ap-1"].node_addr):
            out = subprocess.run(net.wrap("robot-2", [sys.executable, "-c", probe, target]),
                                 capture_output=True, text=True, timeout=20)
            assert out.stdout.strip() == "reachable", (target, out.stderr)

        def qdisc(ns: str, dev: str) -> str:
            return subprocess.run(["tc", "-n", ns, "qdisc", "show", "dev", dev],
                                  capture_output=True, text=True, check=True).stdout

        assert "tbf" in qdisc(net.cells["ap-0"], "toap") and "1Mbit" in qdisc(net.cells["ap-0"], "toap")
        assert "tbf" in qdisc(net.tag + "ap-0", "wc")
        assert "tbf" not in qdisc(net.cells["ap-0"], r0.router_if), "no private radio rate was asked"
        cells = net.cell_counters()
        assert set(cells) == {"ap-0", "ap-1"} and cells["ap-0"]["robots"] == ["robot-0", "robot-2"]
        assert cells["ap-0"]["up"]["bytes"] > 0
        reader = NetnsCellReader(net.cells)  # the sampler's view of the same counter, off the cell's sysfs
        try:
            sampled = reader()
            assert set(sampled) == {"ap-0", "ap-1"}
            assert cells["ap-0"]["up"]["bytes"] <= sampled["ap-0"] <= net.cell_counters()["ap-0"]["up"]["bytes"]
        finally:
            reader.close()
        tag = net.tag
    assert _ours(tag) == []


_RECEIVE = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], 9999))
s.settimeout(10)
print("ready", flush=True)
order = []
try:
    while len(order) < int(sys.argv[2]):
        order.append(s.recv(2048)[:1].decode())
except socket.timeout:
    pass
print("".join(order), flush=True)
"""
_SEND = """
import socket, sys
bulk, small = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
bulk.setsockopt(socket.IPPROTO_IP, socket.IP_TOS, int(sys.argv[2]))
for _ in range(int(sys.argv[3])):
    bulk.sendto(b"b" * 1400, (sys.argv[1], 9999))
for _ in range(5):
    small.sendto(b"s" * 100, (sys.argv[1], 9999))
"""


@needs_netns
def test_a_cells_queue_holds_marked_bulk_behind_everything_else() -> None:
    """Strict priority inside the cell's tbf (app.netns._strict_priority): 70 marked datagrams (98 KB, 0.8 s of a
    1 Mbit/s cell) queued first, then 5 unmarked ones: the unmarked overtake the queue and arrive while most of the
    bulk still waits; every datagram arrives (the queue holds them all)."""
    nodes = [NodeSpec("ap-0", role="ap"), NodeSpec("robot-0", role="robot")]
    n_bulk = 70
    with run_in_netns(nodes, home={"robot-0": "ap-0"}, cell_kbit=1000) as net:
        assert isinstance(net, EdgeNetnsTopology)
        ap_addr = net.links["robot-0"].router_addr
        rx = net.popen("ap-0", [sys.executable, "-c", _RECEIVE, ap_addr, str(n_bulk + 5)], stdout=subprocess.PIPE,
                       text=True)
        assert rx.stdout is not None and rx.stdout.readline().strip() == "ready"
        subprocess.run(net.wrap("robot-0", [sys.executable, "-c", _SEND, ap_addr, str(BULK_TOS), str(n_bulk)]),
                       check=True, timeout=20)
        order = rx.stdout.readline().strip()
        rx.wait(timeout=20)
        classes = subprocess.run(["tc", "-n", net.cells["ap-0"], "-s", "class", "show", "dev", "toap"],
                                 capture_output=True, text=True, check=True).stdout
    assert sorted(order) == ["b"] * n_bulk + ["s"] * 5, order
    assert order.rindex("s") < 20, f"the small datagrams waited behind the bulk queue: {order}"
    assert "class htb 10:2" in classes and "class htb 10:1" in classes


@needs_netns
@pytest.mark.integration
@pytest.mark.slow
def test_edge_netns_mission_completes_with_radio_and_cable_counters(tmp_path: Path) -> None:
    """`bjot up --netns` (edge): robots' radio veths end in their AP's namespace, APs cabled; veth counters of
    every radio link beside the robot's own counts, and the bytes between AP routers on the cable links."""
    from app.launcher import run_mission_netns

    cfg = load_config(None, ["robots=3", "aps=2", "victims=10", "world.size=24", "seed=3", "timeout_s=600",
                             "join_timeout_s=20", "allocation.algorithm=greedy", "links.wireless.bandwidth_kbps=250"])
    mine = f"{NS_PREFIX}{os.getpid()}-"
    before = set(_ours(mine))
    report = run_mission_netns(cfg, tmp_path / "run", quiet=True, topology="edge")
    assert set(_ours(mine)) <= before, "namespaces left behind"
    ms = report["mission"]
    assert ms["completed"] and ms["robots_out_of_energy"] == 0, (ms, report.get("stop_reason"))
    assert report["topology"] == "edge" and report["netns"]["wiring"] == "edge"
    links = report["netns"]["links"]
    for rid in range(3):
        radio = links[f"robot-{rid}"]
        assert (radio["kind"], radio["peer"], radio["up_rate_kbit"]) == ("radio", f"ap-{rid % 2}", 250)
        assert radio["tx_bytes"] > 0 and radio["rx_bytes"] > 0
        if "app_tx_bytes" in radio:
            assert radio["tx_bytes"] >= radio["app_tx_bytes"], radio
    assert report["netns"]["endpoints"]["robot-1"][0].startswith("tcp/10.213.2.1:")
    for ap in ("ap-0", "ap-1"):  # each AP's router takes the other's share of robot traffic over the cable
        assert links[ap]["kind"] == "cable" and links[ap]["tx_bytes"] > 10_000 and links[ap]["rx_bytes"] > 10_000
    print("edge netns links:", {n: (l["kind"], l["tx_bytes"], l.get("app_tx_bytes")) for n, l in links.items()})


@needs_netns
@pytest.mark.integration
@pytest.mark.slow
def test_netns_mission_completes_and_reports_veth_counters(tmp_path: Path) -> None:
    """`bjot up --netns --topology star`: every role in its own namespace around the router's, wireless shaped
    by tbf, veth counters in report.json."""
    from app.launcher import run_mission_netns

    cfg = load_config(None, ["robots=3", "aps=2", "victims=10", "world.size=24", "seed=3", "timeout_s=600",
                             "join_timeout_s=20", "allocation.algorithm=greedy", "links.wireless.bandwidth_kbps=250"])
    # Only this process's namespaces (bjot<pid>-...): another test run on the host may be making its own now.
    mine = f"{NS_PREFIX}{os.getpid()}-"
    before = set(_ours(mine))
    report = run_mission_netns(cfg, tmp_path / "run", quiet=True, topology="star")
    assert set(_ours(mine)) <= before, "namespaces left behind"
    ms = report["mission"]
    assert ms["completed"] and ms["robots_out_of_energy"] == 0, (ms, report.get("stop_reason"))
    links = report["netns"]["links"]
    assert sorted(links) == ["ap-0", "ap-1", "robot-0", "robot-1", "robot-2", "scanner"]
    for name, link in links.items():
        assert link["tx_bytes"] > 0 and link["rx_bytes"] > 0, name
        # the wire carries at least what the application sent, plus framing, sessions and keep-alives
        assert link["tx_bytes"] >= link.get("app_tx_bytes", 0), (name, link)
    assert links["robot-0"]["up_rate_kbit"] == 250 and links["ap-0"]["up_rate_kbit"] == 0
    assert report["netns"]["kernel_links"] == {"wireless": 250}
    saved = json.loads((tmp_path / "run" / "report.json").read_text())
    assert saved["netns"]["links"]["robot-1"]["tx_bytes"] == links["robot-1"]["tx_bytes"]
    # the children ran with the bandwidth in the kernel, not in their emulator
    children = json.loads((tmp_path / "run" / "config.netns-children.json").read_text())
    assert children["links"]["wireless"]["bandwidth_kbps"] == 0
    # the launcher's preparation: the run folder as output_dir, one clock origin for every child's outages
    assert children["output_dir"] == str((tmp_path / "run").resolve()) and children["clock_origin_unix"]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["links"]["wireless"]["bandwidth_kbps"] == 250
    ratios = {n: (l["tx_bytes"], l.get("app_tx_bytes"), l.get("tx_wire_over_app")) for n, l in links.items()}
    print("veth tx bytes, app tx bytes, ratio per link:", ratios)


@needs_netns
def test_ccq_model_upload_through_tbf_takes_bytes_over_rate() -> None:
    """A real model upload (137k fp32 weights, manifest + 537 CRC'd 1 KiB chunks on the docs/contract.md §3 keys,
    BLOCK puts) through a 2 Mbit/s tbf veth: reassembled, hash-checked, within 10 % of bytes / rate."""
    result = _load_netns_script().model_upload(2000.0, "fp32", 1024)
    print("model upload:", result)
    assert result["complete"], result
    assert result["weight_bytes"] == 137_224 * 4
    assert abs(result["time_ratio"] - 1) < 0.10, result
    assert 1.0 < result["wire_over_app"] < 1.12, result


@needs_netns
@pytest.mark.integration
@pytest.mark.slow
def test_edge_netns_lead_ap_killed_robots_fail_over_across_namespaces(tmp_path: Path) -> None:
    """kill -9 of the lead AP (and the router it hosts) with every role in its own namespace: robots 0 and 2,
    whose radio ends in AP 0's namespace, reach AP 1's router over their second endpoint (through the cable
    namespace), AP 1 takes over, and every victim is rescued exactly once."""
    from app.launcher import run_mission_netns

    cfg = load_config(None, ["robots=3", "aps=2", "victims=12", "world.size=32", "seed=5", "timeout_s=300",
                             "robot.step_delay_s=0.08", "allocation.algorithm=greedy",
                             "robot.pathfinder=astar-replan", "robot_lost_s=20", "ap_lost_s=3"])
    # robot_lost_s well above a failover (~0.05 s here): a robot cut off for longer has its victims re-planned
    # while it keeps working, and both may get there (docs/reliability.md). That is not what this test is about.

    def kill_the_lead(la: Any) -> None:
        assert la.wait_until(lambda: len(la.status) == 3 and all(s.allocation_version >= 1
                                                                 for s in la.status.values()), 120)
        la.kill("ap", 0)

    report = run_mission_netns(cfg, tmp_path / "run", quiet=True, topology="edge", drive=kill_the_lead)
    ms = report["mission"]
    assert ms["completed"] and ms["robots_out_of_energy"] == 0, (ms, report.get("stop_reason"))
    rescued = [v for r in report["robots"] for v in r["rescued"]]
    why = {"rescued": {r["id"]: r["rescued"] for r in report["robots"]}, "failover": report["failover"],
           "plans": [(p["version"], p["algorithm"], p.get("reason"), p.get("sequences")) for p in
                     report["allocation"]["plans"]]}
    assert sorted(rescued) == list(range(12)), f"a victim was rescued twice or not at all: {why}"
    assert any(p["algorithm"] == "regroup" for p in report["allocation"]["plans"]), f"AP 1 did not take over: {why}"
    (failover,) = report["failover"]
    moved = {(m["role"], m["id"]): m["reconnected_s"] for m in failover["failed_over"]}
    print(f"[netns failover] kill -9 ap 0 -> reconnected after (s): {moved}")
    # Which clients record their reconnection depends on when their final report leaves (seen once under a
    # loaded full suite: only the launcher's); the takeover and exactly-once rescues above are the property.
    assert failover["fault"] == "kill ap 0" and moved, failover
    assert all(0 <= t < 60 for t in moved.values()), moved


def test_counter_sampler_and_emulator_cell_reader(tmp_path: Path) -> None:
    cfg = load_config(None, ["robots=2", "aps=1", "links.wireless.cell_kbps=800", "mission='c2'",
                             f"output_dir={str(tmp_path)!r}"])
    read = emulator_cell_reader(cfg)
    assert read is not None and read() == {}  # no robot has sent yet: no file, no sample
    assert emulator_cell_reader(load_config(None, ["robots=2"])) is None
    now = [10.0]
    sampler = CounterSampler(read, period_s=0.05, clock=lambda: now[0])
    cell = SharedBucket(cell_file(cell_dir(cfg.output_dir, cfg.mission), 0, "up", "wireless"), 100_000, 1000)
    sampler.sample()  # the file exists but no message has taken the channel: nothing to read yet
    cell.consume(3000, 0.0)
    sampler.sample()
    cell.consume(2000, 0.0)
    now[0] = 10.5
    sampler.sample()
    assert sampler.samples == {"ap-0": [(10.0, 3000), (10.5, 5000)]}
    names = write_cell_samples(tmp_path, sampler.samples, "emulator")
    assert names == ["ap-0-up-emulator.csv"]
    assert (tmp_path / "cells" / names[0]).read_text() == "t_mono_s,bytes\n10.0000,3000\n10.5000,5000\n"
    cell.close()
    with pytest.raises(ValueError):
        CounterSampler(read, period_s=0)
