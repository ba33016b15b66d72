# @package _global_
# Prioritized DQBS with importance-sampling annealing rates 1e-2, 1e-3, 1e-4.
#   python train.py -m +experiment=ablation_beta env=cartpole
defaults:
  - override /algo: dqbs
  - override /buffer: prioritized
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/ablation_beta
  sweeper:
    params:
      buffer.beta: 1e-2,1e-3,1e-4
      seed: 227,222,1003,1123
