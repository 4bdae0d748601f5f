"""What can be checked here of deploy/ without Docker or Kubernetes: every file parses, every command a
container starts is a valid `bjot` command line, every Zenoh config loads, the copies agree."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import zenoh

from app.cli import build_parser
from common.config import load_config

yaml = pytest.importorskip("yaml", reason="PyYAML is in the `test` extra: pip install -e '.[test]'")

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
MISSION = load_config(DEPLOY / "mission.toml")


def _load_generator() -> Any:
    spec = importlib.util.spec_from_file_location("bjot_zenoh_configs", DEPLOY / "zenoh_configs.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def bjot_argv_ok(argv: list[str]) -> None:
    """Parse `argv` with the real `bjot` parser; fail with its message if it would not start."""
    argv = [re.sub(r"\$\(POD_INDEX\)", "0", a) for a in argv]  # Kubernetes expands this from the pod ordinal
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = build_parser().parse_args(argv)
    except SystemExit as e:
        raise AssertionError(f"`bjot {' '.join(argv)}` is not a valid command: {err.getvalue().strip()}") from e
    assert callable(args.func)
    for flag in ("config", "zenoh_config"):  # files the command names must be ones the image or a mount provides
        path = getattr(args, flag, None)
        if path:
            assert path.startswith("/etc/bjot/"), f"{flag} {path} is outside /etc/bjot"


def compose_files() -> list[Path]:
    return sorted(DEPLOY.glob("compose*.yaml"))


def k8s_docs() -> list[tuple[Path, dict[str, Any]]]:
    docs = []
    for path in sorted((DEPLOY / "k8s").glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        docs += [(path, d) for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def containers(doc: dict[str, Any]) -> list[dict[str, Any]]:
    return doc.get("spec", {}).get("template", {}).get("spec", {}).get("containers", [])


# --------------------------------------------------------------------------- compose


def compose_src(volume: str) -> str:
    """A compose volume's host side, with `${VAR:-default}` read as its default (what runs when unset)."""
    return re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", volume).split(":")[0]


def test_compose_has_every_role_and_valid_commands() -> None:
    base = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = base["services"]
    expected = {"router", "scanner", *(f"ap-{i}" for i in range(MISSION.aps)),
                *(f"robot-{i}" for i in range(MISSION.robots)), "collector"}
    assert set(services) == expected
    assert MISSION.robots == 6 and MISSION.aps == 2
    for path in compose_files():
        for name, svc in yaml.safe_load(path.read_text())["services"].items():
            bjot_argv_ok(svc["command"])
            role = svc["command"][0]
            assert {"collector": "collect"}.get(name, name.split("-")[0]) == role, \
                f"{path.name}: service {name} runs {role}"
            if "-" in name and role != "router":  # a site router's id is in its config's name (its own)
                assert svc["command"][svc["command"].index("--id") + 1] == name.split("-")[1]
            elif "-" in name:
                assert svc["command"][-1].endswith(f".router-{name.split('-')[1]}.json5"), svc["command"]
            if role != "router":
                assert "/etc/bjot/mission.toml" in svc["command"]
                assert any(v.endswith(":/etc/bjot/mission.toml:ro") for v in svc.get("volumes", []))
    assert services["router"]["build"]["dockerfile"] == "deploy/Dockerfile"
    for name, svc in services.items():
        if name != "router":
            assert "router" in svc["depends_on"]
            assert "tcp/router:7447" in svc["command"]


def test_compose_mounts_exist() -> None:
    for path in compose_files():
        for svc in yaml.safe_load(path.read_text())["services"].values():
            for vol in svc.get("volumes", []):
                src = compose_src(vol)
                if src.startswith("./") and not src.startswith(("./secrets", "./tls/out", "./runs")):  # deploy time
                    assert (DEPLOY / src).exists(), f"{path.name}: mount source {src} missing"


# --------------------------------------------------------------------------- kubernetes


