# Who may talk to whom: only bjot pods reach a Zenoh server (the router; in the edge overlay, each AP
# hosting its site's router), and only on its Zenoh port; the roles reach nothing but the Zenoh
# servers (and the cluster DNS to find them); nothing else reaches a role. Policies add up: an AP pod
# is reachable on 7447 from bjot pods (the first policy) and on nothing else (the second). Enforced by any
# CNI with NetworkPolicy support (Calico, Cilium, ...); without one these are inert.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: bjot-zenoh-servers
  labels: {app.kubernetes.io/name: bjot}
spec:
  podSelector:
    matchExpressions:
      - {key: app.kubernetes.io/name, operator: In, values: [bjot]}
      - {key: app.kubernetes.io/component, operator: In, values: [router, ap]}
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
            matchExpressions:
              - {key: app.kubernetes.io/name, operator: In, values: [bjot]}
              - {key: app.kubernetes.io/component, operator: In, values: [router, ap]}
      ports:
        - {protocol: TCP, port: 7447}
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
