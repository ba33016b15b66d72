env:
  name: cartpole_v1
  id: CartPole-v1
  episodes: 500
  make:
    _target_: gymnasium.make
    id: CartPole-v1
  random_return:
    mean: 22.263
    ci:
    - 19.88
    - 24.871
    episodes: 100
  best_return: null
algo:
  name: dqn
  label: DQN
  colour: tab:blue
buffer:
  name: random
  size: 10000
  alpha: null
  beta: null
  eps: null
  loss_reduction: mean
  sampler:
    _target_: torchrl_dqbs.samplers.BackwardSampler
  lane_sampler: null
  writer: null
logger:
  backend: csv
  project: null
seed: 21000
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
fused: auto
lanes: batched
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
  seed_offset: 1000000
progress: false
paper_best: null
