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
            # 4 workers x about 3.7 GiB for a request at the default limits.
            limits:
              cpu: "8"
              memory: 16Gi
