# Development: one replica of everything, small requests, no PodDisruptionBudget, and the blob
# store on an S3-compatible server reachable as `minio` (not provided here: point storage-url at
# yours). The Secret `squeezepose` is still needed (../../base/secret.example.yaml).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base

patches:
  - path: replicas.yaml
  - path: resources.yaml
  - path: storage.yaml
  # One replica may be evicted: no disruption budget in development.
  - target:
      kind: PodDisruptionBudget
      name: squeezepose-infer-api
    patch: |
      $patch: delete
      apiVersion: policy/v1
      kind: PodDisruptionBudget
      metadata:
        name: squeezepose-infer-api
  - target:
      kind: HorizontalPodAutoscaler
      name: squeezepose-infer-api
    patch: |
      - op: replace
        path: /spec/minReplicas
        value: 1
      - op: replace
        path: /spec/maxReplicas
        value: 2
