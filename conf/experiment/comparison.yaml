# @package _global_
# The paper's Figure 2: 4 algorithms x 2 buffers x the paper's 4 seeds, on one env per call
#   python train.py -m +experiment=comparison env=cartpole
# or all three: env=cartpole,acrobot,mountaincar. More seeds: seed=227,222,1003,1123,1,2
defaults:
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/comparison
  sweeper:
    params:
      algo: dqn,multibatch_dqn,backward_dqn,dqbs
      buffer: random,prioritized
      seed: 227,222,1003,1123
