name: prioritized
size: 100000
alpha: 0.5      # priority exponent
beta: 0.01      # annealing rate: importance-sampling exponent = 1 - exp(-beta * iterations)
eps: 1e-6       # added to |delta|
# Built with backward_steps=k as random.yaml's. Priorities are |delta|; with k=1 Algorithm 4 is
# plain PER. beta 1: the annealing scheduler's factor is then the exponent itself.
sampler:
  _target_: torchrl_dqbs.samplers.PrioritizedBackwardSampler
  max_capacity: ${..size}
  alpha: ${..alpha}
  beta: 1.0
  eps: ${..eps}
