#!/usr/bin/env bash
# One whole mission with every role in its own container, from the repository's compose files, end to end:
# start the Zenoh servers (the router, or every AP's router for --edge), wait until they listen, start the
# scanner, the robots and the collector, wait for the collector (it stops the mission when the lead AP
# declares it complete), stop every container with SIGTERM, print where the run folder is.
#
#   deploy/container_mission.sh [--edge] [--secure] [--mission FILE] [--runs DIR] [--timeout S]
#                               [--kill SERVICE@SECONDS]... [--shape-kbit RATE] [--outsider]
#                               [--stop-at SECONDS] [--keep]
#
#   --edge            deploy/compose.edge.yaml (every AP hosts its router; with --secure each site's router is a
#                     container of its own, router-<a>, and each AP its client); default deploy/compose.yaml (star)
#   --secure          add the secured overlay: certificates (deploy/tls/out) and per-user credentials
#                     (deploy/secrets) are made first; every container mounts only its own
#   --mission FILE    the mission (default deploy/mission.toml); robots <= 6 and aps == 2, as the compose files
#                     have services for (the robots above the mission's count are not started)
#   --runs DIR        the run folder on this host, mounted at /runs in the collector
#                     (default deploy/runs/<UTC time>-<star|edge>[-secure])
#   --kill SVC@S      `podman kill` (SIGKILL) service SVC S seconds after the roles started (repeatable)
#   --shape-kbit R    tc tbf at R kbit/s on every robot's container interface, both directions (root;
#                     deploy/container_radio.py), and the veth counters beside the application's in
#                     RUNS/radio.json
#   --outsider        (with --secure) an outsider container on the mission's network, with the CA certificate
#                     and no credentials, tries for a session (deploy/outsider.py): RUNS/containers/outsider.jsonl;
#                     the control (the scanner's credentials) must get one: member.jsonl
#   --stop-at S       `podman stop` (SIGTERM, then SIGKILL after the service's stop_grace_period) of every
#                     container S seconds after the roles started, in compose's order: the roles at once,
#                     then the collector, then the servers; RUNS/containers/stop.txt has each one's exit
#                     code, seconds to exit and grace period
#   --keep            leave the containers (stopped) and the network for inspection; default: removed
# Needs podman and podman-compose (pip install podman-compose, or apt-get install podman-compose), and the
# image (deploy/build_image.sh). Exit status: 0 when report.json says the mission completed, 1 when it did not,
# 2 on a usage or setup error.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
EDGE=0
SECURE=0
MISSION="$HERE/mission.toml"
RUNS=""
TIMEOUT=""
KEEP=0
SHAPE=""
KILLS=()
OUTSIDER=0
STOP_AT=""
IMAGE=localhost/bjot:latest

die() { echo "container_mission.sh: $*" >&2; exit 2; }
trap 'echo "container_mission.sh: line $LINENO failed: $BASH_COMMAND" >&2' ERR
say() { echo "container_mission.sh: $*" >&2; }

while [ $# -gt 0 ]; do
    case "$1" in
        --edge) EDGE=1; shift ;;
        --secure) SECURE=1; shift ;;
        --mission) MISSION=$(realpath "${2:?--mission needs a file}"); shift 2 ;;
        --runs) RUNS=${2:?--runs needs a folder}; shift 2 ;;
        --timeout) TIMEOUT=${2:?--timeout needs seconds}; shift 2 ;;
        --kill) KILLS+=("${2:?--kill needs SERVICE@SECONDS}"); shift 2 ;;
        --shape-kbit) SHAPE=${2:?--shape-kbit needs a rate}; shift 2 ;;
        --keep) KEEP=1; shift ;;
        --outsider) OUTSIDER=1; shift ;;
        --stop-at) STOP_AT=${2:?--stop-at needs seconds}; shift 2 ;;
        -h|--help) sed -n '2,32p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown argument '$1' (see --help)" ;;
    esac
done

command -v podman >/dev/null 2>&1 || die "podman is not installed: apt-get install -y podman runc (as root)"
if command -v podman-compose >/dev/null 2>&1; then
    COMPOSE=(podman-compose)
else
    die "podman-compose is not installed: pip install podman-compose (or apt-get install -y podman-compose)"