def test_k8s_manifests_parse_and_start_valid_commands() -> None:
    docs = k8s_docs()
    kinds = {(d["kind"], d["metadata"]["name"]) for _, d in docs}
    assert {("Deployment", "bjot-router"), ("Service", "bjot-router"), ("Deployment", "bjot-scanner"),
            ("StatefulSet", "bjot-ap"), ("StatefulSet", "bjot-robot"), ("ConfigMap", "bjot-mission")} <= kinds
    for path, doc in docs:
        assert doc["apiVersion"] and doc["metadata"]["name"], path
        if doc["kind"] in ("Deployment", "StatefulSet"):
            sel = doc["spec"]["selector"]["matchLabels"]
            labels = doc["spec"]["template"]["metadata"]["labels"]
            assert sel.items() <= labels.items(), f"{path.name}: selector does not match the pod labels"
            for c in containers(doc):
                bjot_argv_ok(c["args"])
                assert c["image"] == "bjot:latest"
        if doc["kind"] == "StatefulSet":
            role = doc["spec"]["template"]["spec"]["containers"][0]["args"][0]
            assert doc["spec"]["replicas"] == {"robot": MISSION.robots, "ap": MISSION.aps}[role]
            c = containers(doc)[0]
            assert c["args"][c["args"].index("--id") + 1] == "$(POD_INDEX)"
            env = {e["name"]: e for e in c["env"]}
            assert env["POD_INDEX"]["valueFrom"]["fieldRef"]["fieldPath"] == \
                "metadata.labels['apps.kubernetes.io/pod-index']"
            assert any(d["kind"] == "Service" and d["metadata"]["name"] == doc["spec"]["serviceName"]
                       for _, d in docs)


def test_k8s_router_service_matches_what_roles_dial() -> None:
    docs = {(d["kind"], d["metadata"]["name"]): d for _, d in k8s_docs()}
    svc = docs[("Service", "bjot-router")]
    assert svc["spec"]["ports"][0]["port"] == 7447
    assert svc["spec"]["selector"].items() <= docs[("Deployment", "bjot-router")]["spec"]["template"]["metadata"][
        "labels"].items()
    for key in (("Deployment", "bjot-scanner"), ("StatefulSet", "bjot-ap"), ("StatefulSet", "bjot-robot")):
        assert "tcp/bjot-router:7447" in containers(docs[key])[0]["args"]


def test_k8s_configmap_is_the_mission_toml() -> None:
    cm = next(d for _, d in k8s_docs() if d["kind"] == "ConfigMap")
    assert tomllib.loads(cm["data"]["mission.toml"]) == tomllib.loads((DEPLOY / "mission.toml").read_text()), \
        "deploy/k8s/configmap.yaml must hold a copy of deploy/mission.toml: copy it over"


def test_kustomizations_name_existing_files_and_valid_commands() -> None:
    base = yaml.safe_load((DEPLOY / "k8s" / "kustomization.yaml").read_text())
    for res in base["resources"]:
        assert (DEPLOY / "k8s" / res).exists(), res
    secure = yaml.safe_load((DEPLOY / "k8s" / "secure" / "kustomization.yaml").read_text())
    for res in secure["resources"]:
        assert (DEPLOY / "k8s" / "secure" / res).exists(), res
    patched = set()
    for patch in secure["patches"]:
        for op in yaml.safe_load(patch["patch"]):
            if op["path"].endswith("/args"):
                bjot_argv_ok(op["value"])
                assert any(a.startswith("tls/") for a in op["value"])
                patched.add(patch["target"]["name"])
            for vol in op["value"] if isinstance(op.get("value"), list) else []:
                if isinstance(vol, dict) and "secret" in vol:
                    assert vol["secret"]["defaultMode"] == 0o440  # 288 in the file: YAML 1.1/1.2 agree
    assert patched == {"bjot-router"}
    pods = secure_k8s_pods()
    assert set(pods) == {"bjot-scanner", *(f"bjot-ap-{i}" for i in range(MISSION.aps)),
                         *(f"bjot-robot-{i}" for i in range(MISSION.robots))}
    for doc in pods.values():
        for c in containers(doc):
            bjot_argv_ok(c["args"])
            assert "tls/bjot-router:7447" in c["args"]


# --------------------------------------------------------------------------- image


