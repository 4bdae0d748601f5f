# The mission config every pod mounts at /etc/bjot/mission.toml: a copy of deploy/mission.toml
# (tests/test_deploy_files.py checks that they are equal; after editing that file, copy it here).
apiVersion: v1
kind: ConfigMap
metadata:
  name: bjot-mission
  labels:
    app.kubernetes.io/name: bjot
    app.kubernetes.io/component: config
data:
  mission.toml: |
    # The mission every container of deploy/ runs (compose mounts this file; k8s/configmap.yaml holds a copy,
    # kept equal by tests/test_deploy_files.py). Any field of common/config.py's MissionConfig may go here;
    # a role's `--set KEY=VALUE` still overrides it. Every process rebuilds the same world from it.
    mission = "m1"
    seed = 1
    robots = 6
    aps = 2
    victims = 48
    timeout_s = 1800.0
    join_timeout_s = 120.0   # containers start in any order: give robots time to announce

    [world]
    kind = "rubble"
    size = 48

    # Degrade the AP <-> robot radio here (the emulator runs in the sending process):
    # [links.wireless]
    # bandwidth_kbps = 250.0
    # latency_ms = 50.0
    # loss = { model = "bernoulli", p = 0.05 }
