# The run config of the gpu overlay (replaces base/config.yaml in the ConfigMap asrse3-config): the base's,
# with the actors in remote mode, asking the inference servers (inference.yaml, on the GPU) for actions.
# tests/test_k8s.py checks that it differs from base/config.yaml only in actor.inference.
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
  connect: ["tcp/asrse3-router:7447"]
  shared_memory: false  # pods do not share /dev/shm
