# The run config every pod reads (ConfigMap asrse3-config, at /etc/asrse3/config/config.yaml): the README's
# default run (deploy/configs/default.yaml) with the cluster's transport and storage. tests/test_k8s.py
# checks that it differs from that file only in the keys a launcher sets (docs/cluster.md).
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
transport:
  mode: client
  connect: ["tcp/asrse3-router:7447"]
  shared_memory: false  # pods do not share /dev/shm
