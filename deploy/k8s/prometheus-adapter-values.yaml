# Helm values for prometheus-community/prometheus-adapter (not a resource of the
# kustomization): serves voxlight_queue_depth to the HorizontalPodAutoscaler as
# a per-pod custom metric (custom.metrics.k8s.io).  Prometheus must scrape the
# pods (their prometheus.io/* annotations, or a PodMonitor) with namespace and
# pod labels.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter-values.yaml
prometheus:
  url: http://prometheus-server.monitoring.svc
  port: 80
rules:
  default: false
  custom:
    - seriesQuery: 'voxlight_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: ^voxlight_queue_depth$
        as: voxlight_queue_depth
      metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