def test_dockerfile_copies_every_package_and_runs_bjot() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text()
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["hatch"]["build"]["targets"]["wheel"][
        "packages"]
    for pkg in packages:
        assert re.search(rf"^COPY {pkg} ", text, re.M), f"Dockerfile does not COPY {pkg}"
        assert f"!{pkg}/**" in ignore, f"Dockerfile.dockerignore excludes {pkg}"
    for src in re.findall(r"^COPY (\S+) ", text, re.M):
        assert (ROOT / src).exists(), f"COPY source {src} missing"
    assert 'ENTRYPOINT ["bjot"]' in text and "USER 10001" in text
    assert re.search(r'TORCH_SPEC="torch==2\.13\.0"', text)


def test_shell_scripts_parse() -> None:
    for script in DEPLOY.rglob("*.sh"):
        subprocess.run(["bash", "-n", str(script)], check=True)
        if shutil.which("shellcheck"):
            subprocess.run(["shellcheck", str(script)], check=True)


# --------------------------------------------------------------------------- zenoh configs


def test_every_committed_zenoh_config_loads() -> None:
    files = sorted((DEPLOY / "zenoh").glob("*.json5"))
    assert len(files) >= 7
    for path in files:
        zenoh.Config.from_file(str(path))


def test_committed_zenoh_configs_are_the_generators_output(tmp_path: Path) -> None:
    zc = _load_generator()
    zc.write_committed(tmp_path)
    for path in sorted(tmp_path.glob("*.json5")):
        committed = DEPLOY / "zenoh" / path.name
        assert committed.exists() and committed.read_text() == path.read_text(), \
            f"deploy/zenoh/{path.name} is stale: run `python deploy/zenoh_configs.py`"


@pytest.mark.parametrize("edge", [False, True], ids=["star", "edge"])
def test_generated_secret_configs_load(tmp_path: Path, edge: bool) -> None:
    """`zenoh_configs.py secrets` (`--edge tls/router-{}:7447` for the edge): a config per process (edge: each
    site's router one of its own, each AP a client's), every file private and loadable, every router config one
    the loopback rule accepts. Over TLS every process authenticates with a certificate of its own (mTLS, CN = its
    user, the ACL's subject): no password exists, no users.txt, no router dictionary, so no process holds
    another's secret."""
    from app.zenoh_security import router_is_secured

    zc = _load_generator()
    argv = ["--edge", "tls/router-{}:7447"] if edge else []
    with contextlib.redirect_stdout(io.StringIO()):
        assert zc.main(["secrets", str(tmp_path), "--robots", str(MISSION.robots), "--aps", str(MISSION.aps),
                        *argv]) == 0
    assert not list(tmp_path.glob("*.txt"))  # no password list of any kind
    routers = [f"m1.router-{a}.json5" for a in range(MISSION.aps)] if edge else ["router.json5"]
    users = {p.name.removesuffix(".json5") for p in tmp_path.glob("m1.*.json5")}
    assert len(users) == MISSION.robots + MISSION.aps * (2 if edge else 1) + 2
    assert {f"m1.router-{a}" in users for a in range(MISSION.aps)} == {edge}
    assert all(f"m1.ap-{a}" in users for a in range(MISSION.aps))  # an AP is a client of its own, in both
    for path in sorted(tmp_path.glob("*.json5")):
        assert path.stat().st_mode & 0o077 == 0
        text = path.read_text()
        assert "password" not in text and "dictionary_file" not in text, path.name
        conf = zenoh.Config.from_file(str(path))
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True, path.name
        if path.name in routers:
            section = {k: json.loads(conf.get_json(k)) for k in ("transport", "access_control")}
            assert router_is_secured(section) == (True, ""), path.name
            subjects = json.loads(conf.get_json("access_control/subjects"))
            assert all(not s.get("usernames") and s.get("cert_common_names") for s in subjects), subjects
        else:  # its own certificate and key, the CN its user name
            name = path.name.removesuffix(".json5")
            assert tls["connect_certificate"] == f"/etc/bjot/tls/{name}.pem", name
            assert tls["connect_private_key"] == f"/etc/bjot/tls/{name}.key", name
    if edge:  # site 1's router dials site 0's with its own certificate; robot 1 and AP 1 dial site 1 first
        site1 = zenoh.Config.from_file(str(tmp_path / "m1.router-1.json5"))
        assert json.loads(site1.get_json("connect/endpoints")) == ["tls/router-0:7447"]
        assert json.loads(site1.get_json("transport/link/tls/connect_certificate")) == \
            "/etc/bjot/tls/m1.router-1.pem"
        for client in ("m1.robot-1", "m1.ap-1"):
            conf = zenoh.Config.from_file(str(tmp_path / f"{client}.json5"))
            assert json.loads(conf.get_json("connect/endpoints")) == ["tls/router-1:7447", "tls/router-0:7447"]
            assert json.loads(conf.get_json("mode")) == "client", client


