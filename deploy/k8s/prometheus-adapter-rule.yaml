# prometheus-adapter rules exposing the replicas' gauges as custom pods
# metrics for hpa.yaml. Not part of kustomization.yaml: the adapter runs in
# its own namespace under its own ConfigMap name (adjust both), and with
# its Helm chart the `rules` list below goes under `rules.custom` instead.
# The series need `namespace` and `pod` labels, as Prometheus's usual
# kubernetes-pods job (the prometheus.io/* annotations) adds them.
apiVersion: v1
kind: ConfigMap
metadata:
  name: adapter-config
  namespace: monitoring
  labels:
    app.kubernetes.io/name: prometheus-adapter
data:
  config.yaml: |
    rules:
      # Queue depth, averaged over a minute: the gauge is sampled at scrape
      # time and jumps with every batch.
      - seriesQuery: 'fibvla_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^fibvla_queue_depth$"
          as: "fibvla_queue_depth"
        metricsQuery: 'sum(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
      - seriesQuery: 'fibvla_sessions{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^fibvla_sessions$"
          as: "fibvla_sessions"
        metricsQuery: 'sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
