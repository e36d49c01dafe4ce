# A sharded evaluation: an Indexed Job of N pods, pod i running
# `flowdepth eval ... --shard i/N --out /results/<run>/shards/shard-i` onto a shared
# PersistentVolumeClaim; then k8s/eval-merge combines the shards. The dataset is read from
# a second claim (filled beforehand; see README "Deploy").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - pvc.yaml
  - configmap.yaml
  - job-eval.yaml
