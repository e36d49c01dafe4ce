# The service's flags (every `flowdepth serve` flag is also a FLOWDEPTH_* variable; see
# README "Service"). Pods read them at start: `kubectl rollout restart deployment/flowdepth`
# after a change.
apiVersion: v1
kind: ConfigMap
metadata:
  name: flowdepth-config
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: server
data:
  FLOWDEPTH_LISTEN: "0.0.0.0:8080"
  FLOWDEPTH_THREADS: "4"
  FLOWDEPTH_WORKERS: "2"
  FLOWDEPTH_QUEUE: "8"
  FLOWDEPTH_DEADLINE_MS: "60000"
  FLOWDEPTH_MAX_REQUEST_BYTES: "67108864"
  FLOWDEPTH_FLOW_PRESET: "medium"
  FLOWDEPTH_LOG_FORMAT: "json"
  # In-flight requests may finish for this long after SIGTERM; the pod's
  # terminationGracePeriodSeconds (45) covers it plus the 5 s preStop pause.
  FLOWDEPTH_DRAIN_TIMEOUT_S: "30"
