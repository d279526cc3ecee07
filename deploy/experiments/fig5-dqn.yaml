# Fig. 5 of the paper (Section 5.1): ASRSE3 DQN vs FCN DQN vs DDPG on 2S, 4S and H2, x-y-θ, flat workspace,
# no demonstrations, ε 0.5 → 0 over the run's first 20k self-play episodes, every pick and place restricted to
# pixels above an existing object (agent.action_mask: objects). 4 seeds, moving average of 1000 episodes.
# The paper gives curves, not numbers: its words are the table's reference. The episode budget (50k, the
# self-play length of appendix E) is our choice; the figure's x range is not given in the text.
title: "Fig. 5: ASRSE3 DQN vs FCN DQN vs DDPG (no demonstrations, actions above objects)"
tasks: [2s, 4s, h2]
seeds: [0, 1, 2, 3]
episodes: 50000
pretrain_steps: 0
expert_transitions: 0
eval_episodes: 1000
window: 1000
min_width: 0.125
algorithms:
  - {name: asrse3-dqn, label: ASRSE3 DQN, config: deploy/configs/dqn-asrse3.yaml}
  - {name: fcn-dqn, label: FCN DQN, config: deploy/configs/dqn-fcn.yaml}
  - {name: ddpg, label: DDPG, config: deploy/configs/dqn-ddpg.yaml}
paper:
  source: "Section 5.1 and Fig. 5 (curves only; the text's reading of them below)"
  notes:
    asrse3-dqn: {2s: solves, 4s: solves (highest final value), h2: solves (fastest)}
    fcn-dqn: {2s: solves nearly all, 4s: fails a significant fraction, h2: solves nearly all}
    ddpg: {2s: solves, 4s: fails, h2: fails}
