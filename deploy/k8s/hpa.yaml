# Optional: workers scaled on the queue's depth. Needs Prometheus scraping the server's
# /metrics with the operator token (the queue's figures are the operator's) and
# prometheus-adapter serving `flyscan_queue_depth` as an external metric.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: flyscan-worker
  namespace: flyscan
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: flyscan-worker
  minReplicas: 1
  maxReplicas: 16
  metrics:
    - type: External
      external:
        metric:
          name: flyscan_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 600
