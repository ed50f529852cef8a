# An EXAMPLE of the Secret `squeezepose` that the manifests read; it is NOT part of the
# kustomization (no secret belongs in the repository). Create the real one in the target
# namespace, before the first `kubectl apply -k`:
#
#   kubectl create secret generic squeezepose \
#     --from-literal=database-url='postgres://squeezepose:PASSWORD@postgres:5432/squeezepose' \
#     --from-literal=s3-access-key-id='AKIA…' \
#     --from-literal=s3-secret-access-key='…' \
#     --from-literal=admin-key='…'          # optional: the first admin key (migrate Job)
#
# (or with your secret manager: External Secrets, Sealed Secrets, …, under the same name and keys).
apiVersion: v1
kind: Secret
metadata:
  name: squeezepose
  labels:
    app.kubernetes.io/part-of: squeezepose
type: Opaque
stringData:
  database-url: "postgres://squeezepose:CHANGE-ME@postgres:5432/squeezepose"
  s3-access-key-id: "CHANGE-ME"
  s3-secret-access-key: "CHANGE-ME"
  admin-key: "CHANGE-ME"
