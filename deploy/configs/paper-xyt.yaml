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
  precision: auto  # fp32 on a CUDA learner, as the paper trained (bf16 autocast only on a CPU)
  device: auto
  pretrain_steps: 10000
expert:
  transitions: 50000
actor:
  count: 5
replay:
  # the reference's update ratio (one batch of 32 per step of 5 envs), held within ±0.5 on any hardware by
  # the two-sided limiter: a slow learner holds the actors back, slow actors make the learner wait
  samples_per_insert: 6.4
  spi_error: 0.5
  limit_actors: true
