# Production: three API replicas at least (HPA 3..20), spread across zones and hosts, and a GPU
# trainer next to the CPU ones. Set storage-url (../../base/config.yaml) to your bucket, with a
# patch here if it differs; create the Secret `squeezepose` first and run the migrate Job before
# each rollout (../../README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base
  - trainer-worker-gpu.yaml

# The base adds these to its own objects only; the same for the ones this overlay adds.
labels:
  - pairs:
      app.kubernetes.io/part-of: squeezepose
    includeSelectors: false
    includeTemplates: true

patches:
  - path: infer-api.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: squeezepose-infer-api
    patch: |
      - op: replace
        path: /spec/minReplicas
        value: 3
      - op: replace
        path: /spec/maxReplicas
        value: 20
