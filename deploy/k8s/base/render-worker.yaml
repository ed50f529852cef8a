# The render worker (squeezepose-render-worker): claims `render` jobs and stores the rendered views
# as the environment's images.
# Serves no HTTP (no ports, no HTTP probes): it claims jobs from the store's queue. On SIGTERM it
# stops claiming; its running job may finish within the worker's 10 s shutdown grace, else it is
# released to the queue for another worker (well inside terminationGracePeriodSeconds, 30 s).
# It never migrates the database: it waits (logging) until the Job in migrate-job.yaml has run
# the migrations, which is done before each rollout.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-render-worker
  labels:
    app.kubernetes.io/name: render-worker
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: render-worker
      app.kubernetes.io/part-of: squeezepose
  template:
    metadata:
      labels:
        app.kubernetes.io/name: render-worker
        app.kubernetes.io/part-of: squeezepose
    spec:
      terminationGracePeriodSeconds: 30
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
        - name: render-worker
          image: squeezepose/render-worker:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["squeezepose-render-worker"]
          env:
            - name: SQUEEZEPOSE_CONFIG
              value: /etc/squeezepose/config.toml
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
            # Each job runs in a sandboxed child process limited to this much memory (default
            # 8192 MiB): kept under the container's memory limit below.
            - name: SQUEEZEPOSE_RENDER_JOB_MEMORY_MB
              value: "3072"
          # Starting points, not measurements: size them for your scenes and datasets with the
          # README's "Running at scale" section.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 4Gi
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
        # The file `render-worker.toml` of the generated ConfigMap, seen as /etc/squeezepose/config.toml.
        - name: config
          configMap:
            name: squeezepose-config
            items:
              - key: render-worker.toml
                path: config.toml
        # Temporary files: the sandboxed job's exchange folder (inputs, outputs, checkpoints).
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
