# Voluntary disruptions (node drains, upgrades) keep at least one server answering.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: llmi3d
  labels:
    app.kubernetes.io/name: llmi3d
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: llmi3d
