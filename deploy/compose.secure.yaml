# Secured overlay: TLS on the router, usrpwd per process, access control (deploy/zenoh_configs.py).
#   deploy/tls/make_certs.sh deploy/tls/out
#   python deploy/zenoh_configs.py secrets deploy/secrets --mission m1 --robots 6 --aps 2
#   BJOT_UID=$(id -u) BJOT_GID=$(id -g) \
#     docker compose -f deploy/compose.yaml -f deploy/compose.secure.yaml up --build
# Keys and credential files are 0600 and owned by you: the containers run as your uid to read them.
x-secrets: &secrets
  user: "${BJOT_UID:-10001}:${BJOT_GID:-10001}"
  volumes:
    - ./mission.toml:/etc/bjot/mission.toml:ro
    - ./tls/out:/etc/bjot/tls:ro
    - ./secrets:/etc/bjot/secrets:ro

services:
  router:
    <<: *secrets
    command: ["router", "--config", "/etc/bjot/secrets/router.json5", "--listen", "tls/0.0.0.0:7447"]

  scanner:
    <<: *secrets
    command: ["scanner", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.scanner.json5"]

  ap-0:
    <<: *secrets
    command: ["ap", "--id", "0", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.ap-0.json5"]

  ap-1:
    <<: *secrets
    command: ["ap", "--id", "1", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.ap-1.json5"]

  robot-0:
    <<: *secrets
    command: ["robot", "--id", "0", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.robot-0.json5"]

  robot-1:
    <<: *secrets
    command: ["robot", "--id", "1", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.robot-1.json5"]

  robot-2:
    <<: *secrets
    command: ["robot", "--id", "2", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.robot-2.json5"]

  robot-3:
    <<: *secrets
    command: ["robot", "--id", "3", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.robot-3.json5"]

  robot-4:
    <<: *secrets
    command: ["robot", "--id", "4", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.robot-4.json5"]

  robot-5:
    <<: *secrets
    command: ["robot", "--id", "5", "--config", "/etc/bjot/mission.toml", "--connect", "tls/router:7447",
              "--zenoh-config", "/etc/bjot/secrets/m1.robot-5.json5"]
