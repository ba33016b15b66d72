"""The report's one interval engine: every estimator and confidence interval it prints.

- :func:`bootstrap_ci` and :func:`difference_test`: the 95% percentile bootstrap of a mean and
  of a difference of two means (``scipy.stats.bootstrap``, 9999 resamples, seeded), with the
  two-sided p-value those resamples give (:func:`bootstrap_p_value`); :func:`holm` adjusts a
  family of p-values;
- the statistics of Agarwal et al., "Deep Reinforcement Learning at the Edge of the Statistical
  Precipice" (NeurIPS 2021), through their library ``rliable``: :func:`interval_estimates`
  (mean, IQM, optimality gap of a ``(runs, tasks)`` matrix with their stratified bootstrap
  CIs), :func:`probability_of_improvement` / :func:`probability_of_improvement_ci`,
  :func:`performance_profile`;
- :func:`normalize`: 0 = a uniformly random policy, 1 = the best reachable return.

rliable's bootstrap draws from NumPy's *global* generator; :func:`_seeded` seeds it for one call
and restores its state after, so the CIs are reproducible and nothing else's stream changes.
"""

from __future__ import annotations

import contextlib
import inspect
import math

import numpy as np

#: The discount of the evaluation's returns (``conf/config.yaml``: ``eval.gamma``).
EVAL_GAMMA = 0.999


def _percentile_bootstrap(samples, statistic, confidence, seed, n_resamples):
    """``scipy.stats.bootstrap`` (percentile, vectorized) seeded with ``seed``; scipy renamed
    its ``random_state`` argument to ``rng``, and both are accepted here."""
    from scipy import stats

    gen = np.random.default_rng(seed)
    params = inspect.signature(stats.bootstrap).parameters
    seed_kw = {"rng": gen} if "rng" in params else {"random_state": gen}
    return stats.bootstrap(
        samples, statistic, confidence_level=confidence, method="percentile",
        n_resamples=n_resamples, vectorized=True, **seed_kw,
    )  # fmt: skip


