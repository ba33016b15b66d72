# @package _global_
# Beyond the paper: DQN against DQBS under TorchRL's DQN recipe schedule (+preset=torchrl_recipe)
# on CartPole-v1, with the recipe's uniform replay, 16 seeds a cell, each cell one job of 16 lanes:
#   python train.py -m +experiment=torchrl_recipe
# The recipe's budget is 500k frames with epsilon annealed over the first 250k. Here each seed
# trains 100k frames with epsilon annealed over the first 50k (the same shape, 5x shorter), for
# compute: a lane of a 16-lane job costs a few hundred microseconds a frame on this machine.
# The frame budget ends the runs (`episodes` is set out of its way).
defaults:
  - /preset: torchrl_recipe
  - override /env: cartpole_v1
  - override /hydra/launcher: joblib
frames: 100000
episodes: 1000000
exploration:
  annealing_frames: 50000
eval:
  interval: 10   # greedy episodes last up to 500 steps
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/torchrl_recipe
  sweeper:
    params:
      algo: dqn,dqbs
      buffer: random
      seed: "[227,222,1003,1123,2000,3000,4000,5000,6000,7000,8000,9000,10000,11000,12000,13000]"
