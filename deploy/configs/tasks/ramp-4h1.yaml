# The ramp-4h1 recipe of `deploy/launch_local.sh --set env.task=ramp-4h1 --minutes 55` on a 2-core CPU: the h4
# recipe (deploy/configs/tasks/h4.yaml) in the 6-DOF action space the ramp tasks need. Measured 2026-12-24
# (docs/experiments.md, "The grip force, and ramp-4h1 again"): greedy 44/50 = 0.88 after 55 minutes with the
# gripper at 40 N per finger (30/50 at the former 5 N; a reduced run of 2000 transitions and 400 pretraining
# updates gave 4/20). deploy/configs/paper-6dof.yaml keeps the paper's recipe.
run:
  name: ramp-4h1
  out_dir: runs
env:
  task: ramp-4h1
  action_space: 6dof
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
