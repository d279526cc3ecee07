# Fig. 7 of the paper (Section 5.3): ASRSE3 SDQfD vs DQfD vs ADET in the 6-DOF action space on the ramp
# workspace, tasks ImH2, H3, 4H1, ImH3 and H4 (FCN is infeasible in 6-DOF). 50k expert transitions, 10k
# pretraining steps, 50k self-play episodes, 4 seeds, moving average of 1000 episodes. Curves only.
title: "Fig. 7: ASRSE3 SDQfD vs DQfD vs ADET, 6-DOF, ramp workspace"
tasks: [ramp-imh2, ramp-h3, ramp-4h1, ramp-imh3, ramp-h4]
seeds: [0, 1, 2, 3]
episodes: 50000
pretrain_steps: 10000
expert_transitions: 50000
eval_episodes: 1000
window: 1000
min_width: 0.125
algorithms:
  - {name: asrse3-sdqfd, label: ASRSE3 SDQfD, config: deploy/configs/paper-6dof.yaml, set: [agent.algorithm=sdqfd]}
  - {name: asrse3-dqfd, label: ASRSE3 DQfD, config: deploy/configs/paper-6dof.yaml, set: [agent.algorithm=dqfd]}
  - {name: asrse3-adet, label: ASRSE3 ADET, config: deploy/configs/paper-6dof.yaml, set: [agent.algorithm=adet]}
paper:
  source: "Fig. 7 (curves only): SDQfD outperforms all baselines in all five tasks, more so on the harder ones"
  notes:
    asrse3-sdqfd: {ramp-imh2: best, ramp-h3: best, ramp-4h1: best, ramp-imh3: best, ramp-h4: best}
