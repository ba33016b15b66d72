# @package _global_
# The paper's Figure 3: DQBS with replay sizes 1e2..1e5, both buffers.
#   python train.py -m +experiment=ablation_buffer_size env=cartpole
defaults:
  - override /algo: dqbs
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/ablation_buffer_size
  sweeper:
    params:
      buffer: random,prioritized
      buffer.size: 100,1000,10000,100000
      seed: 227,222,1003,1123
