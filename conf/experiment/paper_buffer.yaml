# @package _global_
# The paper code's prioritized replay (its eviction, weights and loss), reproduced to test whether it
# explains the paper's DQN results; DQN and DQBS at the 16 seeds of comparison_16_seeds, each
# cell one job whose 16 seeds train one by one (lanes cannot batch this buffer's writer).
#   python train.py -m +experiment=paper_buffer env=acrobot hydra.launcher.n_jobs=2
defaults:
  - override /buffer: paper_prioritized
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/paper_buffer
  sweeper:
    params:
      algo: dqn,dqbs
      seed: "[227,222,1003,1123,2000,3000,4000,5000,6000,7000,8000,9000,10000,11000,12000,13000]"
