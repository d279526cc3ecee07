# A cluster with NVIDIA GPUs (the NVIDIA device plugin advertises nvidia.com/gpu): the learner and each
# inference server ask for one GPU and tolerate the usual GPU-node taint; the actors run in remote mode
# (config.yaml: actor.inference remote) on CPU nodes and ask the inference servers for their actions.
# kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:  # 'resources' in newer kustomize; 'bases' is what kustomize 2.0 (kubectl 1.20) reads
  - ../../base
resources:
  - inference.yaml
patchesStrategicMerge:
  - learner-gpu.yaml
configMapGenerator:
  - name: asrse3-config
    behavior: replace
    files:
      - config.yaml
