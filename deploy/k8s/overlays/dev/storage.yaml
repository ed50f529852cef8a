apiVersion: v1
kind: ConfigMap
metadata:
  name: squeezepose
data:
  storage-url: "s3://squeezepose-dev?endpoint=http://minio:9000&allow_http=true"
