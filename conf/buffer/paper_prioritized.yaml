# The paper code's prioritized replay, REPRODUCED to measure its effect; not a
# recommendation (use buffer=prioritized, standard PER). Once full, a new transition
# overwrites the LOWEST-priority one instead of the oldest (it is dropped when no stored
# priority is below its own); new transitions get the largest priority stored; importance
# weights are the paper code's, (N P(i))^-beta over the batch's largest, entering its loss
# squared and unnormalized: mean((w * delta) ** 2); predecessors for backward chains follow
# per-transition pointers. See torchrl_dqbs/samplers/paper.py. A list of seeds (seed=[...])
# trains its seeds one by one, each as its single run: the writer acts within one run's storage,
# which lanes cannot batch.
name: paper_prioritized
size: 100000
alpha: 0.5      # priority exponent (> 0: eviction reads p ** alpha from the sum tree)
beta: 0.01      # annealing rate: importance-sampling exponent = 1 - exp(-beta * iterations)
eps: 1e-6       # added to |delta|
# Its loss is the paper's sum: the sampler's weights carry the 1 / n of mean((w * delta) ** 2).
loss_reduction: sum
sampler:  # chains walk the writer's predecessor pointers
  _target_: torchrl_dqbs.samplers.paper.PaperPrioritizedSampler
  max_capacity: ${..size}
  alpha: ${..alpha}
  beta: 1.0
  eps: ${..eps}
writer:  # built with the sampler: once full, the lowest-priority transition is overwritten
  _target_: torchrl_dqbs.samplers.paper.LowestPriorityWriter
