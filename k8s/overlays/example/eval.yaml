# 8 shards, 4 at a time; the ConfigMap's SHARDS follows.
apiVersion: batch/v1
kind: Job
metadata:
  name: flowdepth-eval
spec:
  completions: 8
  parallelism: 4
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: flowdepth-eval
data:
  FLOWDEPTH_EVAL_SHARDS: "8"
