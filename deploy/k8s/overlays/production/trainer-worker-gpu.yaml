# The trainer worker built with CUDA (`--features cuda`), on a GPU node: one replica, one GPU.
# It claims the same jobs (train, evaluate, retrain) from the same queue as the CPU trainers of
# the base; its own name label (trainer-worker-gpu) keeps the two Deployments' selectors apart.
# Serves no HTTP; never migrates the database (the migrate Job does, before each rollout).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-trainer-worker-gpu
  labels:
    app.kubernetes.io/name: trainer-worker-gpu
spec:
  replicas: 1
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: trainer-worker-gpu
      app.kubernetes.io/part-of: squeezepose
  template:
    metadata:
      labels:
        app.kubernetes.io/name: trainer-worker-gpu
        app.kubernetes.io/part-of: squeezepose
    spec:
      terminationGracePeriodSeconds: 30
      # GPU nodes: the label of NVIDIA's GPU feature discovery, and the taint GPU node pools
      # usually carry; adjust both to your cluster.
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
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
        - name: trainer-worker-gpu
          image: squeezepose/trainer-worker:0.1.0-cuda
          imagePullPolicy: IfNotPresent
          command: ["squeezepose-trainer-worker"]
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
            # Train on the pod's GPU (the -cuda image's candle with CUDA) instead of the CPU.
            - name: SQUEEZEPOSE_TRAIN_GPU
              value: "0"
            # Each job runs in a sandboxed child process limited to this much memory (default
            # 16384 MiB, host memory): kept under the container's memory limit below. The limit is
            # RLIMIT_DATA, which also counts the CUDA runtime's private mappings: if jobs fail at
            # CUDA initialization, raise it (or set `none`). Not tried on a GPU node yet.
            - name: SQUEEZEPOSE_TRAIN_JOB_MEMORY_MB
              value: "12288"
          # Starting points, not measurements: size them for your GPU nodes and datasets with
          # the README's "Running at scale" section. An extended resource's request equals its
          # limit.
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              memory: 16Gi
              nvidia.com/gpu: 1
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
        # The file `trainer-worker.toml` of the generated ConfigMap, seen as /etc/squeezepose/config.toml.
        - name: config
          configMap:
            name: squeezepose-config
            items:
              - key: trainer-worker.toml
                path: config.toml
        # Temporary files: the sandboxed job's exchange folder (inputs, outputs, checkpoints).
        - name: tmp
          emptyDir:
            sizeLimit: 8Gi
