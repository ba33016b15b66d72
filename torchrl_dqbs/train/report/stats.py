"""The statistics of Agarwal et al., "Deep Reinforcement Learning at the Edge of the
Statistical Precipice" (NeurIPS 2021), for the report, through their library ``rliable``.

- :func:`interval_estimates`: point estimates (mean, IQM, optimality gap, ...) of a score
  matrix ``(runs, tasks)`` and their 95% percentile *stratified* bootstrap CIs
  (``rliable.library.get_interval_estimates``: the runs are resampled within each task;
  with one task, the plain bootstrap over seeds);
- :func:`probability_of_improvement` and :func:`probability_of_improvement_ci`:
  P(X > Y) + 0.5 P(X = Y) over all pairs of runs, averaged over tasks, with the CI of
  ``rliable``'s ``StratifiedIndependentBootstrap`` (each side's runs resampled on their own);
- :func:`performance_profile`: the fraction of runs whose normalized score exceeds tau,
  with CIs (``rliable.library.create_performance_profile``);
- :func:`bootstrap_p_value` and :func:`holm`: the two-sided p-value that a percentile
  bootstrap CI inverts, and Holm's step-down adjustment of a family of p-values, for the
  report's verdicts after correction for how many comparisons a family makes;
- :func:`normalize`: returns scaled so that a uniformly random policy scores 0 and the best
  reachable return 1, with each env's measured ``random_return`` and its ``best_return``
  (``conf/env/<name>.yaml``, read by :mod:`torchrl_dqbs.train.report.catalog`);
  :func:`random_policy_returns` measures the former (``scripts/random_policy_returns.py``).

IQM is ``rliable.metrics.aggregate_iqm``, i.e. ``scipy.stats.trim_mean(x, 0.25)`` over all
runs and tasks: ``floor(n / 4)`` values are cut from each end (n = 4 seeds: the mean of the
middle 2; n = 8: of the middle 4). rliable's bootstrap draws its indices from NumPy's
*global* generator; :func:`_seeded` seeds it for one call and restores its state after, so
the CIs are reproducible and nothing else's random stream changes.

Application module: imports numpy and, for the estimators, rliable (the ``report`` extra);
measuring a random policy imports gymnasium.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, Sequence

import numpy as np

__all__ = [
    "EVAL_GAMMA",
    "bootstrap_p_value",
    "holm",
    "interval_estimates",
    "iqm",
    "mean",
    "normalize",
    "optimality_gap",
    "performance_profile",
    "probability_of_improvement",
    "probability_of_improvement_ci",
    "random_policy_returns",
]

#: The discount of the evaluation's returns (``conf/config.yaml``: ``eval.gamma``).
EVAL_GAMMA = 0.999


# --------------------------------------------------------------------------- random policy


def random_policy_returns(
    env_id: str, episodes: int = 25, seed: int = 227, gamma: float = EVAL_GAMMA
) -> np.ndarray:
    """Discounted returns of ``episodes`` episodes of a uniformly random policy, played with
    the trainer's evaluation protocol: the env is ``gym.make(env_id)`` wrapped in the
    trainer's :class:`~torchrl_dqbs.train.build.EpisodeSeeds` with the evaluation env's
    seed ``seed`` + ``eval.seed_offset`` of ``conf/config.yaml`` (so episode i starts as the run ``seed``'s evaluation
    episode i does), each episode runs to termination or truncation, and its rewards are
    discounted by ``gamma`` (``loop.evaluate``). Actions come from the env's action space,
    seeded with ``seed``."""
    import warnings

    import gymnasium as gym

    from torchrl_dqbs.train.build import EpisodeSeeds
    from torchrl_dqbs.train.report.catalog import eval_seed_offset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date"
        env = EpisodeSeeds(gym.make(env_id), seed + eval_seed_offset())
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


# --------------------------------------------------------------------------- estimators


def mean(scores: np.ndarray) -> float:
    """Mean over all runs and tasks (``rliable.metrics.aggregate_mean`` averages the
    per-task means: the same for a rectangular matrix)."""
    return float(np.mean(scores))


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean over all runs and tasks: the same number as
    ``rliable.metrics.aggregate_iqm``, ``scipy.stats.trim_mean(scores, 0.25, axis=None)``
    (``floor(n / 4)`` of the n values cut from each end; the tests check it), without
    scipy's per-call overhead, which dominates a bootstrap of a few seeds."""
    a = np.sort(np.asarray(scores, dtype=float), axis=None)
    cut = int(0.25 * a.size)
    return float(a[cut : a.size - cut].mean())


