# The database migrations, run once before each rollout. The replicas (API and workers) never
# migrate the database themselves: they wait, logging, until the schema of their build is there,
# so that they never race to migrate. Before rolling out a new version:
#
#   kubectl delete job squeezepose-migrate --ignore-not-found      # a Job's pod template is immutable
#   kubectl apply -k deploy/k8s/overlays/production -l app.kubernetes.io/name=migrate
#   kubectl wait --for=condition=complete --timeout=10m job/squeezepose-migrate
#   kubectl apply -k deploy/k8s/overlays/production                # then roll out the rest
#
# The migrations are idempotent: a Job applied again (e.g. after its TTL removed it) finds nothing
# to do. With SQUEEZEPOSE_BOOTSTRAP_ADMIN_KEY set (Secret key `admin-key`, optional), the first
# admin key is created with that value.
apiVersion: batch/v1
kind: Job
metadata:
  name: squeezepose-migrate
  labels:
    app.kubernetes.io/name: migrate
spec:
  backoffLimit: 3
  ttlSecondsAfterFinished: 3600
  template:
    metadata:
      labels:
        app.kubernetes.io/name: migrate
        app.kubernetes.io/part-of: squeezepose
    spec:
      restartPolicy: OnFailure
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
        - name: migrate
          image: squeezepose/infer-api:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["squeezepose-infer-api", "migrate"]
          env:
            - name: SQUEEZEPOSE_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: squeezepose
                  key: database-url
            - name: SQUEEZEPOSE_BOOTSTRAP_ADMIN_KEY
              valueFrom:
                secretKeyRef:
                  name: squeezepose
                  key: admin-key
                  optional: true
            - name: RUST_LOG
              value: info
          # Starting points, not measurements (a migration is small): see the README's "Running
          # at scale" section.
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
