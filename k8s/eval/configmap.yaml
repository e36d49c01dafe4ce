# What to evaluate (`flowdepth eval` flags as FLOWDEPTH_EVAL_* variables). RUN names the
# results folder; SHARDS must equal the Job's completions.
apiVersion: v1
kind: ConfigMap
metadata:
  name: flowdepth-eval
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: eval
data:
  FLOWDEPTH_EVAL_RUN: "redkitchen-200-299"
  FLOWDEPTH_EVAL_SHARDS: "3"
  FLOWDEPTH_EVAL_FORMAT: "seven_scenes"
  FLOWDEPTH_EVAL_ROOT: "/data/seven_scenes/redkitchen"
  FLOWDEPTH_EVAL_FRAMES: "200..300"
  FLOWDEPTH_EVAL_PROGRESS: "plain"
  FLOWDEPTH_FLOW_PRESET: "medium"
  FLOWDEPTH_THREADS: "2"
