# @package _global_
# Prioritized DQBS with priority exponents 0.2, 0.4, 0.6.
#   python train.py -m +experiment=ablation_alpha env=cartpole
defaults:
  - override /algo: dqbs
  - override /buffer: prioritized
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/ablation_alpha
  sweeper:
    params:
      buffer.alpha: 0.2,0.4,0.6
      seed: 227,222,1003,1123
