# @package _global_
# Beyond the paper: LunarLander-v3 (gymnasium's Box2D extra), DQN and DQBS with both buffers,
# 16 seeds a cell, each cell one job that trains its 16 seeds as lanes:
#   python train.py -m +experiment=lunarlander
# The paper's settings are for 200-step classic-control tasks. These are a standard DQN setup
# for LunarLander (Nature-DQN's update every 4 frames; the lr, batch, buffer, target interval
# and exploration of widely used tuned DQN settings for this task), and the same for DQBS:
# backward_steps 3 turns each update into a chain of 3 steps of 42 rows. The score is the
# usual undiscounted return (200: solved). results/README.md says why each value.
defaults:
  - override /env: lunarlander
  - override /hydra/launcher: joblib
episodes: 200   # the committed runs' length (results/README.md says why)
lr: 6.3e-4
batch_size: 128
frames_per_batch: 4
updates_per_batch: 1
target_update_interval: 250
network:
  num_cells: [128, 128]
buffer:
  size: 50000
exploration:
  eps_init: 1.0
  eps_end: 0.1
  annealing_frames: 12000
eval:
  interval: 20   # greedy episodes last up to 1000 steps: evaluations every 10 took a third of the time
  episodes: 5
  gamma: 1.0
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/lunarlander
  sweeper:
    params:
      algo: dqn,dqbs
      buffer: random,prioritized
      seed: "[227,222,1003,1123,2000,3000,4000,5000,6000,7000,8000,9000,10000,11000,12000,13000]"
