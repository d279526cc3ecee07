# A cluster with NVIDIA GPUs (the NVIDIA device plugin advertises nvidia.com/gpu): the learner asks for one
# GPU and tolerates the usual GPU-node taint; everything else runs on CPU nodes.
# kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:  # 'resources' in newer kustomize; 'bases' is what kustomize 2.0 (kubectl 1.20) reads
  - ../../base
patchesStrategicMerge:
  - learner-gpu.yaml
