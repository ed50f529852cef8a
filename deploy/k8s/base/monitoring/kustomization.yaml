# Monitoring of the API's /metrics: a Prometheus scrape_configs snippet (a ConfigMap to merge into
# your Prometheus configuration) and a Grafana dashboard (a ConfigMap that Grafana's dashboard
# sidecar loads, by its label grafana_dashboard: "1").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - prometheus-scrape.yaml

configMapGenerator:
  - name: squeezepose-grafana-dashboard
    files:
      - squeezepose.json=grafana-dashboard.json
    options:
      labels:
        grafana_dashboard: "1"
      # A fixed name: the sidecar would otherwise load each old hashed copy as well (same uid).
      disableNameSuffixHash: true
