name: cartpole
id: CartPole-v0   # 200 steps per episode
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
# as the trainer's evaluation episodes; returns discounted by 0.999), 2026-12-15,
# gymnasium 1.4.0. best_return: the best reachable evaluation return, for normalized scores.
random_return: {mean: 22.263, ci: [19.880, 24.871], episodes: 100}
# (1 - 0.999**200) / (1 - 0.999)
best_return: {value: 181.35117052136425, source: "exact: 200 steps of +1 at gamma 0.999"}
