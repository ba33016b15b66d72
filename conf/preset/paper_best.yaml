# @package _global_
# The paper's best settings (its scripts/) for the chosen env and buffer:
#   python train.py env=acrobot buffer=prioritized +preset=paper_best
# Keys given on the command line still win over these.
lr: ${paper_best.${env.name}.${buffer.name}.lr}
backward_steps: ${paper_best.${env.name}.${buffer.name}.backward_steps}
buffer:
  size: ${paper_best.${env.name}.${buffer.name}.size}
  alpha: ${oc.select:paper_best.${env.name}.${buffer.name}.alpha,null}
  beta: ${oc.select:paper_best.${env.name}.${buffer.name}.beta,null}
paper_best:
  cartpole:
    random: {lr: 5e-3, backward_steps: 3, size: 100000}
    prioritized: {lr: 5e-3, backward_steps: 5, size: 100000, alpha: 0.4, beta: 1e-4}
  acrobot:
    random: {lr: 5e-4, backward_steps: 3, size: 1000}
    prioritized: {lr: 1e-4, backward_steps: 3, size: 1000, alpha: 0.4, beta: 1e-4}
  mountaincar:
    random: {lr: 5e-4, backward_steps: 3, size: 10000}
    prioritized: {lr: 1e-4, backward_steps: 3, size: 10000, alpha: 0.2, beta: 1e-2}
