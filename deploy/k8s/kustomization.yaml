# kubectl apply -k deploy/k8s         (image: build deploy/Dockerfile, tag bjot:latest, load it into the cluster)
# Secured: kubectl apply -k deploy/k8s/secure   (docs/security.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - router.yaml
  - scanner.yaml
  - ap.yaml
  - robot.yaml
  - networkpolicy.yaml
