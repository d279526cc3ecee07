# The FCN DQN baseline of the paper's DQN comparison (Section 5.1, Fig. 5): one U-Net over 8 rotated copies of
# the heightmap (the q1 net of ASRSE3), otherwise as dqn-asrse3.yaml: no demonstrations, ε 0.5 → 0 over the
# run's first 20k self-play episodes, actions only above existing objects. x-y-θ only.
run:
  name: dqn-fcn
env:
  task: 2s
  action_space: xyt
model:
  architecture: fcn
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
