"""Every estimator and confidence interval of the report, on two bootstrap back-ends:

- ``scipy.stats.bootstrap`` (percentile, 9999 resamples, seeded) for a cell's mean
  (:func:`bootstrap_ci`) and the difference of two means with its p-value
  (:func:`difference_test`, :func:`bootstrap_p_value`); :func:`holm` adjusts a family of them;
- rliable's stratified bootstrap (Agarwal et al., "Deep Reinforcement Learning at the Edge of the
  Statistical Precipice", NeurIPS 2021) for the mean, IQM and optimality gap of a ``(runs,
  tasks)`` matrix (:func:`interval_estimates`), the probability of improvement and performance
  profiles. rliable draws from NumPy's global generator: :func:`_seeded` seeds it for one call
  and restores its state after.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

#: The discount of the evaluation's returns (``conf/config.yaml``: ``eval.gamma``).
EVAL_GAMMA = 0.999


def _scipy_bootstrap(samples, statistic, confidence, seed, n_resamples):
    from scipy import stats

    return stats.bootstrap(
        samples,
        statistic,
        confidence_level=confidence,
        method="percentile",
        n_resamples=n_resamples,
        vectorized=True,
        rng=np.random.default_rng(seed),
    )


def bootstrap_ci(values, confidence: float = 0.95, seed: int = 0, n_resamples: int = 9999):
    """Percentile-bootstrap CI ``(low, high)`` of the mean of the finite ``values``; NaN with
    fewer than 2."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size < 2 or np.all(x == x[0]):
        return (math.nan, math.nan) if x.size < 2 else (float(x[0]), float(x[0]))
    ci = _scipy_bootstrap((x,), np.mean, confidence, seed, n_resamples).confidence_interval
    return float(ci.low), float(ci.high)


def difference_test(a, b, confidence: float = 0.95, seed: int = 0, n_resamples: int = 9999):
    """``(ci_low, ci_high, p)``: the percentile-bootstrap CI of ``mean(a) - mean(b)`` (each
    side resampled independently) and the p-value of the same resamples
    (:func:`bootstrap_p_value`); NaN unless both have 2 values."""
    x, y = (np.asarray(v, dtype=float) for v in (a, b))
    if x.size < 2 or y.size < 2:
        return math.nan, math.nan, math.nan
    if np.all(x == x[0]) and np.all(y == y[0]):
        d = float(x[0] - y[0])
        return d, d, float(d == 0)
    diff = lambda u, v, axis: u.mean(axis) - v.mean(axis)  # noqa: E731
    res = _scipy_bootstrap((x, y), diff, confidence, seed, n_resamples)
    ci = res.confidence_interval
    return float(ci.low), float(ci.high), bootstrap_p_value(res.bootstrap_distribution)


def bootstrap_p_value(distribution) -> float:
    """Two-sided p of "the statistic is 0": twice the share of resamples on the far side of 0
    (0 counts on both), at most 1; p < 1 - c only where the level-c percentile CI excludes 0."""
    d = np.asarray(distribution, dtype=float).ravel()
    return float(min(1.0, 2 * min(np.mean(d <= 0), np.mean(d >= 0)))) if d.size else math.nan


def holm(pvalues) -> np.ndarray:
    """Holm's (1979) step-down adjusted p-values of one family: the i-th smallest (i = 0, 1,
    ...) times ``m - i``, made non-decreasing, at most 1; NaN stays NaN and is not counted."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    order = idx[np.argsort(p[idx], kind="stable")]
    m = order.size
    out[order] = np.minimum(1.0, np.maximum.accumulate(p[order] * (m - np.arange(m))))
    return out


def mean(scores) -> float:
    return float(np.mean(scores))


def iqm(scores) -> float:
    """``rliable.metrics.aggregate_iqm`` without scipy's per-call cost."""
    a = np.sort(np.asarray(scores, dtype=float), axis=None)
    cut = int(0.25 * a.size)
    return float(a[cut : a.size - cut].mean())


