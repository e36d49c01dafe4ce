# flowdepth service: Deployment, Service (HTTP and gRPC), HPA, PDB and the ConfigMap of its
# FLOWDEPTH_* flags. Render with `kubectl kustomize k8s/base` (or k8s/render.py).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
