env:
  name: cartpole
  id: CartPole-v0
  episodes: 200
  make:
    _target_: gymnasium.make
    id: CartPole-v0
  random_return:
    mean: 22.263
    ci:
    - 19.88
    - 24.871
    episodes: 100
  best_return:
    value: 181.35117052136425
    source: 'exact: 200 steps of +1 at gamma 0.999'
algo:
  name: dqbs
  steps: 3
  chain: true
  loss:
    _target_: torchrl.objectives.DQNLoss
    delay_value: true
  backward_loss:
    _target_: torchrl_dqbs.objectives.SARSALoss
    delay_value: false
  sampler: null
  transform: null
  label: DQBS
  colour: tab:red
buffer:
  name: prioritized
  size: 100000
  alpha: 0.5
  beta: 0.01
  eps: 1.0e-06
  loss_reduction: mean
  sampler:
    _target_: torchrl_dqbs.samplers.PrioritizedBackwardSampler
    max_capacity: 100000
    alpha: 0.5
    beta: 1.0
    eps: 1.0e-06
  writer: null
logger:
  backend: csv
  project: null
seed: 1003
backward_steps: 3
batch_size: 64
lr: 0.002
frames_per_batch: 1
updates_per_batch: 1
replay_start_frames: null
target_update_interval: null
gamma: 0.99
episodes: 200
frames: null
device: cpu
resume: auto
compile: false
network:
  _target_: torchrl.modules.MLP
  num_cells:
  - 64
  - 64
  activation_class:
    _target_: hydra.utils.get_class
    path: torch.nn.ReLU
exploration:
  eps_init: 0.8
  eps_decay: 0.95
  eps_end: 0.05
  annealing_frames: null
eval:
  interval: 5
  episodes: 5
  gamma: 0.999
  seed_offset: 1000000
progress: false
paper_best: null
