apiVersion: apps/v1
kind: Deployment
metadata:
  name: flowdepth
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: flowdepth
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flowdepth
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Above the drain timeout (FLOWDEPTH_DRAIN_TIMEOUT_S = 30) plus the preStop pause (5).
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: flowdepth
              app.kubernetes.io/component: server
      containers:
        - name: flowdepth
          image: flowdepth:0.1.0
          imagePullPolicy: IfNotPresent
          # The image's entrypoint is `flowdepth serve`; its flags come from the ConfigMap.
          envFrom:
            - configMapRef:
                name: flowdepth-config
          ports:
            # REST and gRPC share the port (HTTP/1.1 and h2c).
            - name: http
              containerPort: 8080
              protocol: TCP
          # Not live-checked until ready: /readyz turns 200 once the models are loaded and
          # warmed up; up to 60 x 5 s = 5 min for that.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          lifecycle:
            # Let the endpoints controller take the pod out of the Service before SIGTERM.
            preStop:
              sleep:
                seconds: 5
          resources:
            # A request at the default limits (16 targets of 4.19 MP) peaks at about 3.7 GiB
            # (README "How it runs"): the limit holds FLOWDEPTH_WORKERS (2) of them at once.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
