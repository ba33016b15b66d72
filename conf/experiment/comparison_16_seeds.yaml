# @package _global_
# The paper's Figure 2 at 16 seeds a cell: 4 algorithms x 2 buffers, each cell one job
# that trains the 16 seeds as lanes of one process (each lane its seed's single run in
# distribution). The committed results/comparison_16_seeds were made by an earlier trainer (exact
# lanes, at bc840f6): results/README.md says how to rerun them at that commit.
#   python train.py -m +experiment=comparison_16_seeds env=cartpole
# The seeds: the paper's four, then twelve more spaced by 1000 (episode i of a run starts
# from seed + i, so no two runs share an episode seed within 1000 episodes).
defaults:
  - override /hydra/launcher: joblib
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/comparison_16_seeds
  sweeper:
    params:
      algo: dqn,multibatch_dqn,backward_dqn,dqbs
      buffer: random,prioritized
      seed: "[227,222,1003,1123,2000,3000,4000,5000,6000,7000,8000,9000,10000,11000,12000,13000]"
