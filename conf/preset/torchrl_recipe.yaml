# @package _global_
# TorchRL's DQN recipe's update schedule (its sota-implementations/dqn CartPole config) in
# place of the paper's: collect 1000 frames, then 100 iterations of 128 transitions each,
# the target copied every 50 iterations, lr 2.5e-4, its network and buffer size:
#   python train.py env=cartpole_v1 +preset=torchrl_recipe algo=dqbs
# A DQBS iteration is a chain of backward_steps gradient steps of batch_size // backward_steps
# rows (the paper's definition), so it consumes the transitions of one DQN update.
# Keys given on the command line still win over these.
frames_per_batch: 1000
updates_per_batch: 100
batch_size: 128
target_update_interval: 50
lr: 2.5e-4
network:
  num_cells: [120, 84]
buffer:
  size: 10000
exploration:
  eps_init: 1.0
  eps_end: 0.05
  annealing_frames: 250000
