# The README's default run: 2s (two-cube stacking) in the x-y-θ action space with the compact network on
# CPU, sized so that a newcomer sees the success rate climb within ~10 minutes on a 2-core machine.
# Two departures from the paper recipe (deploy/configs/paper-xyt.yaml keeps it), both for a short CPU run:
# a quarter-width network and a 20× learning rate (1e-3 instead of 5e-5); measured here (AMD EPYC, 2 vCPUs,
# 2026-12-21), 100 pretraining steps then give 20/20 greedy successes on 2s, so self-play starts within ~3 min.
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
expert:
  transitions: 2000
actor:
  count: 2