def test_compose_secure_names_generated_files() -> None:
    zc = _load_generator()
    names = {f"{u.name}.json5" for u in zc.mission_users(MISSION.mission, MISSION.robots, MISSION.aps)}
    names.add("router.json5")
    sec = yaml.safe_load((DEPLOY / "compose.secure.yaml").read_text())
    used = {Path(a).name for svc in sec["services"].values() for a in svc["command"] if "/etc/bjot/secrets/" in a}
    assert used <= names and len(used) == 1 + 1 + MISSION.aps + MISSION.robots + 1  # + the collector's


# --------------------------------------------------------------------------- least privilege (issue 15)


def secure_k8s_pods() -> dict[str, dict[str, Any]]:
    docs = yaml.safe_load_all((DEPLOY / "k8s" / "secure" / "roles.yaml").read_text())
    return {d["metadata"]["name"]: d for d in docs if d and d["kind"] == "Deployment"}


def compose_secret_files(*names: str) -> dict[str, set[str]]:
    """Service -> every secret file (below tls/ or secrets/) its container can read, from the compose files
    `names` (a stack and its overlay)."""
    out: dict[str, set[str]] = {}
    for path in (DEPLOY / n for n in names):
        for name, svc in yaml.safe_load(path.read_text())["services"].items():
            for vol in svc.get("volumes", []):
                src = vol.split(":")[0]
                if src.startswith(("./tls", "./secrets")):
                    out.setdefault(name, set()).add(src)
    return out


def pod_secret_files(spec: dict[str, Any]) -> set[str]:
    """(Secret, key or '*' for all of it) of every Secret a pod spec mounts, projected volumes included."""
    mounted = {m["name"] for c in spec["containers"] for m in c["volumeMounts"]}
    out: set[str] = set()
    for v in spec["volumes"]:
        if v["name"] not in mounted:
            continue
        if "projected" in v:
            sources = [x["secret"] for x in v["projected"]["sources"]]
        elif "secret" in v:
            sec = v["secret"]
            sources = [{"name": sec["secretName"], **({"items": sec["items"]} if "items" in sec else {})}]
        else:
            sources = []
        for sec in sources:
            out |= {f"{sec['name']}/{i['key']}" for i in sec["items"]} if "items" in sec else {f"{sec['name']}/*"}
    return out


def k8s_secret_files() -> dict[str, set[str]]:
    """Pod -> (Secret, key or '*' for all of it) it mounts, in the secured overlay (router from the patch)."""
    out: dict[str, set[str]] = {}
    for name, doc in secure_k8s_pods().items():
        out[name] = pod_secret_files(doc["spec"]["template"]["spec"])
    secure = yaml.safe_load((DEPLOY / "k8s" / "secure" / "kustomization.yaml").read_text())
    ops = [op for p in secure["patches"] for op in yaml.safe_load(p["patch"])]
    volumes = {v["name"]: v for op in ops if op["path"].endswith("/volumes") for v in op["value"]}
    mounts = [m for op in ops if op["path"].endswith("/volumeMounts") for m in op["value"]]
    router = set()
    for m in mounts:
        sec = volumes[m["name"]]["secret"]
        items = {i["path"]: i["key"] for i in sec.get("items", [])}
        key = items.get(m["subPath"], m["subPath"]) if "subPath" in m else "*"
        router.add(f"{sec['secretName']}/{key}")
    out["bjot-router"] = router
    return out


