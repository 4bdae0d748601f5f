# The scanner: one pod; it owns the ground-truth map and publishes the PoIs (and answers late joiners).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bjot-scanner
  labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: scanner}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: scanner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: scanner}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: scanner
          image: bjot:latest
          imagePullPolicy: IfNotPresent
          args: ["scanner", "--config", "/etc/bjot/mission.toml", "--connect", "tcp/bjot-router:7447"]
          volumeMounts:
            - {name: mission, mountPath: /etc/bjot/mission.toml, subPath: mission.toml, readOnly: true}
          resources:
            requests: {cpu: 100m, memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
      volumes:
        - name: mission
          configMap: {name: bjot-mission}
