# The robots: a StatefulSet, so robot i is pod bjot-robot-i and keeps id i across restarts.
# The id is the pod ordinal, read from the pod-index label (Kubernetes >= 1.28) through the downward
# API; Kubernetes expands $(POD_INDEX) in args. replicas must equal `robots` in the mission config.
apiVersion: v1
kind: Service
metadata:
  name: bjot-robot
  labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: robot}
spec:
  clusterIP: None  # headless: the StatefulSet's stable pod names; nothing listens
  selector: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: robot}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: bjot-robot
  labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: robot}
spec:
  serviceName: bjot-robot
  replicas: 6
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: robot}
  template:
    metadata:
      labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: robot}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: robot
          image: bjot:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: POD_INDEX
              valueFrom:
                fieldRef: {fieldPath: "metadata.labels['apps.kubernetes.io/pod-index']"}
          args: ["robot", "--id", "$(POD_INDEX)", "--config", "/etc/bjot/mission.toml",
                 "--connect", "tcp/bjot-router:7447"]
          volumeMounts:
            - {name: mission, mountPath: /etc/bjot/mission.toml, subPath: mission.toml, readOnly: true}
          resources:
            requests: {cpu: 250m, memory: 512Mi}
            limits: {cpu: "500m", memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
      volumes:
        - name: mission
          configMap: {name: bjot-mission}
