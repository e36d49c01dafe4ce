apiVersion: apps/v1
kind: Deployment
metadata:
  name: flowdepth
spec:
  replicas: 3
  template:
    spec:
      containers:
        - name: flowdepth
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "8"
              memory: 8Gi