def _own(name: str) -> set[str]:
    """What one process mounts in the secured compose files: the CA certificate, its own certificate and key
    (mTLS) and its own config."""
    return {"./tls/out/ca.pem", f"./tls/out/{name}.pem", f"./tls/out/{name}.key", f"./secrets/{name}.json5"}


def test_each_compose_service_mounts_only_its_own_secrets() -> None:
    zc = _load_generator()
    files = compose_secret_files("compose.yaml", "compose.secure.yaml")
    assert files["router"] == {"./tls/out/ca.pem", "./tls/out/router.pem", "./tls/out/router.key",
                               "./secrets/router.json5"}
    for name, user in [(n, u) for n, u in zc._role_users(MISSION.mission, MISSION.robots, MISSION.aps)]:
        assert files[name] == _own(user.name), name
    assert files["collector"] == _own("m1.launcher")  # the launcher user's
    assert not any("ca.key" in f or f in ("./tls/out", "./secrets") for fs in files.values() for f in fs)


def test_each_compose_edge_service_mounts_only_its_own_secrets() -> None:
    """The secured edge: each site's router is a service of its own and mounts its router certificate and key
    (naming that site alone) and its config; an AP, a robot or the scanner the CA certificate, its own
    certificate and key and its own config: no AP holds a router's key. No password list anywhere."""
    files = compose_secret_files("compose.edge.yaml", "compose.edge.secure.yaml")
    assert set(files) == {"scanner", *(f"ap-{a}" for a in range(MISSION.aps)),
                          *(f"router-{a}" for a in range(MISSION.aps)),
                          *(f"robot-{i}" for i in range(MISSION.robots)), "collector"}
    assert files["collector"] == _own("m1.launcher")
    for a in range(MISSION.aps):
        assert files[f"router-{a}"] == _own(f"m1.router-{a}")
        assert files[f"ap-{a}"] == _own(f"m1.ap-{a}")
    assert files["robot-3"] == _own("m1.robot-3")
    assert files["scanner"] == _own("m1.scanner")
    assert not any("ca.key" in f or f in ("./tls/out", "./secrets") for fs in files.values() for f in fs)


def test_each_k8s_pod_mounts_only_its_own_secrets() -> None:
    files = k8s_secret_files()
    assert files["bjot-router"] == {"bjot-ca/ca.pem", "bjot-router/router.pem", "bjot-router/router.key",
                                    "bjot-router/router.json5"}
    for pod, user in (("bjot-robot-3", "m1.robot-3"), ("bjot-ap-1", "m1.ap-1"), ("bjot-scanner", "m1.scanner")):
        assert files[pod] == {"bjot-ca/*", *(f"bjot-user-{user}/{user}.{ext}" for ext in ("pem", "key", "json5"))}
    # what goes into each Secret (the kustomization's kubectl commands): bjot-ca only the CA certificate
    text = (DEPLOY / "k8s" / "secure" / "kustomization.yaml").read_text()
    assert "create secret generic bjot-ca --from-file=deploy/tls/out/ca.pem\n" in text
    assert "ca.key" not in text


def test_generated_deploy_files_are_the_generators_output(tmp_path: Path) -> None:
    zc = _load_generator()
    (tmp_path / "k8s" / "secure").mkdir(parents=True)
    paths = zc.write_deploy(tmp_path, MISSION.mission, MISSION.robots, MISSION.aps)
    assert {tmp_path / "compose.edge.secure.yaml", tmp_path / "k8s" / "edge-secure" / "roles.yaml"} <= set(paths)
    for path in paths:
        committed = DEPLOY / path.relative_to(tmp_path)
        assert committed.read_text() == path.read_text(), f"{committed} is stale: run `python deploy/zenoh_configs.py`"


