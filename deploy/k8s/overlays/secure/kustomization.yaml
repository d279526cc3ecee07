# The secure profile (docs/security.md) on the gpu overlay: the router runs the TLS-only, default-deny config
# router.json5 from its Secret; every pod needs its role's Secret asrse3-credentials-<role> (no longer
# optional) and authenticates as its role's user; the run config turns the profile on. Actors become a
# StatefulSet with fixed ids (the pod ordinal) because each actor id has its own user and certificate.
# Make the Secrets first (docs/cluster.md), then: kubectl apply -k deploy/k8s/overlays/secure
# For a CPU-only cluster: bases ../cpu and a config.yaml without actor.inference remote.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
bases:  # 'resources' in newer kustomize; 'bases' is what kustomize 2.0 (kubectl 1.20) reads
  - ../gpu
resources:
  - actors.yaml
patchesStrategicMerge:
  - router-secure.yaml
  - credentials-required.yaml
  - actors-deployment-removed.yaml
configMapGenerator:
  - name: asrse3-config
    behavior: replace
    files:
      - config.yaml
