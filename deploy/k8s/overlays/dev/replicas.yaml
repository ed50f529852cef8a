apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-infer-api
spec:
  replicas: 1
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-render-worker
spec:
  replicas: 1
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-trainer-worker
spec:
  replicas: 1
