# The run config of the secure overlay (replaces the ConfigMap asrse3-config): the gpu overlay's, with the
# secure profile on (docs/security.md): TLS to the router's Service name (in its certificate: asrse3 certs
# --router-host asrse3-router), and each pod's credentials in its role's Secret at /etc/asrse3/credentials.
# Every role picks its own user (replay, learner, inference, actor-<id>). tests/test_k8s.py checks the keys.
run:
  name: default
  out_dir: runs
env:
  task: 2s
  action_space: xyt
model:
  architecture: asrse3
  size: compact
  width: 0.25
agent:
  algorithm: sdqfd
learner:
  lr: 1.0e-3
  pretrain_steps: 100
  weights_every: 25
  target_update: 100
  checkpoint_seconds: 60
replay:
  min_size: 32
  storage_dir: /var/lib/asrse3/replay/log
  expert_path: /var/lib/asrse3/replay/expert/2s-xyt-2000.expert
expert:
  transitions: 2000
actor:
  count: 2
  inference: remote  # the inference StatefulSet answers; actors hold no networks nor weights
transport:
  mode: client
  connect: ["tls/asrse3-router:7447"]
  shared_memory: false  # pods do not share /dev/shm (and the secure profile turns it off)
  security:
    enabled: true
    dir: /etc/asrse3/credentials
