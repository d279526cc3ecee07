# Table 1a / Fig. 6 (and appendix F's Fig. 11) of the paper (Section 5.2): SDQfD vs DQfD vs ADET vs DQN (with
# pretraining) vs BC, each with the ASRSE3 and the FCN Q representation, on 5H1, H4, ImDis and ImRan, x-y-θ,
# flat workspace. 50k expert transitions, 10k pretraining steps, then 50k self-play episodes (half of each
# batch expert); BC trains 50k steps on the expert data and is only evaluated (appendix E: "BC methods are
# trained for 50k training steps using the expert transitions and tested for 1000 episodes"; selfplay: false
# runs asrse3 pretrain, then asrse3 eval). 4 seeds, moving average of
# 1000 episodes. The table's values are "average reward after 49k training episodes" (Table 1a; its first
# column, printed "H1", is 5H1).
title: "Table 1a / Fig. 6: SDQfD vs DQfD vs ADET vs DQN vs BC, ASRSE3 and FCN (x-y-θ)"
tasks: [5h1, h4, imdis, imran]
seeds: [0, 1, 2, 3]
episodes: 50000
pretrain_steps: 10000
expert_transitions: 50000
eval_episodes: 1000
window: 1000
min_width: 0.125
algorithms:
  - {name: asrse3-sdqfd, label: ASRSE3 SDQfD, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=sdqfd]}
  - {name: fcn-sdqfd, label: FCN SDQfD, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=sdqfd, model.architecture=fcn]}
  - {name: asrse3-dqfd, label: ASRSE3 DQfD, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=dqfd]}
  - {name: fcn-dqfd, label: FCN DQfD, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=dqfd, model.architecture=fcn]}
  - {name: asrse3-adet, label: ASRSE3 ADET, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=adet]}
  - {name: fcn-adet, label: FCN ADET, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=adet, model.architecture=fcn]}
  - {name: asrse3-dqn, label: ASRSE3 DQN (pretrained), config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=dqn]}
  - {name: fcn-dqn, label: FCN DQN (pretrained), config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=dqn, model.architecture=fcn]}
  - {name: asrse3-bc, label: ASRSE3 BC, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=bc], pretrain_steps: 50000, selfplay: false}
  - {name: fcn-bc, label: FCN BC, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=bc, model.architecture=fcn], pretrain_steps: 50000, selfplay: false}
paper:
  source: "Table 1a (average reward after 49k training episodes); DQN and BC appear only as curves in Fig. 6"
  values:
    asrse3-sdqfd: {5h1: 0.993, h4: 0.930, imdis: 0.939, imran: 0.763}
    fcn-sdqfd: {5h1: 0.984, h4: 0.930, imdis: 0.928, imran: 0.781}
    asrse3-dqfd: {5h1: 0.954, h4: 0.871, imdis: 0.871, imran: 0.608}
    fcn-dqfd: {5h1: 0.699, h4: 0.658, imdis: 0.803, imran: 0.515}
    asrse3-adet: {5h1: 0.914, h4: 0.727, imdis: 0.906, imran: 0.666}
    fcn-adet: {5h1: 0.954, h4: 0.914, imdis: 0.904, imran: 0.720}
