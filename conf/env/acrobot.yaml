name: acrobot
id: Acrobot-v1
episodes: 200
# The env, made for each seed's training and evaluation envs (a gymnasium env of your own,
# or with arguments: its _target_ and keys here).
make:
  _target_: gymnasium.make
  id: ${..id}
# Facts for the report and torchrl_dqbs.train.report.stats (torchrl_dqbs/train/report/catalog.py), not
# training settings. random_return: a uniformly random policy's evaluation return, mean and
# 95% percentile-bootstrap CI (scipy, 9999 resamples, seed 0) over its episodes, measured with
# scripts/random_policy_returns.py --episodes 25 (seeds 227, 222, 1003, 1123; episodes seeded
# as the trainer's evaluation episodes; returns discounted by 0.999), 2026-12-15:
# most episodes run the full 500 steps, -(1 - 0.999**500) / (1 - 0.999) = -393.62.
random_return: {mean: -392.489, ci: [-393.467, -391.202], episodes: 100}
# not known exactly (the shortest swing-up depends on the start state): the report uses the
# best final return observed in the data it reads, or --best
best_return: null
