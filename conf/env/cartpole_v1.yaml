name: cartpole_v1
id: CartPole-v1   # 500 steps per episode: TorchRL's DQN recipe's env
episodes: 500
# The env, made for each seed's training and evaluation envs (a gymnasium env of your own,
# or with arguments: its _target_ and keys here).
make:
  _target_: gymnasium.make
  id: ${..id}
# Facts for the report and torchrl_dqbs.train.report.stats (torchrl_dqbs/train/report/catalog.py), not
# training settings. random_return: a uniformly random policy's evaluation return, mean and
# 95% percentile-bootstrap CI (scipy, 9999 resamples, seed 0) over its episodes, measured with
# scripts/random_policy_returns.py --episodes 25 (seeds 227, 222, 1003, 1123; episodes seeded
# as the trainer's evaluation episodes; returns discounted by 0.999), 2026-12-17,
# --env cartpole_v1: random episodes end long before the 500 steps, so the same as v0's.
random_return: {mean: 22.263, ci: [19.880, 24.871], episodes: 100}
best_return: null
