env:
  name: cartpole_v1
  id: CartPole-v1
  episodes: 500
algo:
  name: dqn
buffer:
  name: random
  size: 10000
logger:
  backend: csv
seed: 3000
backward_steps: 3
batch_size: 128
lr: 0.00025
frames_per_batch: 1000
updates_per_batch: 100
target_update_interval: 50
gamma: 0.99
episodes: 1000000
frames: 100000
device: cpu
resume: auto
fused: true
compile: false
network:
  num_cells:
  - 120
  - 84
exploration:
  eps_init: 1.0
  eps_decay: 0.95
  eps_end: 0.05
  annealing_frames: 50000
eval:
  interval: 10
  episodes: 5
  gamma: 0.999
progress: false
