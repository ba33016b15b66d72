#!/usr/bin/env python
"""A uniformly random policy's evaluation return per env, with the trainer's evaluation
protocol (random_policy_returns below: episodes seeded as the trainer's
evaluation env seeds them, returns discounted by 0.999). The report normalizes scores
with the numbers this prints, kept as each env's random_return in conf/env/<env>.yaml.

    python scripts/random_policy_returns.py                 # 25 episodes x 4 seeds per env
    python scripts/random_policy_returns.py --env cartpole --episodes 50 --seeds 227
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from torchrl_dqbs.train.report import catalog
from torchrl_dqbs.train.report.stats import EVAL_GAMMA, bootstrap_ci

ENV_IDS = {name: env.id for name, env in catalog.envs().items()}


def random_policy_returns(
    env_id: str, episodes: int = 25, seed: int = 227, gamma: float = EVAL_GAMMA
) -> np.ndarray:
    """Discounted returns of ``episodes`` episodes of a uniformly random policy, played with
    the trainer's evaluation protocol: ``gym.make(env_id)`` wrapped in the trainer's
    :class:`~torchrl_dqbs.train.build.EpisodeSeeds` with the evaluation env's seed ``seed`` +
    ``eval.seed_offset`` of ``conf/config.yaml`` (so episode i starts as the run ``seed``'s
    evaluation episode i does), each episode to termination or truncation, its rewards
    discounted by ``gamma``. Actions come from the env's action space, seeded with ``seed``."""
    import warnings

    import gymnasium as gym

    from torchrl_dqbs.train.build import EpisodeSeeds

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date"
        env = EpisodeSeeds(gym.make(env_id), seed + catalog.eval_seed_offset())
    env.action_space.seed(seed)
    out = np.empty(episodes, dtype=float)
    try:
        for i in range(episodes):
            env.reset()
            rewards = []
            for _ in range(100_000):  # the trainer's cap
                _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                rewards.append(float(reward))
                if terminated or truncated:
                    break
            r = np.asarray(rewards, dtype=np.float64)
            out[i] = float((r * gamma ** np.arange(r.size, dtype=np.float64)).sum())
    finally:
        env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--env",
        nargs="*",
        default=list(ENV_IDS),
        choices=list(ENV_IDS),
        help="trainer env names (default: all)",
    )
    p.add_argument("--episodes", type=int, default=25, help="episodes per seed (default 25)")
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[227, 222, 1003, 1123],
        help="run seeds whose evaluation episodes are replayed (default: the paper's)",
    )
    p.add_argument("--gamma", type=float, default=EVAL_GAMMA)
    args = p.parse_args(argv)
    if any(ENV_IDS[env].startswith("MinAtar/") for env in args.env):
        import torchrl_dqbs.train.minatar_env  # noqa: F401  (registers MinAtar's ids)

    for env in args.env:
        r = np.concatenate(
            [random_policy_returns(ENV_IDS[env], args.episodes, s, args.gamma) for s in args.seeds]
        )
        lo, hi = bootstrap_ci(r)
        print(
            f"{ENV_IDS[env]:<16} mean {r.mean():.3f}  95% CI [{lo:.3f}, {hi:.3f}]  "
            f"std {r.std(ddof=1):.2f}  min {r.min():.2f}  max {r.max():.2f}  n {r.size}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
