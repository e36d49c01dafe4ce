apiVersion: batch/v1
kind: Job
metadata:
  name: flowdepth-eval-merge
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: eval
spec:
  backoffLimit: 2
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
        - name: merge
          image: flowdepth:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["/usr/local/bin/flowdepth"]
          # A folder without metrics.json stands for its sub-folders: all shards.
          args:
            - eval
            - merge
            - /results/$(FLOWDEPTH_EVAL_RUN)/shards
            - --out
            - /results/$(FLOWDEPTH_EVAL_RUN)/merged
          env:
            - name: FLOWDEPTH_EVAL_RUN
              valueFrom:
                configMapKeyRef:
                  name: flowdepth-eval
                  key: FLOWDEPTH_EVAL_RUN
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # The report's panels show the target images: the dataset at the same path.
            - name: datasets
              mountPath: /data
              readOnly: true
            - name: results
              mountPath: /results
      volumes:
        - name: datasets
          persistentVolumeClaim:
            claimName: flowdepth-datasets
            readOnly: true
        - name: results
          persistentVolumeClaim:
            claimName: flowdepth-results
