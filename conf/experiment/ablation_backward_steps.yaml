# @package _global_
# The paper's Figure 4: DQBS with backward_steps 1, 3, 5, 10 (1 is DQN), both buffers.
#   python train.py -m +experiment=ablation_backward_steps env=cartpole
defaults:
  - override /algo: dqbs
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/ablation_backward_steps
  sweeper:
    params:
      buffer: random,prioritized
      backward_steps: 1,3,5,10
      seed: 227,222,1003,1123
