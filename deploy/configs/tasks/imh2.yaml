# The imh2 recipe of `deploy/launch_local.sh --set env.task=imh2 --minutes 55` on a 2-core CPU: the h4 recipe
# (deploy/configs/tasks/h4.yaml) unchanged. Measured 2026-12-24 (docs/experiments.md, "imh2 with the h4
# recipe"): greedy 22/50 after 55 minutes, where 2000 transitions and 600 pretraining updates (a reduced
# run) gave 0/30; with the gripper at 40 N per finger (was 5 N) one run gave 13/50 ("The grip force, and
# ramp-4h1 again"). deploy/configs/paper-xyt.yaml keeps the paper's recipe.
run:
  name: imh2
  out_dir: runs
env:
  task: imh2
  action_space: xyt
model:
  architecture: asrse3
  size: compact
  width: 0.25
agent:
  algorithm: sdqfd
  margin_weight: 1.0
learner:
  lr: 1.0e-3
  pretrain_steps: 4000
  weights_every: 25
  target_update: 100
  checkpoint_seconds: 60
replay:
  min_size: 32
expert:
  transitions: 10000
actor:
  count: 2
