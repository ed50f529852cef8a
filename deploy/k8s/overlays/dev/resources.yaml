# Smaller requests than the base (the limits, and the sandbox limits under them, stay). Starting
# points: see the README's "Running at scale" section.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-infer-api
spec:
  template:
    spec:
      containers:
        - name: infer-api
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-render-worker
spec:
  template:
    spec:
      containers:
        - name: render-worker
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-trainer-worker
spec:
  template:
    spec:
      containers:
        - name: trainer-worker
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
