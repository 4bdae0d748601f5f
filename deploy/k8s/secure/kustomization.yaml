# Secured deployment: TLS on the router, usrpwd per process, access control (docs/security.md).
# Before `kubectl apply -k deploy/k8s/secure`:
#   ROUTER_SANS=DNS:bjot-router,DNS:bjot-router.default.svc.cluster.local deploy/tls/make_certs.sh deploy/tls/out
#   kubectl create secret generic bjot-tls --from-file=deploy/tls/out/ca.pem \
#       --from-file=deploy/tls/out/router.pem --from-file=deploy/tls/out/router.key
#   python deploy/zenoh_configs.py secrets deploy/secrets --mission m1 --robots 6 --aps 2 \
#       --connect tls/bjot-router:7447
#   kubectl create secret generic bjot-zenoh --from-file=deploy/secrets/
# Every pod mounts both secrets (mode 288 = 0440, group 10001 via fsGroup); only the router needs
# router.key and users.txt: split the secrets per component if that matters to you.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../
patches:
  - target: {kind: Deployment, name: bjot-router}
    patch: |-
      - op: add
        path: /spec/template/spec/volumes
        value: []
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts
        value: []
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: tls, secret: {secretName: bjot-tls, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: zenoh-secrets, secret: {secretName: bjot-zenoh, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: tls, mountPath: /etc/bjot/tls, readOnly: true}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: zenoh-secrets, mountPath: /etc/bjot/secrets, readOnly: true}
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["router", "--config", "/etc/bjot/secrets/router.json5", "--listen", "tls/0.0.0.0:7447"]
  - target: {kind: Deployment, name: bjot-scanner}
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: tls, secret: {secretName: bjot-tls, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: zenoh-secrets, secret: {secretName: bjot-zenoh, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: tls, mountPath: /etc/bjot/tls, readOnly: true}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: zenoh-secrets, mountPath: /etc/bjot/secrets, readOnly: true}
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["scanner", "--config", "/etc/bjot/mission.toml", "--connect", "tls/bjot-router:7447", "--zenoh-config", "/etc/bjot/secrets/m1.scanner.json5"]
  - target: {kind: StatefulSet, name: bjot-ap}
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: tls, secret: {secretName: bjot-tls, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: zenoh-secrets, secret: {secretName: bjot-zenoh, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: tls, mountPath: /etc/bjot/tls, readOnly: true}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: zenoh-secrets, mountPath: /etc/bjot/secrets, readOnly: true}
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["ap", "--id", "$(POD_INDEX)", "--config", "/etc/bjot/mission.toml", "--connect", "tls/bjot-router:7447", "--zenoh-config", "/etc/bjot/secrets/m1.ap-$(POD_INDEX).json5"]
  - target: {kind: StatefulSet, name: bjot-robot}
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: tls, secret: {secretName: bjot-tls, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/volumes/-
        value: {name: zenoh-secrets, secret: {secretName: bjot-zenoh, defaultMode: 288}}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: tls, mountPath: /etc/bjot/tls, readOnly: true}
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value: {name: zenoh-secrets, mountPath: /etc/bjot/secrets, readOnly: true}
      - op: replace
        path: /spec/template/spec/containers/0/args
        value: ["robot", "--id", "$(POD_INDEX)", "--config", "/etc/bjot/mission.toml", "--connect", "tls/bjot-router:7447", "--zenoh-config", "/etc/bjot/secrets/m1.robot-$(POD_INDEX).json5"]