def test_plain_deployments_expose_the_router_to_no_one_outside() -> None:
    base = yaml.safe_load((DEPLOY / "compose.yaml").read_text())["services"]["router"]
    assert "--insecure" in base["command"]  # plain TCP beyond loopback only when stated
    edge = yaml.safe_load((DEPLOY / "compose.edge.yaml").read_text())["services"]
    assert all("--insecure" in edge[f"ap-{a}"]["command"] for a in range(MISSION.aps))  # each AP's router, too
    for path in compose_files():  # no published port on all interfaces
        for name, svc in yaml.safe_load(path.read_text())["services"].items():
            assert all(str(p).startswith("127.0.0.1:") for p in svc.get("ports", [])), (path.name, name)
    policies = {d["metadata"]["name"]: d for _, d in k8s_docs() if d["kind"] == "NetworkPolicy"}
    servers = policies["bjot-zenoh-servers"]["spec"]  # the router, or an AP hosting its site's router (edge)
    assert servers["podSelector"]["matchExpressions"][1]["values"] == ["router", "ap"]
    only_bjot = [{"podSelector": {"matchLabels": {"app.kubernetes.io/name": "bjot"}}}]
    assert servers["ingress"] == [{"from": only_bjot, "ports": [{"protocol": "TCP", "port": 7447}]}]
    roles = policies["bjot-roles"]["spec"]
    assert roles["ingress"] == [] and set(roles["policyTypes"]) == {"Ingress", "Egress"}
    assert roles["egress"][0]["ports"] == [{"protocol": "TCP", "port": 7447}]  # Zenoh only, and DNS


# --------------------------------------------------------------------------- the edge topology


def _edge_opts(argv: list[str], pod_index: int | None = None) -> tuple[str, int, Any]:
    """(role, id, ZenohOptions) a container's `bjot` command line starts with, mission file from deploy/."""
    from app.cli import mission_config, role_options

    argv = [str(pod_index) if a == "$(POD_INDEX)" else a for a in argv]
    argv = [str(DEPLOY / "mission.toml") if a == "/etc/bjot/mission.toml" else a for a in argv]
    args = build_parser().parse_args(argv)
    role, pid = argv[0], int(args.id) if hasattr(args, "id") else 0
    return role, pid, role_options(args, mission_config(args), role, pid)


def _assert_follows_the_edge_rule(role: str, pid: int, opts: Any, ap_endpoint: str) -> None:
    from app.topology import edge_dial

    assert opts.connect == [ap_endpoint.format(a) for a in edge_dial(role, pid, MISSION.aps)], (role, pid)
    if role == "ap":
        proto = ap_endpoint.split("/", 1)[0]
        assert opts.mode == "router" and opts.listen == [f"{proto}/0.0.0.0:7447"], (role, pid, opts)
    else:
        assert opts.mode == "client" and not opts.listen, (role, pid, opts)


def _assert_collector_dials_every_ap(svc: dict[str, Any], ap_endpoint: str) -> None:
    """The collector (`bjot collect`, not a role of the edge rule) dials every AP's router, writes into /runs."""
    argv = [str(DEPLOY / "mission.toml") if a == "/etc/bjot/mission.toml" else a for a in svc["command"]]
    args = build_parser().parse_args(argv)
    assert args.connect == [ap_endpoint.format(a) for a in range(MISSION.aps)]
    assert args.run_dir == "/runs" and args.no_live and args.no_view
    assert any(v.endswith(":/runs") for v in svc["volumes"])


def test_compose_edge_has_a_router_in_every_ap_and_no_central_one() -> None:
    services = yaml.safe_load((DEPLOY / "compose.edge.yaml").read_text())["services"]
    assert set(services) == {"scanner", *(f"ap-{i}" for i in range(MISSION.aps)),
                             *(f"robot-{i}" for i in range(MISSION.robots)), "collector"}
    _assert_collector_dials_every_ap(services.pop("collector"), "tcp/ap-{}:7447")
    for name, svc in services.items():
        role, pid, opts = _edge_opts(svc["command"])
        _assert_follows_the_edge_rule(role, pid, opts, "tcp/ap-{}:7447")
        if role == "ap":
            assert "7447" in " ".join(svc["healthcheck"]["test"])
        else:  # clients start once every AP's router listens
            assert set(svc["depends_on"]) == {f"ap-{a}" for a in range(MISSION.aps)}, name
    # robot 1's radio is AP 1's; when AP 1 dies it fails over to AP 0's router
    assert _edge_opts(services["robot-1"]["command"])[2].connect == ["tcp/ap-1:7447", "tcp/ap-0:7447"]


