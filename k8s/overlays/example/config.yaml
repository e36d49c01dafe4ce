apiVersion: v1
kind: ConfigMap
metadata:
  name: flowdepth-config
data:
  FLOWDEPTH_THREADS: "8"
  FLOWDEPTH_WORKERS: "4"
  FLOWDEPTH_QUEUE: "16"
