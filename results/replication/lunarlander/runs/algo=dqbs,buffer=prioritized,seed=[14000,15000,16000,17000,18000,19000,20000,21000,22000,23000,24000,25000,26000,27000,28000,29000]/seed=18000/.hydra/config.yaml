env:
  name: lunarlander
  id: LunarLander-v3
  episodes: 400
  make:
    _target_: gymnasium.make
    id: LunarLander-v3
  random_return:
    mean: -199.863
    ci:
    - -220.768
    - -179.491
    episodes: 100
  best_return: null
algo:
  name: dqbs
  label: DQBS
  colour: tab:red
buffer:
  name: prioritized
  size: 50000
  alpha: 0.5
  beta: 0.01
  eps: 1.0e-06
  loss_reduction: mean
  sampler:
    _target_: torchrl_dqbs.samplers.PrioritizedBackwardSampler
    max_capacity: 50000
    alpha: 0.5
    beta: 1.0
    eps: 1.0e-06
  lane_sampler: null
  writer: null
logger:
  backend: csv
  project: null
seed: 18000
backward_steps: 3
batch_size: 128
lr: 0.00063
frames_per_batch: 4
updates_per_batch: 1
target_update_interval: 250
gamma: 0.99
episodes: 200
frames: null
device: cpu
resume: auto
fused: auto
lanes: batched
compile: false
network:
  num_cells:
  - 128
  - 128
exploration:
  eps_init: 1.0
  eps_decay: 0.95
  eps_end: 0.1
  annealing_frames: 12000
eval:
  interval: 20
  episodes: 5
  gamma: 1.0
  seed_offset: 1000000
progress: false
paper_best: null
