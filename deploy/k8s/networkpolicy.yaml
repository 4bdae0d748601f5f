# Who may talk to whom: only bjot pods reach the router, and only on its Zenoh port; the roles reach
# nothing but the router (and the cluster DNS to find it); nothing reaches a role. Enforced by any CNI
# with NetworkPolicy support (Calico, Cilium, ...); without one these are inert.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: bjot-router-ingress
  labels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: bjot}
      ports:
        - {protocol: TCP, port: 7447}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: bjot-roles
  labels: {app.kubernetes.io/name: bjot}
spec:
  podSelector:
    matchExpressions:
      - {key: app.kubernetes.io/name, operator: In, values: [bjot]}
      - {key: app.kubernetes.io/component, operator: In, values: [scanner, ap, robot]}
  policyTypes: [Ingress, Egress]
  ingress: []
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: bjot, app.kubernetes.io/component: router}
      ports:
        - {protocol: TCP, port: 7447}
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
