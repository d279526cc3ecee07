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
  pretrain_steps: 10000
expert:
  transitions: 50000
actor:
  count: 5
