# The paper's 6-DOF recipe on a ramp task: reference-size networks, 3-channel in-hand projections.
run:
  name: paper-6dof
env:
  task: ramp-h3
  action_space: 6dof
model:
  size: paper
agent:
  algorithm: sdqfd
learner:
  precision: auto  # fp32 on a CUDA learner, as the paper trained (bf16 autocast only on a CPU)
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
