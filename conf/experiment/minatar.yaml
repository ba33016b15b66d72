# @package _global_
# Beyond the paper: MinAtar (Young and Tian 2019; the minatar extra), Breakout and Space
# Invaders, DQN against DQBS, 16 seeds a cell, with the MinAtar paper's DQN settings except its
# budget (5M frames; here 250,000 frames a run, for compute: docs/training.md#minatar):
#   python train.py -m +experiment=minatar
# The network is the MinAtar paper's (network=convnet), which lanes cannot stack: each cell's
# job trains its 16 seeds one after another, each a single run in seed=<s>/.
# From the MinAtar paper's DQN: batch 32, replay 100k, replay start 5,000 frames, one iteration
# a frame, the target copied every 1,000 iterations, epsilon 1.0 to 0.1 linearly over 100k
# frames (here from frame 0; MinAtar acts uniformly at random for its replay start and anneals
# after it), gamma 0.99, step size 2.5e-4 (with Adam, the trainer's optimizer, as TorchRL's DQN
# Atari recipe does; MinAtar's is centered RMSprop), and the squared TD error (MinAtar's is
# Huber). DQBS: backward_steps 3, each iteration a chain of 3 steps of 10 rows. The score is the
# undiscounted return of greedy episodes.
defaults:
  - override /network: convnet
  - override /hydra/launcher: joblib
frames: 250000
batch_size: 32
lr: 2.5e-4
replay_start_frames: 5000
target_update_interval: 1000
buffer:
  size: 100000
exploration:
  eps_init: 1.0
  eps_end: 0.1
  annealing_frames: 100000
eval:
  interval: 50   # episodes; 5 greedy episodes each
  episodes: 5
  gamma: 1.0
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/minatar
  sweeper:
    params:
      env: minatar_breakout,minatar_space_invaders
      algo: dqn,dqbs
      buffer: random
      # spaced by 10**7: a run's episode seeds (seed + episode) and evaluation seeds
      # (seed + 10**6 + ...) stay apart from every other run's over its thousands of episodes
      seed: "[10000000,20000000,30000000,40000000,50000000,60000000,70000000,80000000,90000000,100000000,110000000,120000000,130000000,140000000,150000000,160000000]"
