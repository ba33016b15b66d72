env:
  name: mountaincar
  id: MountainCar-v0
  episodes: 400
algo:
  name: backward_dqn
buffer:
  name: random
  size: 10000
  alpha: null
  beta: null
logger:
  backend: csv
seed: 7000
backward_steps: 3
batch_size: 64
lr: 0.0005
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
paper_best:
  cartpole:
    random:
      lr: 0.005
      backward_steps: 3
      size: 100000
    prioritized:
      lr: 0.005
      backward_steps: 5
      size: 100000
      alpha: 0.4
      beta: 0.0001
  acrobot:
    random:
      lr: 0.0005
      backward_steps: 3
      size: 1000
    prioritized:
      lr: 0.0001
      backward_steps: 3
      size: 1000
      alpha: 0.4
      beta: 0.0001
  mountaincar:
    random:
      lr: 0.0005
      backward_steps: 3
      size: 10000
    prioritized:
      lr: 0.0001
      backward_steps: 3
      size: 10000
      alpha: 0.2
      beta: 0.01
