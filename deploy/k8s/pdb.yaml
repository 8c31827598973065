# Voluntary disruptions (node drains, upgrades) keep one server serving, and take workers
# one at a time (each finishes or hands back its job).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: flyscan-server
  namespace: flyscan
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: flyscan
      app.kubernetes.io/component: server
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: flyscan-worker
  namespace: flyscan
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: flyscan
      app.kubernetes.io/component: worker
