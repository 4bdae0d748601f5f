# The Zenoh router: one Deployment and the Service every role dials (tcp/bjot-router:7447).
# Routers can be meshed (more Deployments, each `--connect tcp/<other>:7447`); one is enough here.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bjot-router
  labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: bjot:latest
          imagePullPolicy: IfNotPresent
          # --insecure: plain TCP inside the cluster, reachable only from bjot pods (networkpolicy.yaml);
          # deploy/k8s/secure replaces it with TLS + usrpwd + access control
          args: ["router", "--listen", "tcp/0.0.0.0:7447", "--insecure"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 2
          livenessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 10
          resources:
            requests: {cpu: 100m, memory: 128Mi}
            limits: {cpu: "1", memory: 512Mi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
---
apiVersion: v1
kind: Service
metadata:
  name: bjot-router
  labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
