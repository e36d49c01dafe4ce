# Datasets (read by every shard: ReadOnlyMany) and results (written by all shards at once:
# ReadWriteMany, e.g. NFS or CephFS). Adjust storageClassName/size to the cluster.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: flowdepth-datasets
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: eval
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: flowdepth-results
  labels:
    app.kubernetes.io/name: flowdepth
    app.kubernetes.io/component: eval
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
