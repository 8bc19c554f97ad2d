# More replicas while frames wait: the average render queue depth per pod
# (voxlight_queue_depth from /metrics, scraped by Prometheus and served to the
# autoscaler by prometheus-adapter with prometheus-adapter-values.yaml).
# The router lists maxReplicas pods; python deploy/router.py k8s after changing it.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: voxlight
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: StatefulSet
    name: voxlight
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: voxlight_queue_depth
        target:
          type: AverageValue
          averageValue: "2"               # frames waiting per replica
  behavior:
    scaleUp:                              # a GPU node may take minutes to arrive
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
    scaleDown:                            # each change moves ~1/N of the volumes to cold caches
      stabilizationWindowSeconds: 900
      policies:
        - type: Pods
          value: 1
          periodSeconds: 600
