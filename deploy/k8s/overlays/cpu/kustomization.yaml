# A CPU-only cluster: the learner trains on CPU threads (learner.device auto finds no GPU).
# kubectl apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:  # 'resources' in newer kustomize; 'bases' is what kustomize 2.0 (kubectl 1.20) reads
  - ../../base
patchesStrategicMerge:
  - learner-cpu.yaml
