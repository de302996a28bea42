# Capstan on Kubernetes: `kubectl apply -k deploy/k8s` (see docs/operations.md).
# Before the first apply, create the Redis password Secret (it is never in these files):
#   kubectl create namespace capstan
#   kubectl -n capstan create secret generic capstan-redis --from-literal=password="$(openssl rand -hex 32)"
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: capstan
labels:
  - pairs:
      app.kubernetes.io/part-of: capstan
    includeSelectors: false
resources:
  - namespace.yaml
  - config.yaml
  - redis.yaml
  - api.yaml
  - fitting.yaml
  - worker-planning.yaml
  - worker-fitting.yaml
images:
  # the image built from the repository's Dockerfile; point this at your registry
  - name: capstan
    newTag: 0.1.0
