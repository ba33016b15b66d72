#!/usr/bin/env python
"""A uniformly random policy's evaluation return per env, with the trainer's evaluation
protocol (torchrl_dqbs.train.report.stats.random_policy_returns: episodes seeded as the trainer's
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
from torchrl_dqbs.train.report.stats import EVAL_GAMMA, random_policy_returns

ENV_IDS = {name: env.id for name, env in catalog.envs().items()}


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
    from scipy import stats

    if any(ENV_IDS[env].startswith("MinAtar/") for env in args.env):
        import torchrl_dqbs.train.minatar_env  # noqa: F401  (registers MinAtar's ids)

    for env in args.env:
        r = np.concatenate(
            [random_policy_returns(ENV_IDS[env], args.episodes, s, args.gamma) for s in args.seeds]
        )
        if np.all(r == r[0]):
            lo = hi = float(r[0])
        else:
            ci = stats.bootstrap(
                (r,),
                np.mean,
                confidence_level=0.95,
                method="percentile",
                n_resamples=9999,
                rng=np.random.default_rng(0),
            ).confidence_interval
            lo, hi = float(ci.low), float(ci.high)
        print(
            f"{ENV_IDS[env]:<16} mean {r.mean():.3f}  95% CI [{lo:.3f}, {hi:.3f}]  "
            f"std {r.std(ddof=1):.2f}  min {r.min():.2f}  max {r.max():.2f}  n {r.size}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
