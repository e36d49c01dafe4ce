# The merge Job of the example overlay (apply once job/flowdepth-eval is complete).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: flowdepth-example
resources:
  - ../../../eval-merge
images:
  - name: flowdepth
    newName: registry.example.com/vision/flowdepth
    newTag: "0.1.0"