def bootstrap_ci(values, confidence: float = 0.95, seed: int = 0, n_resamples: int = 9999):
    """Percentile-bootstrap CI ``(low, high)`` of the mean of the finite ``values``; NaN with
    fewer than 2 values (a CI is never invented from one seed)."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size < 2:
        return math.nan, math.nan
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    res = _percentile_bootstrap((x,), np.mean, confidence, seed, n_resamples)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def difference_test(a, b, confidence: float = 0.95, seed: int = 0, n_resamples: int = 9999):
    """``(ci_low, ci_high, p)``: the percentile-bootstrap CI of ``mean(a) - mean(b)`` (each
    side's values resampled independently) and the two-sided p-value of "the means are equal"
    from the same resamples (:func:`bootstrap_p_value`), so that p < 1 - ``confidence`` only
    where the CI excludes 0. Two constant samples: the CI is their difference and p is 0, or 1
    if they are equal; NaN unless both have 2 values."""
    x, y = (np.asarray(v, dtype=float) for v in (a, b))
    if x.size < 2 or y.size < 2:
        return math.nan, math.nan, math.nan
    if np.all(x == x[0]) and np.all(y == y[0]):
        d = float(x[0] - y[0])
        return d, d, float(d == 0)
    res = _percentile_bootstrap(
        (x, y), lambda u, v, axis: u.mean(axis) - v.mean(axis), confidence, seed, n_resamples
    )
    ci = res.confidence_interval
    return float(ci.low), float(ci.high), bootstrap_p_value(res.bootstrap_distribution)


def mean(scores) -> float:
    """Mean over all runs and tasks (``rliable.metrics.aggregate_mean`` for a rectangle)."""
    return float(np.mean(scores))


def iqm(scores) -> float:
    """Interquartile mean over all runs and tasks: ``rliable.metrics.aggregate_iqm``'s number,
    ``scipy.stats.trim_mean(scores, 0.25, axis=None)`` (``floor(n / 4)`` values cut from each
    end; the tests check it), without scipy's per-call cost, which dominates a bootstrap."""
    a = np.sort(np.asarray(scores, dtype=float), axis=None)
    cut = int(0.25 * a.size)
    return float(a[cut : a.size - cut].mean())


def optimality_gap(scores, gamma: float = 1.0) -> float:
    """Mean of ``gamma - min(score, gamma)`` (``rliable.metrics.aggregate_optimality_gap``)."""
    return float(np.mean(gamma - np.minimum(np.asarray(scores, dtype=float), gamma)))


def probability_of_improvement(x, y) -> float:
    """P(X > Y) + 0.5 P(X = Y) over all pairs of a run of X and a run of Y on the same task,
    averaged over tasks (``(runs, tasks)``; 1-D: one task): the number of
    ``rliable.metrics.probability_of_improvement`` (the tests check it), counted over the pairs
    directly, ~20 times faster per bootstrap replicate than its ``mannwhitneyu`` per task."""
    diff = _as_matrix(x)[:, None, :] - _as_matrix(y)[None, :, :]  # (runs_x, runs_y, tasks)
    return float(((diff > 0) + 0.5 * (diff == 0)).mean(axis=(0, 1)).mean())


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


def interval_estimates(scores, funcs=None, reps: int = 2000, seed: int = 0, confidence=0.95):
    """``{name: (point, ci_low, ci_high)}`` of each statistic of ``funcs`` (default mean and
    IQM) of ``scores`` ``(runs, tasks)`` (1-D: one task), with the percentile stratified
    bootstrap CI of ``rliable.library.get_interval_estimates`` (runs resampled within each
    task, ``reps`` resamples, seeded). NaN CIs with fewer than 2 runs."""
    from rliable import library as rly

    funcs = funcs or {"mean": mean, "iqm": iqm}
    s, names = _as_matrix(scores), list(funcs)

    def all_stats(m: np.ndarray) -> np.ndarray:
        return np.array([float(funcs[k](m)) for k in names])

    if s.size == 0:
        return dict.fromkeys(names, (np.nan, np.nan, np.nan))
    point = all_stats(s)
    if s.shape[0] < 2 or np.all(s == s[:1]):  # one run, or a degenerate bootstrap
        ends = (point * np.nan,) * 2 if s.shape[0] < 2 else (point, point)
        return {k: (float(p), float(a), float(b)) for k, p, a, b in zip(names, point, *ends)}
    with _seeded(seed):
        _, ci = rly.get_interval_estimates(
            {"s": s}, all_stats, reps=reps, confidence_interval_size=confidence
        )
    return {k: (float(p), float(a), float(b)) for k, p, a, b in zip(names, point, *ci["s"])}


def probability_of_improvement_ci(x, y, reps: int = 2000, seed: int = 0, confidence=0.95):
    """(P(X > Y), ci_low, ci_high): :func:`probability_of_improvement` and its percentile CI,
    X's and Y's runs resampled independently within each task (rliable's
    ``StratifiedIndependentBootstrap``), seeded; NaN CI unless both sides have 2 runs."""
    from rliable import library as rly

    x, y = _as_matrix(x), _as_matrix(y)
    p = probability_of_improvement(x, y)
    if x.shape[0] < 2 or y.shape[0] < 2:
        return p, np.nan, np.nan
    if np.all(x == x[:1]) and np.all(y == y[:1]):
        return p, p, p
    with _seeded(seed):
        stat = lambda a, b: np.array([probability_of_improvement(a, b)])  # noqa: E731
        _, ci = rly.get_interval_estimates(
            {"xy": [x, y]}, stat, reps=reps, confidence_interval_size=confidence
        )
    lo, hi = ci["xy"][:, 0]
    return p, float(lo), float(hi)


def performance_profile(score_dict, taus, reps: int = 2000, seed: int = 0):
    """``(profiles, cis)``: per key the fraction of its runs (over all tasks) whose score is
    above each tau, and its 95% CI ``(2, len(taus))`` (``rliable.library.
    create_performance_profile``, stratified bootstrap, seeded; NaN for one run)."""
    from rliable import library as rly

    def fractions(scores, taus) -> np.ndarray:  # rliable's, vectorized over the taus
        return (np.asarray(scores, float).reshape(-1, 1) > np.asarray(taus)[None, :]).mean(0)

    taus = np.asarray(taus, dtype=float)
    profiles, cis = {}, {}
    for key, scores in score_dict.items():
        s = _as_matrix(scores)
        if s.shape[0] < 2:
            profiles[key], cis[key] = fractions(s, taus), np.full((2, taus.size), np.nan)
            continue
        with _seeded(seed):
            prof, ci = rly.create_performance_profile(
                {key: s}, taus, reps=reps, custom_profile_func=fractions
            )
        profiles[key], cis[key] = np.asarray(prof[key], float), np.asarray(ci[key], float)
    return profiles, cis


def bootstrap_p_value(distribution) -> float:
    """Two-sided p-value of "the statistic is 0" from its bootstrap distribution: twice the
    share of resamples on the far side of 0 (0 counts on both), at most 1; NaN if empty. With
    ``np.percentile``'s interpolation, p < 1 - c implies that the level-c percentile CI of the
    same resamples excludes 0 on the same side (the tests check it)."""
    d = np.asarray(distribution, dtype=float).ravel()
    if d.size == 0:
        return math.nan
    return float(min(1.0, 2 * min(np.mean(d <= 0), np.mean(d >= 0))))


def holm(pvalues) -> np.ndarray:
    """Holm's (1979) step-down adjusted p-values of one family: the i-th smallest (i = 0, 1,
    ...) times ``m - i``, made non-decreasing, at most 1. NaN entries stay NaN and do not count
    in ``m``."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    order = idx[np.argsort(p[idx], kind="stable")]
    m = order.size
    out[order] = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    return out


def normalize(returns, random_return: float, best_return: float) -> np.ndarray:
    """``(returns - random) / (best - random)``: 0 = a random policy, 1 = the best reachable;
    ``ValueError`` unless ``best > random``."""
    if not best_return > random_return:
        raise ValueError(
            f"best return {best_return} is not above the random policy's {random_return}: no normalization"
        )
    return (np.asarray(returns, dtype=float) - random_return) / (best_return - random_return)
