# Scale on CPU (metrics-server) and, where prometheus-adapter serves it, on the queue depth the
# server exports at /metrics (llmi3d_queue_depth): the larger of the two proposals wins.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: llmi3d
  labels:
    app.kubernetes.io/name: llmi3d
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: llmi3d
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
    - type: Pods
      pods:
        metric:
          name: llmi3d_queue_depth
        target:
          type: AverageValue
          averageValue: "8"
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
