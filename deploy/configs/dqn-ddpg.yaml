# The DDPG baseline of the paper's DQN comparison (Section 5.1, Fig. 5; appendix C; learner/ddpg.py):
# ResNet-34 actor and critic over the heightmap, a small CNN over the in-hand image, continuous x, y, θ
# scaled to the workspace, g selecting the pick or place output. The action is executed and stored at the
# nearest pixel (3.3 mm) and the nearest 1° of θ (env.theta_bins: 180), both finer than the gripper's
# accuracy, so the executed action is as continuous as the paper's.
# Trained through the same replay, actors and weights as the DQN runs; explores with Gaussian noise
# (agent.ddpg_noise) and the same ε schedule; no demonstrations; actions only above existing objects.
run:
  name: dqn-ddpg
env:
  task: 2s
  action_space: xyt
  theta_bins: 180
model:
  size: paper
agent:
  algorithm: ddpg
  action_mask: objects
  ddpg_noise: 0.1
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
