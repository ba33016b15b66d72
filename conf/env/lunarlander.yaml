name: lunarlander
id: LunarLander-v3   # needs gymnasium's box2d extra: pip install -e ".[box2d]"
episodes: 400
# The env, made for each seed's training and evaluation envs (a gymnasium env of your own,
# or with arguments: its _target_ and keys here).
make:
  _target_: gymnasium.make
  id: ${..id}
# Facts for the report and torchrl_dqbs.train.report.stats (torchrl_dqbs/train/report/catalog.py), not
# training settings. random_return: a uniformly random policy's evaluation return, mean and
# 95% percentile-bootstrap CI (scipy, 9999 resamples, seed 0) over its episodes, measured with
# scripts/random_policy_returns.py --episodes 25 (seeds 227, 222, 1003, 1123; episodes seeded
# as the trainer's evaluation episodes; returns undiscounted, --gamma 1.0, as
# experiment=lunarlander evaluates), 2026-12-17.
random_return: {mean: -199.863, ci: [-220.768, -179.491], episodes: 100}
best_return: null
