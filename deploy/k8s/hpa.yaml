# Scales the replicas on their own load, read from their /metrics. Needs a
# custom-metrics API: prometheus-adapter exposing fibvla_queue_depth and
# fibvla_sessions as pods metrics (deploy/k8s/prometheus-adapter-rule.yaml).
# Without it the HPA reports FailedGetPodsMetric and leaves replicas alone.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: fibvla
  labels:
    app.kubernetes.io/name: fibvla
    app.kubernetes.io/component: replica
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: StatefulSet
    name: fibvla
  minReplicas: 3
  # At most the server-template slots in haproxy.cfg (r1-16).
  maxReplicas: 16
  metrics:
    # Requests waiting for the model thread (gauge). Half a batch
    # (engine.max_batch = 8) waiting on average means the model thread is
    # saturated; the queue refuses work at engine.queue_capacity = 64.
    - type: Pods
      pods:
        metric:
          name: fibvla_queue_depth
        target:
          type: AverageValue
          averageValue: "4"
    # Open sessions (gauge): new sessions are placed only on ready replicas,
    # so this spreads future load before the queue shows it. Tune to what one
    # replica serves at its control rate (engine.max_sessions = 256 is a hard
    # cap, not a target).
    - type: Pods
      pods:
        metric:
          name: fibvla_sessions
        target:
          type: AverageValue
          averageValue: "32"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # A scale-down drains a replica: new sessions go elsewhere and its open
    # ones get FIBVLA_DRAIN_TIMEOUT_S to finish. Slowly, one at a time.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
