env:
  name: lunarlander
  id: LunarLander-v3
  episodes: 400
algo:
  name: dqbs
buffer:
  name: prioritized
  size: 50000
  alpha: 0.5
  beta: 0.01
  eps: 1.0e-06
logger:
  backend: csv
seed:
- 227
- 222
- 1003
- 1123
- 2000
- 3000
- 4000
- 5000
- 6000
- 7000
- 8000
- 9000
- 10000
- 11000
- 12000
- 13000
backward_steps: 3
batch_size: 128
lr: 0.00063
frames_per_batch: 4
updates_per_batch: 1
target_update_interval: 250
gamma: 0.99
episodes: 200
device: cpu
resume: auto
fused: true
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
progress: false
