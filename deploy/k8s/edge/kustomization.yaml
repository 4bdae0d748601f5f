# The edge topology on Kubernetes (docs/deploy.md "Past one box"): no bjot-router; each AP pod hosts its
# site's Zenoh router (the AP process in router mode, port 7447), robots dial their home AP's pod
# (robot i -> bjot-ap-(i mod aps)) and the other APs after it, the AP routers peer, the scanner dials every AP.
# `--edge PATTERN` applies that rule (app/topology.py): AP I's router is PATTERN with {} = I, here the
# StatefulSet's stable pod name through the headless Service bjot-ap.
#   kubectl apply -k deploy/k8s/edge
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../
patches:
  - patch: |-
      $patch: delete
      apiVersion: apps/v1
      kind: Deployment
      metadata: {name: bjot-router}
  - patch: |-
      $patch: delete
      apiVersion: v1
      kind: Service
      metadata: {name: bjot-router}
  - target: {kind: Service, name: bjot-ap}
    patch: |-
      - op: add
        path: /spec/ports
        value: [{name: zenoh, port: 7447, targetPort: 7447}]
  - target: {kind: StatefulSet, name: bjot-ap}
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["ap", "--id", "$(POD_INDEX)", "--config", "/etc/bjot/mission.toml",
                "--edge", "tcp/bjot-ap-{}.bjot-ap:7447", "--insecure"]
      - op: add
        path: /spec/template/spec/containers/0/ports
        value: [{name: zenoh, containerPort: 7447}]
      - op: add
        path: /spec/template/spec/containers/0/readinessProbe
        value: {tcpSocket: {port: 7447}, periodSeconds: 2}
  - target: {kind: Deployment, name: bjot-scanner}
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["scanner", "--config", "/etc/bjot/mission.toml", "--edge", "tcp/bjot-ap-{}.bjot-ap:7447"]
  - target: {kind: StatefulSet, name: bjot-robot}
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["robot", "--id", "$(POD_INDEX)", "--config", "/etc/bjot/mission.toml",
                "--edge", "tcp/bjot-ap-{}.bjot-ap:7447"]
