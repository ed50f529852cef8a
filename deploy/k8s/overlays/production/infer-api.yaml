# Three replicas (the HPA keeps 3..20), spread evenly across zones where the nodes have zone
# labels (best effort) and across hosts (strict: at most one more on any host than on another).
# matchLabelKeys counts the pods of the same revision only, so a rollout spreads as well.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: squeezepose-infer-api
spec:
  replicas: 3
  template:
    spec:
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: infer-api
              app.kubernetes.io/part-of: squeezepose
          matchLabelKeys: ["pod-template-hash"]
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: DoNotSchedule
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: infer-api
              app.kubernetes.io/part-of: squeezepose
          matchLabelKeys: ["pod-template-hash"]
