# The edge topology as containers (docs/deploy.md "Past one box"): no central router; each AP container hosts a
# Zenoh router (the AP process in router mode), the robots dial their home AP (robot i -> AP i mod aps) and
# the other APs after it, the AP routers peer with each other, the scanner dials every AP (app/topology.py).
# `--edge PATTERN` applies that rule to each role: AP I's router is PATTERN with {} = I.
#   docker compose -f deploy/compose.edge.yaml up --build        (from the repository root, or cd deploy)
#   docker compose -f deploy/compose.edge.yaml kill ap-0         (robots 0, 2, 4 fail over to ap-1's router)
# The APs' routers listen on plain TCP with `--insecure` (stated, not implied; ports on this host's loopback only);
# secured: deploy/compose.edge.secure.yaml (each site's router a service of its own, every AP its client).
# The star (one router, every role its client) is deploy/compose.yaml.
# The collector writes the run folder into ${BJOT_RUNS:-./runs}; ${BJOT_MISSION:-./mission.toml} is the mission.
# deploy/container_mission.sh --edge runs it all end to end (podman-compose; start order for podman < 4.6).
name: bjot-edge

x-role: &role
  image: bjot:latest
  volumes:
    - ${BJOT_MISSION:-./mission.toml}:/etc/bjot/mission.toml:ro
  restart: "no"
  stop_grace_period: 30s
  environment:
    OMP_NUM_THREADS: "1"

x-ap: &ap
  <<: *role
  healthcheck:
    # its router answers: here the AP's own; the secured overlay's AP is a client of its site's router service,
    # which it names in BJOT_ZENOH_HOST
    test: ["CMD", "python", "-c", "import os, socket; socket.create_connection((os.environ.get('BJOT_ZENOH_HOST', '127.0.0.1'), 7447), 2)"]
    interval: 2s
    timeout: 3s
    retries: 30

x-client: &client
  <<: *role
  depends_on:
    ap-0:
      condition: service_healthy
    ap-1:
      condition: service_healthy

services:
  ap-0:
    <<: *ap
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command: ["ap", "--id", "0", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447", "--insecure"]
    ports:  # this host's loopback only: plain TCP reaches no one outside the machine
      - "127.0.0.1:7447:7447"

  ap-1:
    <<: *ap
    command: ["ap", "--id", "1", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447", "--insecure"]
    ports:
      - "127.0.0.1:7448:7447"

  scanner:
    <<: *client
    command: ["scanner", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  robot-0:
    <<: *client
    command: ["robot", "--id", "0", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  robot-1:
    <<: *client
    command: ["robot", "--id", "1", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  robot-2:
    <<: *client
    command: ["robot", "--id", "2", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  robot-3:
    <<: *client
    command: ["robot", "--id", "3", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  robot-4:
    <<: *client
    command: ["robot", "--id", "4", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  robot-5:
    <<: *client
    command: ["robot", "--id", "5", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/ap-{}:7447"]

  # `bjot collect`: follows the mission, sends stop when it is complete, gathers every role's counters and
  # writes the run folder (report.json, bytes, mission.mcap) into the mounted ${BJOT_RUNS:-./runs}.
  collector:
    <<: *client
    command: ["collect", "--config", "/etc/bjot/mission.toml", "--connect", "tcp/ap-0:7447", "--connect", "tcp/ap-1:7447",
              "--run-dir", "/runs", "--no-live", "--no-view"]
    volumes:
      - ${BJOT_MISSION:-./mission.toml}:/etc/bjot/mission.toml:ro
      - ${BJOT_RUNS:-./runs}:/runs