def optimality_gap(scores: np.ndarray, gamma: float = 1.0) -> float:
    """Mean of ``gamma - min(score, gamma)`` (``rliable.metrics.aggregate_optimality_gap``)."""
    a = np.asarray(scores, dtype=float)
    return float(np.mean(gamma - np.minimum(a, gamma)))


#: The statistics :func:`interval_estimates` computes by default.
STATISTICS = {"mean": mean, "iqm": iqm}


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) + 0.5 P(X = Y) over all pairs of a run of X and a run of Y on the same task,
    averaged over tasks; ``x`` ``(runs_x, tasks)``, ``y`` ``(runs_y, tasks)`` (1-D: one task).

    The same number as ``rliable.metrics.probability_of_improvement`` (its Mann-Whitney U
    over ``runs_x * runs_y``; the tests check it), counted over the pairs directly: rliable's
    calls ``scipy.stats.mannwhitneyu`` per task, which makes each bootstrap replicate ~20
    times slower."""
    x, y = _as_matrix(x), _as_matrix(y)
    diff = x[:, None, :] - y[None, :, :]  # (runs_x, runs_y, tasks)
    per_task = ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(0, 1))
    return float(per_task.mean())


def _as_matrix(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


@contextlib.contextmanager
def _seeded(seed: int):
    """NumPy's global generator seeded inside, its former state restored after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval_estimates(
    scores: np.ndarray,
    funcs: Mapping[str, Callable[[np.ndarray], float]] | None = None,
    reps: int = 2000,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict[str, tuple[float, float, float]]:
    """``{name: (point, ci_low, ci_high)}`` for each statistic in ``funcs`` (default
    ``mean`` and ``iqm``) of ``scores`` ``(runs, tasks)`` (1-D: one task), with the 95%
    percentile stratified-bootstrap CI of ``rliable.library.get_interval_estimates`` over
    ``reps`` resamples (runs resampled within each task), seeded. With fewer than 2 runs in
    some task the CIs are NaN: a CI is never invented from one seed."""
    from rliable import library as rly

    if funcs is None:
        funcs = STATISTICS
    s = _as_matrix(scores)
    names = list(funcs)

    def all_stats(m: np.ndarray) -> np.ndarray:
        return np.array([float(funcs[k](m)) for k in names])

    if s.size == 0:
        return {k: (np.nan, np.nan, np.nan) for k in names}
    point = all_stats(s)
    if s.shape[0] < 2:
        return {k: (float(p), np.nan, np.nan) for k, p in zip(names, point)}
    if np.all(s == s[:1]):  # every run equal in every task: the bootstrap is degenerate
        return {k: (float(p), float(p), float(p)) for k, p in zip(names, point)}
    with _seeded(seed):
        _, ci = rly.get_interval_estimates(
            {"s": s}, all_stats, reps=reps, confidence_interval_size=confidence
        )
    lo, hi = ci["s"]
    return {k: (float(p), float(a), float(b)) for k, p, a, b in zip(names, point, lo, hi)}


