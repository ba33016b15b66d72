# @package _global_
# Beyond the paper: DQBS against the other ways to push reward backward through an episode,
# Episodic Backward Update (algo=ebu, beta 0.5) and n-step DQN (algo=nstep_dqn, n 3), with DQN,
# all on one engine at one commit, 16 seeds a cell, the paper's protocol and settings for
# every method (conf/config.yaml; LunarLander-v3: add +experiment=lunarlander's settings, the
# same for every method). Uniform replay for all four:
#   python train.py -m +experiment=backward_methods env=cartpole
# prioritized replay where the method defines it (EBU draws whole episodes, without priorities):
#   python train.py -m +experiment=backward_methods env=cartpole algo=dqn,dqbs,nstep_dqn \
#       buffer=prioritized
# The replication on 16 fresh seeds (the rule of conf/experiment/replication.yaml, fixed before
# these runs): '+experiment=[backward_methods,replication]'. Seeds as comparison_16_seeds'.
# A seed list trains as batched lanes; EBU's episode stream does not batch, so its 16 seeds
# train one after another, each a single run (the trainer says so).
defaults:
  - override /hydra/launcher: joblib
episodes: 200
resume: auto
progress: false
hydra:
  sweep:
    dir: multirun/backward_methods/${env.name}
  sweeper:
    params:
      algo: dqn,dqbs,ebu,nstep_dqn
      buffer: random
      seed: "[227,222,1003,1123,2000,3000,4000,5000,6000,7000,8000,9000,10000,11000,12000,13000]"
