# Combines the shards of k8s/eval into /results/<run>/merged once the Indexed Job is
# complete: `kubectl wait --for=condition=complete job/flowdepth-eval` first. It refuses to
# merge while a shard is missing.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - job-merge.yaml