def _assert_site_router(argv: list[str], a: int, pattern: str) -> None:
    """Site a's router of the secured edge: `bjot router` with its own config, which listens on TLS with mTLS
    and the ACL (the loopback guard passes it) and dials the site routers below it with site a's certificate."""
    from app.zenoh_security import router_is_secured

    bjot_argv_ok(argv)
    assert argv == ["router", "--config", f"/etc/bjot/secrets/m1.router-{a}.json5"], argv
    import tempfile

    zc = _load_generator()
    with tempfile.TemporaryDirectory() as tmp:
        zc.write_secrets(Path(tmp), MISSION.mission, MISSION.robots, MISSION.aps,
                         connect=[pattern.format(b) for b in range(MISSION.aps)], topology="edge")
        conf = zenoh.Config.from_file(str(Path(tmp) / f"m1.router-{a}.json5"))
    section = {k: json.loads(conf.get_json(k)) for k in ("transport", "access_control")}
    assert router_is_secured(section) == (True, "") and json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(conf.get_json("connect/endpoints")) == [pattern.format(b) for b in range(a)]
    assert json.loads(conf.get_json("transport/link/tls/listen_certificate")) == f"/etc/bjot/tls/m1.router-{a}.pem"


def _assert_ap_is_its_sites_client(opts: Any, a: int, pattern: str) -> None:
    """AP a of the secured edge: a client (it listens on nothing) of its own site's router first, then the rest
    in ring order, with its own AP credentials."""
    from app.topology import ap_client_dial

    assert opts.mode == "client" and not opts.listen, opts
    assert opts.connect == [pattern.format(b) for b in ap_client_dial(a, MISSION.aps)], opts.connect
    assert opts.config_file == f"/etc/bjot/secrets/m1.ap-{a}.json5"


def test_compose_edge_secure_overlay_runs_every_role_secured_by_the_edge_rule() -> None:
    """The secured edge overlay: each site's router a service of its own (`bjot router`, its own config), every AP
    a client of its site's router (no AP listens, none holds a router's config), every other service dials the
    site routers by the edge rule over TLS with its own generated config; nothing carries --insecure."""
    from app.zenoh_security import User

    services = yaml.safe_load((DEPLOY / "compose.edge.secure.yaml").read_text())["services"]
    base = yaml.safe_load((DEPLOY / "compose.edge.yaml").read_text())["services"]
    assert set(services) == set(base) | {f"router-{a}" for a in range(MISSION.aps)}
    collector = services.pop("collector")
    _assert_collector_dials_every_ap(collector, "tls/router-{}:7447")
    assert collector["command"][collector["command"].index("--zenoh-config") + 1] == \
        "/etc/bjot/secrets/m1.launcher.json5"
    for a in range(MISSION.aps):
        router = services.pop(f"router-{a}")
        _assert_site_router(router["command"], a, "tls/router-{}:7447")
        assert "7447" in " ".join(router["healthcheck"]["test"]) and "ports" not in router
    for name, svc in services.items():
        assert "--insecure" not in svc["command"], name
        role, pid, opts = _edge_opts(svc["command"])
        if role == "ap":
            _assert_ap_is_its_sites_client(opts, pid, "tls/router-{}:7447")
            # healthy once its site's router answers (the base's healthcheck dials BJOT_ZENOH_HOST), after it
            assert svc["environment"] == {"BJOT_ZENOH_HOST": f"router-{pid}"}
            assert "BJOT_ZENOH_HOST" in " ".join(base[name]["healthcheck"]["test"])
            assert svc["depends_on"] == {f"router-{pid}": {"condition": "service_healthy"}}
            continue
        _assert_follows_the_edge_rule(role, pid, opts, "tls/router-{}:7447")
        user = User(MISSION.mission, role, None if role == "scanner" else pid)
        assert opts.config_file == f"/etc/bjot/secrets/{user.name}.json5", name


