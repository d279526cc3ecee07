# Vanilla ASRSE3 DQN of the paper's DQN comparison (Section 5.1, Fig. 5): no demonstrations (no expert
# table, no pretraining), ε-greedy from 0.5 to 0 over the run's first 20k self-play episodes (the schedule
# follows the run's episode count, so restarted actors continue it), and every pick and place restricted to
# pixels above an existing object (agent.action_mask). x-y-θ, flat workspace. Paper sizes for a GPU
# learner; `asrse3 experiment fig5-dqn --scale S` runs a reduced version on a CPU.
run:
  name: dqn-asrse3
env:
  task: 2s
  action_space: xyt
model:
  architecture: asrse3
  size: paper
agent:
  algorithm: dqn
  action_mask: objects
learner:
  pretrain_steps: 0
replay:
  expert_fraction: 0.0
  min_size: 1000  # the authors' training_offset: no update before 1000 self-play transitions are stored
actor:
  count: 5
  epsilon_start: 0.5
  epsilon_end: 0.0
  epsilon_episodes: 20000