def probability_of_improvement_ci(
    x: np.ndarray, y: np.ndarray, reps: int = 2000, seed: int = 0, confidence: float = 0.95
) -> tuple[float, float, float]:
    """(P(X > Y), ci_low, ci_high): :func:`probability_of_improvement` and its 95%
    percentile CI, X's and Y's runs resampled independently within each task
    (``rliable.library.get_interval_estimates`` with a pair of score matrices, i.e. its
    ``StratifiedIndependentBootstrap``), seeded. CI NaN unless both sides have 2 runs."""
    from rliable import library as rly

    x, y = _as_matrix(x), _as_matrix(y)
    p = probability_of_improvement(x, y)
    if x.shape[0] < 2 or y.shape[0] < 2:
        return p, np.nan, np.nan
    if np.all(x == x[:1]) and np.all(y == y[:1]):
        return p, p, p
    with _seeded(seed):
        _, ci = rly.get_interval_estimates(
            {"xy": [x, y]},
            lambda a, b: np.array([probability_of_improvement(a, b)]),
            reps=reps,
            confidence_interval_size=confidence,
        )
    lo, hi = ci["xy"][:, 0]
    return p, float(lo), float(hi)


def performance_profile(
    score_dict: Mapping[str, np.ndarray], taus: Sequence[float], reps: int = 2000, seed: int = 0
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions: for each key the fraction of its runs (over all tasks) whose
    normalized score is above each tau, and its 95% CI ``(2, len(taus))`` from
    ``rliable.library.create_performance_profile`` (stratified bootstrap, seeded). A key
    with one run gets its profile and NaN CIs."""
    from rliable import library as rly

    def fractions(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
        # rliable's score distribution (run_score_deviation, np.vectorize'd over taus:
        # one Python call per tau and resample), vectorized over the taus
        return (np.asarray(scores, float).reshape(-1, 1) > np.asarray(taus)[None, :]).mean(0)

    taus = np.asarray(taus, dtype=float)
    profiles: dict[str, np.ndarray] = {}
    cis: dict[str, np.ndarray] = {}
    for key, scores in score_dict.items():
        s = _as_matrix(scores)
        if s.shape[0] < 2:
            profiles[key] = fractions(s, taus)
            cis[key] = np.full((2, taus.size), np.nan)
            continue
        with _seeded(seed):
            prof, ci = rly.create_performance_profile(
                {key: s}, taus, reps=reps, custom_profile_func=fractions
            )
        profiles[key], cis[key] = np.asarray(prof[key], float), np.asarray(ci[key], float)
    return profiles, cis


def bootstrap_p_value(distribution) -> float:
    """Two-sided p-value of "the statistic is 0" from its bootstrap distribution: twice the
    share of resamples on the far side of 0 (at 0 counts on both sides), at most 1; NaN for
    an empty distribution. It is the level at which the percentile CI of the same resamples
    reaches 0: with ``B`` resamples and ``np.percentile``'s interpolation, p < 1 - c implies
    that the level-c percentile CI excludes 0 on the same side (the tests check it)."""
    d = np.asarray(distribution, dtype=float).ravel()
    if d.size == 0:
        return float("nan")
    return float(min(1.0, 2 * min(np.mean(d <= 0), np.mean(d >= 0))))


def holm(pvalues) -> np.ndarray:
    """Holm's (1979) step-down adjusted p-values of one family: sorted ascending, the i-th
    smallest (i = 0, 1, ...) times ``m - i``, made non-decreasing, at most 1; rejecting where
    the adjusted p is below alpha controls the family-wise error rate at alpha. NaN entries
    (comparisons without a p-value) stay NaN and do not count in ``m``."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    order = idx[np.argsort(p[idx], kind="stable")]
    m = order.size
    out[order] = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    return out


def normalize(returns, random_return: float, best_return: float) -> np.ndarray:
    """``(returns - random) / (best - random)``: 0 = a random policy, 1 = the best
    reachable. Raises ``ValueError`` unless ``best > random``."""
    if not best_return > random_return:
        raise ValueError(
            f"best return {best_return} is not above the random policy's "
            f"{random_return}: no normalization"
        )
    return (np.asarray(returns, dtype=float) - random_return) / (best_return - random_return)
