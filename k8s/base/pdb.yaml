apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: flowdepth
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: flowdepth
      app.kubernetes.io/component: server