def optimality_gap(scores, gamma: float = 1.0) -> float:
    """Mean of ``gamma - min(score, gamma)`` (``rliable.metrics.aggregate_optimality_gap``)."""
    return float(np.mean(gamma - np.minimum(np.asarray(scores, dtype=float), gamma)))


def probability_of_improvement(x, y) -> float:
    """P(X > Y) + 0.5 P(X = Y) over run pairs, averaged over tasks: the number of
    ``rliable.metrics.probability_of_improvement``, counted directly (faster)."""
    diff = _as_matrix(x)[:, None, :] - _as_matrix(y)[None, :, :]  # (runs_x, runs_y, tasks)
    return float(((diff > 0) + 0.5 * (diff == 0)).mean(axis=(0, 1)).mean())


def _as_matrix(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


@contextlib.contextmanager
def _seeded(seed: int):
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval_estimates(scores, funcs=None, reps: int = 2000, seed: int = 0, confidence=0.95):
    """``{name: (point, ci_low, ci_high)}`` of each of ``funcs`` (default mean and IQM) of
    ``scores`` ``(runs, tasks)`` (1-D: one task), with rliable's stratified bootstrap CI."""
    from rliable import library as rly

    funcs = funcs or {"mean": mean, "iqm": iqm}
    s, names = _as_matrix(scores), list(funcs)
    all_stats = lambda m: np.array([float(funcs[k](m)) for k in names])  # noqa: E731
    if s.size == 0:
        return dict.fromkeys(names, (np.nan, np.nan, np.nan))
    point = all_stats(s)
    if s.shape[0] < 2 or np.all(s == s[:1]):  # one run, or a degenerate bootstrap
        ci = (point * np.nan,) * 2 if s.shape[0] < 2 else (point, point)
    else:
        with _seeded(seed):
            ci = rly.get_interval_estimates(
                {"s": s}, all_stats, reps=reps, confidence_interval_size=confidence
            )[1]["s"]
    return {k: (float(p), float(a), float(b)) for k, p, a, b in zip(names, point, *ci)}


def probability_of_improvement_ci(x, y, reps: int = 2000, seed: int = 0, confidence=0.95):
    """(P(X > Y), ci_low, ci_high), X's and Y's runs resampled independently within tasks."""
    from rliable import library as rly

    x, y = _as_matrix(x), _as_matrix(y)
    p = probability_of_improvement(x, y)
    if x.shape[0] < 2 or y.shape[0] < 2:
        return p, np.nan, np.nan
    if np.all(x == x[:1]) and np.all(y == y[:1]):
        return p, p, p
    stat = lambda a, b: np.array([probability_of_improvement(a, b)])  # noqa: E731
    with _seeded(seed):
        _, ci = rly.get_interval_estimates(
            {"xy": [x, y]}, stat, reps=reps, confidence_interval_size=confidence
        )
    return p, float(ci["xy"][0, 0]), float(ci["xy"][1, 0])


def performance_profile(score_dict, taus, reps: int = 2000, seed: int = 0):
    """``(profiles, cis)``: per key the fraction of its runs above each tau, and its 95% CI
    ``(2, len(taus))`` (rliable's stratified bootstrap; NaN for one run)."""
    from rliable import library as rly

    def fractions(scores, taus) -> np.ndarray:  # rliable's, vectorized over the taus
        return (np.asarray(scores, float).reshape(-1, 1) > np.asarray(taus)[None, :]).mean(0)

    taus, profiles, cis = np.asarray(taus, dtype=float), {}, {}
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


def normalize(returns, random_return: float, best_return: float) -> np.ndarray:
    """``(returns - random) / (best - random)``; ``ValueError`` unless ``best > random``."""
    if not best_return > random_return:
        raise ValueError(
            f"best return {best_return} is not above the random policy's {random_return}"
        )
    return (np.asarray(returns, dtype=float) - random_return) / (best_return - random_return)
