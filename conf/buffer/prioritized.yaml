name: prioritized
size: 100000
alpha: 0.5      # priority exponent
beta: 0.01      # annealing rate: importance-sampling exponent = 1 - exp(-beta * iterations)
eps: 1e-6       # added to |delta|
