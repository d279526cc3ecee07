# The paper's x-y-θ recipe (docs/method.md §5) for a GPU learner: reference-size networks, 10k pretraining
# steps on 50k expert transitions, then self-play. Change env.task to 4s, 5h1, h4, imdis, imran, ...
run:
  name: paper-xyt
env:
  task: 5h1
  action_space: xyt
model:
  size: paper
agent:
  algorithm: sdqfd
learner:
  device: auto
  pretrain_steps: 10000
expert:
  transitions: 50000
actor:
  count: 5
