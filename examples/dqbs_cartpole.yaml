# TorchRL's sota-implementations/dqn/config_cartpole.yaml, for DQBS (the lines marked DQBS;
# TorchRL's checkpoint and compile sections are left out, as in dqbs_cartpole.py).
device: null

# Environment
env:
  env_name: CartPole-v1

# collector
collector:
  total_frames: 500_100
  frames_per_batch: 1000
  eps_start: 1.0
  eps_end: 0.05
  annealing_frames: 250_000
  init_random_frames: 10_000

# buffer
buffer:
  buffer_size: 10_000
  batch_size: 128
  backward_steps: 3  # DQBS: gradient steps per iteration, one Bellman step and 2 SARSA steps

# logger
logger:
  backend: csv  # DQBS: TorchRL's recipe logs to wandb; csv needs no account
  project_name: torchrl_example_dqbs
  group_name: null
  exp_name: DQBS
  test_interval: 50_000
  num_test_episodes: 5

# Optim
optim:
  lr: 2.5e-4
  max_grad_norm: 10

# loss
loss:
  gamma: 0.99
  hard_update_freq: 50
  num_updates: 99  # DQBS: a multiple of buffer.backward_steps (TorchRL's recipe: 100)

hydra:
  job:
    chdir: true
