# @package _global_
# Fresh seeds for replicating a 16-seed experiment: compose it after that experiment, e.g.
#   python train.py -m '+experiment=[comparison_16_seeds,replication]' env=cartpole
#   python train.py -m '+experiment=[torchrl_recipe,replication]'
# The rule, fixed before any replication run: the 16 seeds that follow the committed ones
# (227, 222, 1003, 1123, 2000, 3000, ..., 13000) in their own spacing of 1000, that is
# 14000, 15000, ..., 29000. None is a committed seed, and no two runs share an episode seed
# (episode i starts from seed + i) within 1000 episodes; the evaluation envs (seed + 1000000 + i)
# share none with training.
hydra:
  sweeper:
    params:
      seed: "[14000,15000,16000,17000,18000,19000,20000,21000,22000,23000,24000,25000,26000,27000,28000,29000]"
