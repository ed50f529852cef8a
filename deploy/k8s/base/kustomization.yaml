# The squeezepose services, one file per component; the overlays (../overlays/dev, production) set
# replicas, sizes and the storage URL. The Secret `squeezepose` is not here: create it first
# (secret.example.yaml says how). Validate with deploy/k8s/check.py (see ../README.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

# Added to every object and pod template, never to selectors: each component's selector is
# written out in its file (app.kubernetes.io/name + part-of), and selectors of a Deployment are
# immutable, so a label added here later must not reach them.
labels:
  - pairs:
      app.kubernetes.io/part-of: squeezepose
    includeSelectors: false
    includeTemplates: true

resources:
  - config.yaml
  - infer-api.yaml
  - render-worker.yaml
  - trainer-worker.yaml
  - migrate-job.yaml
  - monitoring

# /etc/squeezepose/config.toml of each component (each Deployment mounts its own key). The name
# gets a hash of the content, and the Deployments refer to it by that name, so changing a file
# rolls the pods.
configMapGenerator:
  - name: squeezepose-config
    files:
      - config/infer-api.toml
      - config/render-worker.toml
      - config/trainer-worker.toml

generatorOptions:
  disableNameSuffixHash: false
