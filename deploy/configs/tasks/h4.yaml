# The h4 recipe of `deploy/launch_local.sh --set env.task=h4 --minutes 55` on a 2-core CPU: the default run's
# compact network and lr, with what the h4 measurements favoured (docs/experiments.md, "h4 on two cores"):
# 10 000 expert transitions, a 10x margin weight (the imitation term fits the expert's picks and places
# faster per update), and 4000 pretraining updates (about 10 min on the learner's two threads on an AVX-512
# CPU, 25-30 min on an AVX2-only one), then self-play for the rest.
# deploy/configs/paper-xyt.yaml keeps the paper's recipe.
run:
  name: h4
  out_dir: runs
env:
  task: h4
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
