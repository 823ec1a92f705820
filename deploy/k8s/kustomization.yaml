# kubectl apply -k deploy/k8s (into the current namespace; set one with
# `namespace:` here or `kubectl -n`). prometheus-adapter-rule.yaml is not
# listed: it belongs to the adapter's own installation.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - replicas.yaml
  - haproxy.yaml
  - zenohd.yaml
  - hpa.yaml
configMapGenerator:
  # A content hash in the name: editing haproxy.cfg rolls the balancer.
  - name: fibvla-haproxy
    files:
      - haproxy.cfg
    options:
      labels:
        app.kubernetes.io/name: fibvla
        app.kubernetes.io/component: balancer
# Where the fibvla-serve image lives (docker/Dockerfile, or
# docker/Dockerfile.cuda for GPU nodes):
# images:
#   - name: fibvla-serve
#     newName: REGISTRY/fibvla-serve
#     newTag: TAG
