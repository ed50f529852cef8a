# A Prometheus scrape_configs snippet for the API pods (merge it into prometheus.yml, or mount the
# key as a file of `scrape_config_files`, Prometheus >= 2.43). It keeps the pods that carry the
# annotation prometheus.io/scrape: "true" and the label app.kubernetes.io/part-of: squeezepose,
# and scrapes, of each pod's declared ports, the one named by prometheus.io/port (keepequal:
# Prometheus >= 2.41), at the path prometheus.io/path.
apiVersion: v1
kind: ConfigMap
metadata:
  name: squeezepose-prometheus-scrape
data:
  squeezepose-scrape.yaml: |
    scrape_configs:
      - job_name: squeezepose
        scrape_interval: 15s
        kubernetes_sd_configs:
          - role: pod
        relabel_configs:
          - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
            action: keep
            regex: "true"
          - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_part_of]
            action: keep
            regex: squeezepose
          - source_labels: [__meta_kubernetes_pod_phase]
            action: drop
            regex: Pending|Succeeded|Failed
          # One target per pod: the declared port that prometheus.io/port names.
          - source_labels: [__meta_kubernetes_pod_container_port_number]
            action: keepequal
            target_label: __meta_kubernetes_pod_annotation_prometheus_io_port
          - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
            action: replace
            regex: (.+)
            target_label: __metrics_path__
          - source_labels: [__meta_kubernetes_namespace]
            target_label: namespace
          - source_labels: [__meta_kubernetes_pod_name]
            target_label: pod
          - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
            target_label: component