fi
podman image exists "$IMAGE" || die "no image $IMAGE: build it with deploy/build_image.sh"
[ -f "$MISSION" ] || die "mission file $MISSION does not exist"
for k in "${KILLS[@]}"; do
    [[ "$k" =~ ^[a-z0-9-]+@[0-9]+(\.[0-9]+)?$ ]] || die "--kill $k: expected SERVICE@SECONDS, e.g. robot-1@20"
done
[ -z "$STOP_AT" ] || [[ "$STOP_AT" =~ ^[0-9]+(\.[0-9]+)?$ ]] || die "--stop-at $STOP_AT: expected seconds"
[ "$OUTSIDER" = 0 ] || [ "$SECURE" = 1 ] || die "--outsider needs --secure (a plain router lets anyone in)"
if [ -n "$SHAPE" ]; then
    [[ "$SHAPE" =~ ^[0-9]+(\.[0-9]+)?$ ]] || die "--shape-kbit $SHAPE: expected a rate in kbit/s"
    [ "$(id -u)" = 0 ] || die "--shape-kbit needs root (tc in the containers' network namespaces)"
fi

# The mission's size, read with the image's own config loader: what every container will read.
read -r ROBOTS APS MID TIMEOUT_S < <(podman run --rm --network=none -v "$MISSION:/m.toml:ro" --entrypoint python \
    "$IMAGE" -c 'from common.config import load_config; c = load_config("/m.toml")
print(c.robots, c.aps, c.mission, c.timeout_s)') || die "mission file $MISSION does not load (above)"
[ "$APS" = 2 ] || die "the compose files have 2 APs; $MISSION has aps = $APS"
[ "$ROBOTS" -ge 1 ] && [ "$ROBOTS" -le 6 ] || die "the compose files have robots 0-5; $MISSION has robots = $ROBOTS"
[ -n "$TIMEOUT" ] || TIMEOUT=$(python3 -c "print(int(float('$TIMEOUT_S')) + 120)")

STACK=star; FILES=(-f "$HERE/compose.yaml")
[ "$EDGE" = 0 ] || { STACK=edge; FILES=(-f "$HERE/compose.edge.yaml"); }
if [ "$SECURE" = 1 ]; then
    if [ "$EDGE" = 1 ]; then FILES+=(-f "$HERE/compose.edge.secure.yaml"); else FILES+=(-f "$HERE/compose.secure.yaml"); fi
    STACK="$STACK-secure"
fi
[ -n "$RUNS" ] || RUNS="$HERE/runs/$(date -u +%Y%m%d-%H%M%S)-$STACK"
mkdir -p "$RUNS"
RUNS=$(realpath "$RUNS")
[ -z "$(ls -A "$RUNS")" ] || die "run folder $RUNS is not empty"


# Containers run as uid 10001 (the image's user). As root, hand it the run folder and (secured) the secret
# files; as another user, run them as you (the overlays read BJOT_UID/BJOT_GID).
if [ "$(id -u)" = 0 ]; then
    export BJOT_UID=10001 BJOT_GID=10001
else
    export BJOT_UID BJOT_GID
    BJOT_UID=$(id -u); BJOT_GID=$(id -g)
fi
chown "$BJOT_UID:$BJOT_GID" "$RUNS" 2>/dev/null || chmod 777 "$RUNS"

if [ "$SECURE" = 1 ]; then
    # One router certificate for every name a client dials (the star's router, every AP of the edge);
    # fresh credentials for this run, made by the image's own generator.
    SANS="DNS:localhost,IP:127.0.0.1,DNS:router,DNS:bjot-router$(for a in $(seq 0 $((APS - 1))); do printf ',DNS:ap-%s' "$a"; done)"
    # mTLS: a client certificate per process (CN = its user), APs included, and in the edge one per site router
    # naming that site alone; made afresh each run (the CA in tls/ca is reused)
    CERTS=("$MID.scanner" "$MID.launcher")
    for i in $(seq 0 5); do CERTS+=("$MID.robot-$i"); done
    for a in $(seq 0 $((APS - 1))); do CERTS+=("$MID.ap-$a"); done
    AP_CERTS=""
    if [ "$EDGE" = 1 ]; then for a in $(seq 0 $((APS - 1))); do AP_CERTS+="$MID.router-$a=DNS:router-$a "; done; fi
    ROUTER_SANS=$SANS AP_ROUTERS="$AP_CERTS" "$HERE/tls/make_certs.sh" "$HERE/tls/out" "${CERTS[@]}" >/dev/null
    EDGE_ARGS=()
    [ "$EDGE" = 0 ] || EDGE_ARGS=(--edge 'tls/router-{}:7447')
    rm -rf "$HERE/secrets"
    mkdir -p "$HERE/secrets"
    podman run --rm --network=none --user 0 -v "$HERE:/deploy" --entrypoint python "$IMAGE" \
        /deploy/zenoh_configs.py secrets /deploy/secrets --mission "$MID" --robots 6 --aps "$APS" "${EDGE_ARGS[@]}" \
        >/dev/null
    chown -R "$BJOT_UID:$BJOT_GID" "$HERE/secrets" "$HERE/tls/out"
fi

export BJOT_MISSION="$MISSION" BJOT_RUNS="$RUNS"
mkdir -p "$RUNS/containers"
COMPOSE_LOG="$RUNS/containers/compose.log"  # podman-compose's and podman's chatter (no systemd here: healthchecks)
compose() { "${COMPOSE[@]}" "${FILES[@]}" "$@" 2>>"$COMPOSE_LOG"; }
PROJECT=$(compose config | awk '/^name:/ && !n {print $2; n = 1}') || true
[ -n "$PROJECT" ] || die "podman-compose cannot read ${FILES[*]}"
container() { echo "${PROJECT}_$1_1"; }  # podman-compose's container name for a service

# The Zenoh servers: the star's router; the plain edge's APs (each hosts its router); the secured edge's site
# routers (router-<a>, each AP then a client of its own)
SERVER=ap
[ "$SECURE" = 0 ] || SERVER=router
if [ "$EDGE" = 1 ]; then SERVERS=(); for a in $(seq 0 $((APS - 1))); do SERVERS+=("$SERVER-$a"); done
else SERVERS=(router); fi
CLIENTS=()
[ "$EDGE" = 1 ] && [ "$SECURE" = 0 ] || for a in $(seq 0 $((APS - 1))); do CLIENTS+=("ap-$a"); done
CLIENTS+=(scanner)
for i in $(seq 0 $((ROBOTS - 1))); do CLIENTS+=("robot-$i"); done
CLIENTS+=(collector)

cleanup() {
    [ "$KEEP" = 1 ] && { say "containers kept: ${COMPOSE[*]} ${FILES[*]} down"; return; }
    compose down -t 30 >/dev/null 2>&1 || true
}
trap cleanup EXIT
compose down -t 5 >/dev/null 2>&1 || true  # a previous run's leftovers

T0=$(date +%s.%N)
# podman < 4.6 cannot wait for `condition: service_healthy` (podman-compose ignores it): wait here instead.
compose up -d --no-deps "${SERVERS[@]}" >>"$COMPOSE_LOG"
for s in "${SERVERS[@]}"; do
    for _ in $(seq 1 120); do
        podman healthcheck run "$(container "$s")" >/dev/null 2>&1 && break
        [ "$(podman inspect -f '{{.State.Running}}' "$(container "$s")" 2>/dev/null)" = true ] || {
            podman logs "$(container "$s")" 2>&1 | tail -5 >&2; die "$s exited before it listened"; }
        sleep 0.5
    done
done
T_SERVERS=$(date +%s.%N)
OUTSIDER_S=0
if [ "$OUTSIDER" = 1 ]; then
    # An outsider container on the mission's network, with the CA certificate (public) and no credentials:
    # it must get no session; the control, with the scanner's own config, must get one. Before the roles
    # start: the servers listen until the mission's end, which a short mission reaches in seconds.
    if [ "$EDGE" = 1 ]; then HOSTS=(); for a in $(seq 0 $((APS - 1))); do HOSTS+=(--host "$SERVER-$a"); done
    else HOSTS=(--host router); fi
    NET=$(podman inspect -f '{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}' "$(container "${SERVERS[0]}")" | awk '{print $1}')
    set +e
    podman run --rm --network "$NET" -v "$HERE/outsider.py:/outsider.py:ro" -v "$HERE/tls/out/ca.pem:/ca.pem:ro" \
        --entrypoint python "$IMAGE" /outsider.py "${HOSTS[@]}" --ca /ca.pem --seconds 2 > "$RUNS/containers/outsider.jsonl"
    OUT_RC=$?
    podman run --rm --network "$NET" --user "$BJOT_UID:$BJOT_GID" -v "$HERE/outsider.py:/outsider.py:ro" \
        -v "$HERE/tls/out/ca.pem:/etc/bjot/tls/ca.pem:ro" -v "$HERE/secrets/$MID.scanner.json5:/member.json5:ro" \
        -v "$HERE/tls/out/$MID.scanner.pem:/etc/bjot/tls/$MID.scanner.pem:ro" \
        -v "$HERE/tls/out/$MID.scanner.key:/etc/bjot/tls/$MID.scanner.key:ro" \
        --entrypoint python "$IMAGE" /outsider.py "${HOSTS[@]}" --ca /etc/bjot/tls/ca.pem --config /member.json5 \
        --expect-session --seconds 1 > "$RUNS/containers/member.jsonl"
    MEMBER_RC=$?
    set -e
    OUTSIDER_S=$(python3 -c "print(f'{$(date +%s.%N) - $T_SERVERS:.2f}')")  # not counted in the mission's times
    say "outsider without credentials: $([ "$OUT_RC" = 0 ] && echo 'no session (ok)' || echo 'GOT A SESSION or failed')"\
"; member control: $([ "$MEMBER_RC" = 0 ] && echo 'session (ok)' || echo 'NO SESSION')"
fi

ROBOT_NODES=()
for i in $(seq 0 $((ROBOTS - 1))); do ROBOT_NODES+=("robot-$i=$(container "robot-$i")"); done
WATCH_PID=""
if [ -n "$SHAPE" ]; then
    # Create the containers, make each robot's network namespace (podman init: no process runs yet), shape its
    # veth at both ends, start the counters' watcher, then start them all: no byte goes unshaped.
    compose up -d --no-start --no-deps "${CLIENTS[@]}" >>"$COMPOSE_LOG"
    for i in $(seq 0 $((ROBOTS - 1))); do podman init "$(container "robot-$i")" >/dev/null; done
    python3 "$HERE/container_radio.py" shape --rate-kbit "$SHAPE" "${ROBOT_NODES[@]}"
    python3 "$HERE/container_radio.py" watch --rate-kbit "$SHAPE" --out "$RUNS/containers/radio.json" \
        "${ROBOT_NODES[@]}" &
    WATCH_PID=$!
    for s in "${CLIENTS[@]}"; do podman start "$(container "$s")" >/dev/null; done
else
    compose up -d --no-deps "${CLIENTS[@]}" >>"$COMPOSE_LOG"
fi
T_ROLES=$(date +%s.%N)
say "$STACK: ${#SERVERS[@]} server(s) up in $(python3 -c "print(f'{$T_SERVERS - $T0:.1f}')") s, ${#CLIENTS[@]} more containers started in $(python3 -c "print(f'{$T_ROLES - $T_SERVERS:.1f}')") s"


for k in "${KILLS[@]}"; do
    ( sleep "${k#*@}"; podman kill "$(container "${k%@*}")" >/dev/null 2>&1 && \
        say "killed ${k%@*} at ${k#*@} s" ) &
done

if [ -n "$STOP_AT" ]; then
    # Each service's stop_grace_period from the compose files (podman-compose does not hand it to podman)
    compose config | python3 -c 'import re, sys, yaml
for name, svc in yaml.safe_load(sys.stdin)["services"].items():
    g = str(svc.get("stop_grace_period", "10s"))
    print(name, int(float(re.sub("s$", "", g))))' > "$RUNS/containers/grace.txt" \
        || die "--stop-at reads the grace periods with python3 and PyYAML (apt-get install -y python3-yaml)"
    # SIGTERM to every container, each with its own grace period from the compose file, in compose's order
    # (dependents first): every role container at once; then the collector, which has gathered the roles'
    # final counters meanwhile; then the Zenoh servers (the router, or the edge's APs) every one dialled.
    stop_group() {
        for s in "$@"; do
            grace=$(grep "^$s " "$RUNS/containers/grace.txt" | awk '{print $2}')
            ( t0=$(date +%s.%N); podman stop -t "${grace:-10}" "$(container "$s")" >/dev/null 2>&1
              t1=$(date +%s.%N)
              echo "$s $(podman inspect -f '{{.State.ExitCode}}' "$(container "$s")") $(python3 -c "print(f'{$t1 - $t0:.2f}')") ${grace:-10}"
            ) >> "$RUNS/containers/stop.txt" &
        done
        wait
    }
    ( sleep "$STOP_AT"
      say "podman stop of every container at $STOP_AT s: roles, then the collector, then the servers"
      roles=(); for s in "${CLIENTS[@]}"; do [ "$s" = collector ] || roles+=("$s"); done
      stop_group "${roles[@]}"
      stop_group collector
      stop_group "${SERVERS[@]}" ) &
fi

COLLECTOR=$(container collector)
set +e
RC=$(timeout "$TIMEOUT" podman wait "$COLLECTOR")
WAIT_RC=$?
set -e
T_END=$(date +%s.%N)
[ "$WAIT_RC" = 0 ] || say "the collector did not finish within $TIMEOUT s"
for j in $(jobs -p); do [ "$j" = "$WATCH_PID" ] || wait "$j" || true; done  # the --kill timers

if [ -n "$WATCH_PID" ]; then  # the robots exit once they have reported: the watcher ends with the last one
    for _ in $(seq 1 80); do kill -0 "$WATCH_PID" 2>/dev/null || break; sleep 0.5; done
    kill "$WATCH_PID" 2>/dev/null || true
    wait "$WATCH_PID" 2>/dev/null || true
    if [ -f "$RUNS/report.json" ] && [ -f "$RUNS/containers/radio.json" ]; then
        python3 "$HERE/container_radio.py" report --radio "$RUNS/containers/radio.json" --report "$RUNS/report.json" >&2
    fi
fi

# Every container's log and exit status, then SIGTERM for those still running (the router, the APs' lingering
# routers): each role must exit within its stop_grace_period.
mkdir -p "$RUNS/containers"
for s in "${SERVERS[@]}" "${CLIENTS[@]}"; do
    podman logs "$(container "$s")" > "$RUNS/containers/$s.log" 2>&1 || true
done
T_STOP=$(date +%s.%N)
compose stop -t 30 >/dev/null 2>&1 || true
T_STOPPED=$(date +%s.%N)
for s in "${SERVERS[@]}" "${CLIENTS[@]}"; do
    podman inspect -f "$s {{.State.ExitCode}} {{.State.OOMKilled}}" "$(container "$s")" 2>/dev/null || echo "$s missing"
done > "$RUNS/containers/exit-codes.txt"
python3 - "$RUNS" "$STACK" "$T0" "$T_SERVERS" "$T_ROLES" "$T_END" "$T_STOP" "$T_STOPPED" "$OUTSIDER_S" <<'EOF'
import json, sys
from pathlib import Path
runs, stack, t0, ts, tr, te, tstop, tstopped, outsider = sys.argv[1], sys.argv[2], *map(float, sys.argv[3:])
t0 += outsider  # the outsider check ran between the servers and the roles
ts += outsider
codes = {}
for line in (Path(runs) / "containers" / "exit-codes.txt").read_text().splitlines():
    name, *rest = line.split()
    codes[name] = {"exit_code": int(rest[0]), "oom_killed": rest[1] == "true"} if len(rest) == 2 else None
out = {"stack": stack, "servers_up_s": round(ts - t0, 2), "roles_started_s": round(tr - ts, 2),
       "mission_wall_s": round(te - t0, 2), "stop_s": round(tstopped - tstop, 2), "outsider_check_s": outsider,
       "containers": codes}
(Path(runs) / "containers" / "timing.json").write_text(json.dumps(out, indent=2) + "\n")
EOF
[ "$KEEP" = 1 ] || { compose down -t 5 >/dev/null 2>&1 || true; }
trap - EXIT

echo "run folder: $RUNS"
if [ ! -f "$RUNS/report.json" ]; then
    say "no report.json: the collector exited with ${RC:-?} (its log: $RUNS/containers/collector.log)"
    exit 1
fi
trap - ERR
python3 - "$RUNS" <<'EOF' || exit 1
import json, sys
from pathlib import Path
runs = Path(sys.argv[1])
m = json.loads((runs / "report.json").read_text())["mission"]
t = json.loads((runs / "containers" / "timing.json").read_text())
print(f"mission {m['id']}: completed={m['completed']} rescued {m['victims_rescued']}/{m['victims_total']}, "
      f"wall {t['mission_wall_s']} s in containers (mission {m['wall_s']:.1f} s), stop {t['stop_s']} s")
sys.exit(0 if m["completed"] else 1)
EOF
if [ "$OUTSIDER" = 1 ] && { [ "$OUT_RC" != 0 ] || [ "$MEMBER_RC" != 0 ]; }; then
    say "the outsider check failed: $RUNS/containers/outsider.jsonl, member.jsonl"
    exit 1
fi
