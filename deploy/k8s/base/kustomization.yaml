# asrse3 on Kubernetes (docs/cluster.md): router Deployment + Service, replay StatefulSet with its log on a
# PersistentVolumeClaim, learner Deployment with its checkpoint on a volume, actors as a Deployment scaled
# with `kubectl scale`, the run config as a ConfigMap and credentials as Secrets mounted as files.
# Render an overlay, not the base: kubectl apply -k deploy/k8s/overlays/cpu (or gpu).
# Written for kustomize 2.0 (kubectl 1.20, Debian's kubernetes-client) and later.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
commonLabels:
  app.kubernetes.io/part-of: asrse3
resources:
  - router.yaml
  - replay.yaml
  - learner.yaml
  - actors.yaml
configMapGenerator:
  - name: asrse3-config
    files:
      - config.yaml
images:
  - name: asrse3
    newName: asrse3
    newTag: latest
