env:
  name: mountaincar
  id: MountainCar-v0
  episodes: 400
algo:
  name: backward_dqn
buffer:
  name: prioritized
  size: 100000
  alpha: 0.5
  beta: 0.01
  eps: 1.0e-06
logger:
  backend: csv
seed: 7000
backward_steps: 3
batch_size: 64
lr: 0.002
gamma: 0.99
episodes: 400
device: cpu
resume: auto
fused: true
compile: false
network:
  num_cells:
  - 64
  - 64
exploration:
  eps_init: 0.8
  eps_decay: 0.95
  eps_end: 0.05
eval:
  interval: 5
  episodes: 5
  gamma: 0.999
progress: false
