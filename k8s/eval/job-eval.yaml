apiVersion: batch/v1
kind: Job
metadata:
  name: flowdepth-eval
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: eval
spec:
  completionMode: Indexed
  # N shards; keep FLOWDEPTH_EVAL_SHARDS in the flowdepth-eval ConfigMap equal to this.
  completions: 3
  parallelism: 3
  backoffLimitPerIndex: 2
  ttlSecondsAfterFinished: 604800
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flowdepth
        app.kubernetes.io/component: eval
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: eval
          image: flowdepth:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["/usr/local/bin/flowdepth"]
          args:
            - eval
            - --shard
            - $(JOB_COMPLETION_INDEX)/$(FLOWDEPTH_EVAL_SHARDS)
            - --out
            - /results/$(FLOWDEPTH_EVAL_RUN)/shards/shard-$(JOB_COMPLETION_INDEX)
          envFrom:
            - configMapRef:
                name: flowdepth-eval
          env:
            # Set by the Job controller too; declared so that $(JOB_COMPLETION_INDEX) expands.
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "2"
              memory: 6Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: datasets
              mountPath: /data
              readOnly: true
            - name: results
              mountPath: /results
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: datasets
          persistentVolumeClaim:
            claimName: flowdepth-datasets
            readOnly: true
        - name: results
          persistentVolumeClaim:
            claimName: flowdepth-results
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
