device: null
env:
  env_name: CartPole-v1
collector:
  total_frames: 100000
  frames_per_batch: 1000
  eps_start: 1.0
  eps_end: 0.05
  annealing_frames: 50000
  init_random_frames: 10000
buffer:
  buffer_size: 10000
  batch_size: 128
logger:
  backend: csv
  project_name: torchrl_example_dqn
  group_name: null
  exp_name: DQN
  test_interval: 10000
  num_test_episodes: 5
  video: false
checkpoint:
  path: null
  interval: 0
  format: archive
  strict: error
  resume: false
  include_replay_buffer: true
optim:
  lr: 0.00025
  max_grad_norm: 10
loss:
  gamma: 0.99
  hard_update_freq: 50
  num_updates: 99
compile:
  compile: false
  compile_mode: null
  cudagraphs: false
