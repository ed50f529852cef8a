# The inference API (HTTP :8080, gRPC :50051): squeezepose-infer-api, one process per pod,
# stateless (the database and the blob store hold everything), scaled by the HPA below.
# Replicas never migrate the database: they wait (logging) until the Job in migrate-job.yaml has
# run `migrate`, which is run before each rollout.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-infer-api
  labels:
    app.kubernetes.io/name: infer-api
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: infer-api
      app.kubernetes.io/part-of: squeezepose
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: infer-api
        app.kubernetes.io/part-of: squeezepose
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than the request deadline (request_timeout_ms, 30 s) plus the shutdown delay
      # (SQUEEZEPOSE_SHUTDOWN_DELAY_MS, 5 s) during which the API reports not ready on SIGTERM
      # before it drains: requests in flight finish before the kubelet kills the container.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: infer-api
          image: squeezepose/infer-api:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["squeezepose-infer-api"]
          env:
            - name: SQUEEZEPOSE_LISTEN
              value: "0.0.0.0:8080"
            - name: SQUEEZEPOSE_GRPC_LISTEN
              value: "0.0.0.0:50051"
            - name: SQUEEZEPOSE_CONFIG
              value: /etc/squeezepose/config.toml
            - name: SQUEEZEPOSE_SHUTDOWN_DELAY_MS
              value: "5000"
            - name: SQUEEZEPOSE_MODEL_POLL_MS
              value: "1000"
            # The mesh check of `PUT …/scene` runs in a child process limited to this much memory
            # (default 4096 MiB): kept under the container's memory limit below.
            - name: SQUEEZEPOSE_SCENE_CHECK_MEMORY_MB
              value: "2048"
            - name: SQUEEZEPOSE_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: squeezepose
                  key: database-url
            - name: SQUEEZEPOSE_STORAGE
              valueFrom:
                configMapKeyRef:
                  name: squeezepose
                  key: storage-url
            - name: AWS_ACCESS_KEY_ID
              valueFrom:
                secretKeyRef:
                  name: squeezepose
                  key: s3-access-key-id
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom:
                secretKeyRef:
                  name: squeezepose
                  key: s3-secret-access-key
            - name: RUST_LOG
              value: info
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # /healthz answers once the process serves; the start-up (connecting to the database,
          # waiting for its schema) may take a while, so liveness only starts after this.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 60
          # /readyz: the database answers and the active models were loaded.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Starting points, not measurements: size them for your traffic and models with the
          # README's "Running at scale" section. No CPU limit (a CFS quota throttles requests in
          # flight); the HPA scales on CPU use measured against the request.
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              memory: 3Gi
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/squeezepose
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # The file `infer-api.toml` of the generated ConfigMap, seen as /etc/squeezepose/config.toml
        # (items/path, not subPath: the name carries kustomize's content hash, so a change of the
        # file rolls the pods).
        - name: config
          configMap:
            name: squeezepose-config
            items:
              - key: infer-api.toml
                path: config.toml
        # Temporary files: uploads being imported, the sandboxed mesh check's exchange folder.
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
---
apiVersion: v1
kind: Service
metadata:
  name: squeezepose-infer-api
  labels:
    app.kubernetes.io/name: infer-api
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: infer-api
    app.kubernetes.io/part-of: squeezepose
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: squeezepose-infer-api
  labels:
    app.kubernetes.io/name: infer-api
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: squeezepose-infer-api
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: squeezepose-infer-api
  labels:
    app.kubernetes.io/name: infer-api
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: infer-api
      app.kubernetes.io/part-of: squeezepose
