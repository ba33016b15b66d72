name: minatar_space_invaders
id: MinAtar/SpaceInvaders-v1   # MinAtar (Young and Tian 2019): its minimal action set; needs the minatar extra
episodes: 1000000   # MinAtar runs are frame budgets (frames=...; +experiment=minatar)
# MinAtar's gymnasium env, its ids registered on import, each episode independent of the one
# before (torchrl_dqbs/train/minatar_env.py). Observations are [10, 10, channels] bools:
# network=convnet.
make:
  _target_: torchrl_dqbs.train.minatar_env.make
  id: ${..id}
# Facts for the report and torchrl_dqbs.train.report.stats (torchrl_dqbs/train/report/catalog.py), not
# training settings. random_return: a uniformly random policy's evaluation return, mean and
# 95% percentile-bootstrap CI (scipy, 9999 resamples, seed 0) over its episodes, measured with
# scripts/random_policy_returns.py --episodes 25 --gamma 1.0 (seeds 227, 222, 1003, 1123;
# episodes seeded as the trainer's evaluation episodes; returns undiscounted, as
# experiment=minatar evaluates), 2026-12-22, minatar 1.0.15 (through gymnasium.make(id): its
# first sticky action may repeat the episode before's, another uniformly random action).
random_return: {mean: 3.830, ci: [3.190, 4.520], episodes: 100}
# none: a destroyed wave of aliens comes back, and the game ends only when the cannon is hit
# (or an alien reaches it)
best_return: null