def test_k8s_edge_secure_overlay_runs_every_role_secured_and_mounts_only_its_own_secrets() -> None:
    """deploy/k8s/edge-secure: a Deployment and a Service per site router (`bjot-router-<a>`, TLS, its own
    router config), a Deployment per AP (its site router's client), robot and the scanner; every pod follows the
    edge rule over TLS with its own config and mounts the CA certificate and its own Secret only (no password,
    no Secret shared by two processes, no AP holding a router's key)."""
    from app.zenoh_security import User

    folder = DEPLOY / "k8s" / "edge-secure"
    overlay = yaml.safe_load((folder / "kustomization.yaml").read_text())
    assert all((folder / res).exists() for res in overlay["resources"])
    assert "../router.yaml" not in overlay["resources"] and "ca.key" not in (folder / "kustomization.yaml").read_text()
    docs = {(d["kind"], d["metadata"]["name"]): d for d in yaml.safe_load_all((folder / "roles.yaml").read_text())
            if d}
    pods = {name: d for (kind, name), d in docs.items() if kind == "Deployment"}
    assert set(pods) == {"bjot-scanner", *(f"bjot-ap-{a}" for a in range(MISSION.aps)),
                         *(f"bjot-router-{a}" for a in range(MISSION.aps)),
                         *(f"bjot-robot-{i}" for i in range(MISSION.robots))}
    assert {name for kind, name in docs if kind == "Service"} == {f"bjot-router-{a}" for a in range(MISSION.aps)}
    pattern = "tls/bjot-router-{}:7447"
    for name, doc in pods.items():
        spec = doc["spec"]["template"]["spec"]
        (c,) = spec["containers"]
        assert "--insecure" not in c["args"], name
        role = doc["metadata"]["labels"]["app.kubernetes.io/component"]
        if role == "router":
            a = int(doc["metadata"]["labels"]["bjot/id"])
            _assert_site_router(c["args"], a, pattern)
            user = User(MISSION.mission, "router", a)
            svc = docs[("Service", name)]  # what the others dial: bjot-router-<a>, on the pod's 7447
            assert svc["spec"]["ports"][0]["port"] == 7447 and c["readinessProbe"]["tcpSocket"]["port"] == 7447
            assert svc["spec"]["selector"].items() <= doc["spec"]["template"]["metadata"]["labels"].items()
        else:
            bjot_argv_ok(c["args"])
            role, pid, opts = _edge_opts(c["args"])
            if role == "ap":
                _assert_ap_is_its_sites_client(opts, pid, pattern)
            else:
                _assert_follows_the_edge_rule(role, pid, opts, pattern)
            user = User(MISSION.mission, role, None if role == "scanner" else pid)
            assert opts.config_file == f"/etc/bjot/secrets/{user.name}.json5", name
        # its own certificate, key and config, from its own Secret
        own = {"bjot-ca/*", *(f"bjot-user-{user.name}/{user.name}.{ext}" for ext in ("pem", "key", "json5"))}
        assert pod_secret_files(spec) == own, name


def test_k8s_edge_overlay_drops_the_router_and_follows_the_edge_rule() -> None:
    overlay = yaml.safe_load((DEPLOY / "k8s" / "edge" / "kustomization.yaml").read_text())
    assert overlay["resources"] == ["../"]
    deleted, patched = set(), {}
    for patch in overlay["patches"]:
        body = yaml.safe_load(patch["patch"])
        if isinstance(body, dict):
            assert body["$patch"] == "delete"
            deleted.add((body["kind"], body["metadata"]["name"]))
            continue
        for op in body:
            if op["path"].endswith("/args"):
                patched[patch["target"]["name"]] = op["value"]
    assert deleted == {("Deployment", "bjot-router"), ("Service", "bjot-router")}
    assert set(patched) == {"bjot-scanner", "bjot-ap", "bjot-robot"}
    assert "--insecure" in patched["bjot-ap"]  # plain TCP beyond loopback (bjot pods only) when stated
    replicas = {"bjot-ap": MISSION.aps, "bjot-robot": MISSION.robots, "bjot-scanner": 1}
    for name, argv in patched.items():
        bjot_argv_ok(argv)
        for index in range(replicas[name]):
            role, pid, opts = _edge_opts(argv, index)
            _assert_follows_the_edge_rule(role, pid, opts, "tcp/bjot-ap-{}.bjot-ap:7447")
