# The paper code's prioritized replay, REPRODUCED to measure its effect; not a
# recommendation (use buffer=prioritized, standard PER). Once full, a new transition
# overwrites the LOWEST-priority one instead of the oldest (it is dropped when no stored
# priority is below its own); new transitions get the largest priority stored; importance
# weights are the paper code's, (N P(i))^-beta over the batch's largest, entering its loss
# squared and unnormalized: mean((w * delta) ** 2); predecessors for backward chains follow
# per-transition pointers. See torchrl_dqbs/samplers/paper.py. Not with compile=true;
# lanes (seed=[...]) only where a run cannot fill the buffer (then the eviction never acts),
# and with fused=false.
name: paper_prioritized
size: 100000
alpha: 0.5      # priority exponent (> 0: eviction reads p ** alpha from the sum tree)
beta: 0.01      # annealing rate: importance-sampling exponent = 1 - exp(-beta * iterations)
eps: 1e-6       # added to |delta|
