# Settings that are not secret and that every component reads from its environment. The config
# files (/etc/squeezepose/config.toml) are the generated ConfigMap `squeezepose-config`
# (kustomization.yaml, files under config/), whose name carries a content hash so that a change
# rolls the pods; this ConfigMap has a fixed name: after changing it, `kubectl rollout restart
# deployment -l app.kubernetes.io/part-of=squeezepose`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: squeezepose
data:
  # Blob store: s3://BUCKET[/PREFIX]?endpoint=URL&region=R&allow_http=true (any S3-compatible
  # store; the credentials are AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY from the Secret).
  storage-url: "s3://squeezepose?region=us-east-1"
