# Example overlay: the service and the sharded evaluation in one namespace, from a
# registry image, with more replicas, 8 shards and bigger pods.
#   kubectl create namespace flowdepth-example
#   kubectl apply -k k8s/overlays/example
#   kubectl -n flowdepth-example wait --for=condition=complete job/flowdepth-eval --timeout=6h
#   kubectl apply -k k8s/overlays/example/merge
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: flowdepth-example
resources:
  - ../../base
  - ../../eval
images:
  - name: flowdepth
    newName: registry.example.com/vision/flowdepth
    newTag: "0.1.0"
patches:
  - path: deployment.yaml
  - path: config.yaml
  - path: eval.yaml
