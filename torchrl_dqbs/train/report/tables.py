"""The report's statistics on loaded runs: per-cell summaries with bootstrap CIs, DQBS
against each baseline, and the rliable statistics (IQM, probability of improvement,
normalized aggregates across envs; the estimators are in :mod:`torchrl_dqbs.train.report.stats`)."""

from __future__ import annotations

import collections
import inspect
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from torchrl_dqbs.train.report import catalog

from .runs import (
    _ALGO_ORDER,
    _BUFFER_ORDER,
    _ENV_ORDER,
    CELL_KEYS,
    PAPER_FIGURE2_FINAL,
    ReportError,
    _fmt_value,
    _group_sort_key,
    _hashable,
    _order,
    _resolve_group_by,
    _value_key,
    run_table,
    swept_keys,
)


def bootstrap_ci(
    values: Sequence[float], confidence: float = 0.95, seed: int = 0, n_resamples: int = 9999
) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean (``scipy.stats.bootstrap``, fixed seed);
    ``(nan, nan)`` with fewer than 2 values - a CI is never invented from one seed."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size < 2:
        return math.nan, math.nan
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    res = _percentile_bootstrap((x,), np.mean, confidence, seed, n_resamples)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def summarize(df: pd.DataFrame, group_by: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per group (env, buffer, algo, the swept keys or ``group_by``): n_seeds
    (complete runs), seeds, n_not_complete, final smoothed return and normalized AUC
    (mean, sample std, 95% bootstrap CI low/high; CI NaN for n < 2), and ``paper_final``
    (the paper's Figure 2 at the last episode, approximate; NaN where it has none,
    where the runs' ``episodes`` is not the paper's length (the env's default ``episodes``,
    ``conf/env/<env>.yaml``), and
    in an ablation: a cell whose grouping keys vary holds runs at other settings than
    Figure 2's, and Figure 2's value is not theirs).
    ``df.attrs['group_by']`` names the extra keys used."""
    extra = _resolve_group_by(df, group_by)
    runs = run_table(df)
    runs = runs[runs["env"].notna() & runs["algo"].notna() & runs["buffer"].notna()]
    keys = [*CELL_KEYS, *extra]
    groups: dict[tuple, list[int]] = {}
    for i, row in runs.iterrows():
        groups.setdefault(tuple(_hashable(row[k]) for k in keys), []).append(i)
    groups_per_cell = collections.Counter(gkey[: len(CELL_KEYS)] for gkey in groups)

    rows = []
    for gkey in sorted(groups, key=lambda r: _group_sort_key(r, extra)):
        members = runs.loc[groups[gkey]]
        done = members[members["status"] == "complete"]
        final = done["final"].to_numpy(float)
        auc = done["auc"].to_numpy(float)
        row = dict(zip(keys, gkey))
        row["n_seeds"] = len(done)
        row["seeds"] = " ".join(str(s) for s in sorted(done["seed"], key=_value_key))
        row["n_not_complete"] = len(members) - len(done)
        for name, x in (("final", final), ("auc", auc)):
            lo, hi = bootstrap_ci(x)
            row[f"{name}_mean"] = float(np.mean(x)) if x.size else math.nan
            row[f"{name}_std"] = float(np.std(x, ddof=1)) if x.size > 1 else math.nan
            row[f"{name}_ci_low"], row[f"{name}_ci_high"] = lo, hi
        lengths = set(done["episodes"]) if len(done) else set(members["episodes"])
        # the paper's prioritized panels were made with its own buffer: paper_prioritized's too
        figure2_buffer = "prioritized" if gkey[1] == "paper_prioritized" else gkey[1]
        paper = PAPER_FIGURE2_FINAL.get((gkey[0], figure2_buffer, gkey[2]), math.nan)
        env_facts = catalog.envs().get(gkey[0])
        at_paper_settings = (
            env_facts is not None
            and lengths == {env_facts.episodes}
            and groups_per_cell[gkey[: len(CELL_KEYS)]] == 1
        )
        row["paper_final"] = paper if at_paper_settings else math.nan
        rows.append(row)
    out = pd.DataFrame(
        rows,
        columns=[
            *keys,
            "n_seeds",
            "seeds",
            "n_not_complete",
            "final_mean",
            "final_std",
            "final_ci_low",
            "final_ci_high",
            "auc_mean",
            "auc_std",
            "auc_ci_low",
            "auc_ci_high",
            "paper_final",
        ],
    )
    out.attrs["group_by"] = extra
    return out


def _percentile_bootstrap(samples, statistic, confidence, seed, n_resamples):
    """``scipy.stats.bootstrap`` (percentile, vectorized) seeded with ``seed``; scipy
    renamed its ``random_state`` argument to ``rng``, and both are accepted here."""
    from scipy import stats

    gen = np.random.default_rng(seed)
    seed_kw = (
        {"rng": gen}
        if "rng" in inspect.signature(stats.bootstrap).parameters
        else {"random_state": gen}
    )
    return stats.bootstrap(
        samples,
        statistic,
        confidence_level=confidence,
        method="percentile",
        n_resamples=n_resamples,
        vectorized=True,
        **seed_kw,
    )


def difference_ci(
    a: Sequence[float],
    b: Sequence[float],
    confidence: float = 0.95,
    seed: int = 0,
    n_resamples: int = 9999,
) -> tuple[float, float]:
    """Percentile-bootstrap CI of ``mean(a) - mean(b)``, the seeds of each resampled
    independently (``scipy.stats.bootstrap``, fixed seed); NaN unless both have 2 values."""
    return difference_test(a, b, confidence, seed, n_resamples)[:2]


def difference_test(
    a: Sequence[float],
    b: Sequence[float],
    confidence: float = 0.95,
    seed: int = 0,
    n_resamples: int = 9999,
) -> tuple[float, float, float]:
    """(ci_low, ci_high, p): :func:`difference_ci` and the two-sided p-value of "the means
    are equal" from the same resamples (:func:`torchrl_dqbs.train.report.stats.bootstrap_p_value`),
    so that p < 1 - ``confidence`` only where that CI excludes 0. Two constant samples: the
    CI is their difference and p is 0, or 1 if they are equal; NaN unless both have 2 values."""
    from torchrl_dqbs.train.report import stats

    x, y = (np.asarray(v, dtype=float) for v in (a, b))
    if x.size < 2 or y.size < 2:
        return math.nan, math.nan, math.nan
    if np.all(x == x[0]) and np.all(y == y[0]):
        d = float(x[0] - y[0])
        return d, d, float(d == 0)
    res = _percentile_bootstrap(
        (x, y), lambda u, v, axis: u.mean(axis) - v.mean(axis), confidence, seed, n_resamples
    )
    p = stats.bootstrap_p_value(res.bootstrap_distribution)
    return float(res.confidence_interval.low), float(res.confidence_interval.high), p


def versus(
    df: pd.DataFrame, algo: str = "dqbs", baseline: str = "dqn", *, between: str = "algo"
) -> pd.DataFrame:
    """``algo`` against ``baseline`` per env x buffer, for final and AUC: both means, their
    difference with its 95% bootstrap CI and p-value (:func:`difference_test`), the probability
    of improvement P(a seed of ``algo`` ends above a seed of ``baseline``), the Mann-Whitney
    U statistic over n_a * n_b (ties count half), and the verdict. Cells lacking either side are left out.
    Raises :class:`ReportError` where an ablation key varies inside a cell: its seeds
    would not be one sample.

    ``between="buffer"``: ``algo`` and ``baseline`` are two buffers, compared per env x
    algorithm (the table's ``buffer`` column then holds the algorithm, ``algo`` and
    ``baseline`` the buffers)."""
    if between not in ("algo", "buffer"):
        raise ValueError(f"between={between!r} is invalid: 'algo' or 'buffer'.")
    within = "buffer" if between == "algo" else "algo"
    within_order = _BUFFER_ORDER if within == "buffer" else _ALGO_ORDER

    swept = swept_keys(df)
    if swept:
        raise ReportError(
            f"versus() pools a cell's seeds, but {', '.join(swept)} vary inside "
            "a cell (an ablation); select one setting of it first"
        )
    runs = run_table(df)
    runs = runs[runs["status"] == "complete"]
    rows = []
    cells = runs[["env", within]].drop_duplicates().itertuples(index=False)
    for env, buf in sorted(
        cells, key=lambda c: (_order(c[0], _ENV_ORDER), _order(c[1], within_order))
    ):
        cell = runs[(runs["env"] == env) & (runs[within] == buf)]
        ours, base = cell[cell[between] == algo], cell[cell[between] == baseline]
        if ours.empty or base.empty:
            continue
        for metric in ("final", "auc"):
            x, y = ours[metric].to_numpy(float), base[metric].to_numpy(float)
            keys = {"env": env, "buffer": buf, "metric": metric}
            rows.append(_comparison(x, y, **keys, algo=algo, baseline=baseline))
    return pd.DataFrame(rows, columns=list(VERSUS_COLUMNS))


def _comparison(x: np.ndarray, y: np.ndarray, **keys: Any) -> dict[str, Any]:
    """One comparison row: ``keys``, then the sizes and means of ``x`` and ``y``, their
    difference with its CI and p-value (:func:`difference_test`), P(improvement) (Mann-Whitney
    U / (n_x n_y), ties half) and the verdict."""
    from scipy import stats

    lo, hi, p = difference_test(x, y)
    u = stats.mannwhitneyu(x, y, alternative="two-sided").statistic
    return {
        **keys,
        "n_algo": x.size,
        "n_baseline": y.size,
        "algo_mean": x.mean(),
        "baseline_mean": y.mean(),
        "difference": x.mean() - y.mean(),
        "ci_low": lo,
        "ci_high": hi,
        "p_improvement": float(u) / (x.size * y.size),
        "verdict": verdict(lo, hi),
        "p_value": p,
    }


#: The columns of :func:`versus`; :func:`with_holm` adds ``p_holm`` and ``verdict_holm``.
VERSUS_COLUMNS: tuple[str, ...] = (
    "env",
    "buffer",
    "metric",
    "algo",
    "baseline",
    "n_algo",
    "n_baseline",
    "algo_mean",
    "baseline_mean",
    "difference",
    "ci_low",
    "ci_high",
    "p_improvement",
    "verdict",
    "p_value",
)


def verdict(ci_low: float, ci_high: float) -> str:
    """``better`` / ``worse`` where the 95% CI of a difference lies above / below 0, else
    ``not separated`` (``-`` without a CI)."""
    if not (np.isfinite(ci_low) and np.isfinite(ci_high)):
        return "-"
    return "better" if ci_low > 0 else "worse" if ci_high < 0 else "not separated"


def with_holm(*frames: pd.DataFrame, alpha: float = 0.05) -> list[pd.DataFrame]:
    """The frames (each with ``p_value`` and ``verdict``) as ONE family of comparisons,
    corrected by Holm-Bonferroni: each gains ``p_holm`` (the Holm-adjusted p over the rows of
    all frames, :func:`torchrl_dqbs.train.report.stats.holm`) and ``verdict_holm``, its ``verdict``
    where ``p_holm < alpha`` and ``not separated`` elsewhere (``-`` without a p-value). With
    alpha = 1 - the CIs' confidence, a raw p below alpha implies a better / worse verdict, so
    correction only ever turns better or worse into not separated."""
    from torchrl_dqbs.train.report import stats

    sizes = [len(f) for f in frames]
    raw = [q for f in frames if len(f) for q in f["p_value"].to_numpy(float)]
    adjusted = stats.holm(raw)
    out, start = [], 0
    for frame, n in zip(frames, sizes):
        f = frame.copy()
        if not n:  # an empty table (no such comparison) has no columns to add to
            out.append(f)
            continue
        f["p_holm"] = adjusted[start : start + n]
        f["verdict_holm"] = [
            "-" if not np.isfinite(q) else v if q < alpha else "not separated"
            for v, q in zip(f["verdict"], f["p_holm"])
        ]
        out.append(f)
        start += n
    return out


def _versus_table(df: pd.DataFrame) -> pd.DataFrame:
    """:func:`versus` of DQBS against each other algorithm of a comparison sweep, by env,
    buffer, baseline (DQN first); empty for an ablation (it has no such table)."""
    if swept_keys(df):
        return pd.DataFrame()
    baselines = [a for a in _ALGO_ORDER if a != "dqbs"]
    # only the baselines the runs have: pandas deprecates concatenating empty frames
    found = [t for t in (versus(df, "dqbs", b) for b in baselines) if not t.empty]
    if not found:
        return pd.DataFrame()
    table = pd.concat(found, ignore_index=True)
    key = table.apply(
        lambda r: (
            _order(r["env"], _ENV_ORDER),
            _order(r["buffer"], _BUFFER_ORDER),
            _order(r["baseline"], baselines),
        ),
        axis=1,
    )
    return table.iloc[sorted(range(len(table)), key=lambda i: key.iloc[i])].reset_index(drop=True)


def _paper_buffer_table(df: pd.DataFrame) -> pd.DataFrame:
    """:func:`versus` of ``buffer=paper_prioritized`` (the paper code's prioritized replay)
    against ``buffer=prioritized`` (standard PER) per env x algorithm; empty unless the runs
    hold both, or for an ablation."""
    if swept_keys(df) or not {"paper_prioritized", "prioritized"} <= set(df["buffer"]):
        return pd.DataFrame()
    return versus(df, "paper_prioritized", "prioritized", between="buffer")


#: Bootstrap resamples of the rliable statistics (rliable's own default is 50000 for
#: aggregates and 2000 for profiles; ``--reps`` sets it).
DEFAULT_REPS = 2000


METRICS: tuple[str, ...] = ("final", "auc")


def _require_rliable() -> None:
    try:
        import rliable.library
        import rliable.metrics  # noqa: F401
    except ImportError as e:
        raise ReportError(
            f"the report's statistics need rliable ({e}): "
            "pip install -e '.[report]' -c constraints.txt"
        ) from None


def _complete_runs(df: pd.DataFrame, extra: Sequence[str]) -> pd.DataFrame:
    runs = run_table(df)
    runs = runs[
        (runs["status"] == "complete")
        & runs["env"].notna()
        & runs["algo"].notna()
        & runs["buffer"].notna()
    ].copy()
    keys = [*CELL_KEYS, *extra]
    runs["_gkey"] = [tuple(_hashable(r[k]) for k in keys) for _, r in runs.iterrows()]
    return runs


def _setting(gkey: tuple, extra: Sequence[str]) -> str:
    return " ".join(f"{k}={_fmt_value(v)}" for k, v in zip(extra, gkey[len(CELL_KEYS) :]))


def cell_statistics(
    df: pd.DataFrame, group_by: Sequence[str] | None = None, reps: int = DEFAULT_REPS
) -> pd.DataFrame:
    """Per group (env, buffer, algo, the swept keys) and metric (final, auc): n_seeds, mean
    and IQM of the complete seeds with their 95% percentile bootstrap CIs over seeds
    (:func:`torchrl_dqbs.train.report.stats.interval_estimates`, rliable; one task, so the
    stratified bootstrap is the plain one; NaN for one seed)."""
    from torchrl_dqbs.train.report import stats

    extra = _resolve_group_by(df, group_by)
    runs = _complete_runs(df, extra)
    rows = []
    for gkey in sorted(runs["_gkey"].unique(), key=lambda r: _group_sort_key(r, extra)):
        members = runs[runs["_gkey"] == gkey]
        for metric in METRICS:
            est = stats.interval_estimates(members[metric].to_numpy(float), reps=reps)
            row = dict(zip([*CELL_KEYS, *extra], gkey))
            row.update(metric=metric, n_seeds=len(members))
            for name, (p, lo, hi) in est.items():
                row[name], row[f"{name}_ci_low"], row[f"{name}_ci_high"] = p, lo, hi
            rows.append(row)
    cols = [
        *CELL_KEYS,
        *extra,
        "metric",
        "n_seeds",
        "mean",
        "mean_ci_low",
        "mean_ci_high",
        "iqm",
        "iqm_ci_low",
        "iqm_ci_high",
    ]
    out = pd.DataFrame(rows, columns=cols)
    out.attrs["group_by"] = extra
    return out


def _improvement_pairs(gkeys: Sequence[tuple], extra: Sequence[str], algo: str) -> list:
    """(A, B) pairs of one cell's groups: A is ``algo`` (at any setting), B any other group;
    two settings of ``algo`` are paired once, in sort order."""
    order = sorted(gkeys, key=lambda r: _group_sort_key(r, extra))
    pairs = []
    for i, a in enumerate(order):
        if a[2] != algo:
            continue
        for j, b in enumerate(order):
            if b == a or (b[2] == algo and j < i):
                continue
            pairs.append((a, b))
    return pairs


def _cell_pairs(df: pd.DataFrame, extra, algo: str):
    """Per env x buffer cell, in the paper's order, each pair of :func:`_improvement_pairs`
    with its two groups' runs: ``(env, buffer, a, b, runs of a, runs of b)``."""
    runs = _complete_runs(df, extra)
    cells = sorted(
        {g[:2] for g in runs["_gkey"]},
        key=lambda c: (_order(c[0], _ENV_ORDER), _order(c[1], _BUFFER_ORDER)),
    )
    for env, buf in cells:
        here = runs[(runs["env"] == env) & (runs["buffer"] == buf)]
        for a, b in _improvement_pairs(list(here["_gkey"].unique()), extra, algo):
            yield env, buf, a, b, here[here["_gkey"] == a], here[here["_gkey"] == b]


def improvement(
    df: pd.DataFrame,
    group_by: Sequence[str] | None = None,
    algo: str = "dqbs",
    reps: int = DEFAULT_REPS,
) -> pd.DataFrame:
    """Probability of improvement per env x buffer and metric: P(a seed of ``algo`` (at each
    swept setting) ends above a seed of each other group of the cell) + 0.5 P(tie), over
    all seed pairs, with its 95% bootstrap CI (each side's seeds resampled independently;
    :func:`torchrl_dqbs.train.report.stats.probability_of_improvement_ci`, rliable; NaN unless
    both sides have 2 seeds)."""
    from torchrl_dqbs.train.report import stats

    extra = _resolve_group_by(df, group_by)
    rows = []
    for env, buf, a, b, xa, xb in _cell_pairs(df, extra, algo):
        for metric in METRICS:
            p, lo, hi = stats.probability_of_improvement_ci(
                xa[metric].to_numpy(float), xb[metric].to_numpy(float), reps=reps
            )
            rows.append(
                {
                    "env": env,
                    "buffer": buf,
                    "metric": metric,
                    "algo": a[2],
                    "algo_setting": _setting(a, extra),
                    "baseline": b[2],
                    "baseline_setting": _setting(b, extra),
                    "n_algo": len(xa),
                    "n_baseline": len(xb),
                    "p_improvement": p,
                    "ci_low": lo,
                    "ci_high": hi,
                }
            )
    return pd.DataFrame(
        rows,
        columns=[
            "env",
            "buffer",
            "metric",
            "algo",
            "algo_setting",
            "baseline",
            "baseline_setting",
            "n_algo",
            "n_baseline",
            "p_improvement",
            "ci_low",
            "ci_high",
        ],
    )


def settings_versus(
    df: pd.DataFrame, group_by: Sequence[str] | None = None, algo: str = "dqbs"
) -> pd.DataFrame:
    """An ablation's comparisons: per env x buffer, ``algo`` at each swept setting against
    each other group of the cell (the pairs of :func:`improvement`), as :func:`versus` rows
    (difference of the means, its 95% bootstrap CI, p-value, P(improvement), verdict) with
    ``algo_setting`` and ``baseline_setting``."""
    extra = _resolve_group_by(df, group_by)
    rows = []
    for env, buf, a, b, xa, xb in _cell_pairs(df, extra, algo):
        for metric in METRICS:
            x, y = xa[metric].to_numpy(float), xb[metric].to_numpy(float)
            keys = {"env": env, "buffer": buf, "metric": metric, "algo": a[2]}
            row = _comparison(x, y, **keys, baseline=b[2])
            row.update(algo_setting=_setting(a, extra), baseline_setting=_setting(b, extra))
            rows.append(row)
    return pd.DataFrame(rows, columns=[*VERSUS_COLUMNS, "algo_setting", "baseline_setting"])


def normalization(df: pd.DataFrame, best: Mapping[str, float] | None = None) -> pd.DataFrame:
    """Per env of the complete runs: the random policy's return (measured, the env's
    ``random_return`` in ``conf/env/<env>.yaml``), the best reachable return and where it
    comes from: ``best`` (e.g. a literature value given with ``--best``), else the env's
    ``best_return`` where it is known exactly (CartPole), else the best final return observed
    over all complete runs of that env in these data. ``usable`` is False where the env has
    no random-policy value or best <= random."""
    best = dict(best or {})
    runs = _complete_runs(df, [])
    rows = []
    for env in sorted(runs["env"].unique(), key=lambda e: _order(e, _ENV_ORDER)):
        finals = runs.loc[runs["env"] == env, "final"].to_numpy(float)
        facts = catalog.envs().get(env)
        rnd = facts.random_return if facts else None
        if env in best:
            b, src = float(best[env]), "given (--best)"
        elif facts is not None and facts.best_return is not None:
            b, src = facts.best_return, facts.best_return_source
        else:
            b, src = (
                float(np.max(finals)),
                (
                    f"best final return observed over the {finals.size} "
                    "complete run(s) of this env in these data"
                ),
            )
        rows.append(
            {
                "env": env,
                "random": rnd[0] if rnd else math.nan,
                "random_ci_low": rnd[1] if rnd else math.nan,
                "random_ci_high": rnd[2] if rnd else math.nan,
                "random_episodes": rnd[3] if rnd else 0,
                "best": b,
                "best_source": src,
                "usable": bool(rnd) and b > rnd[0],
            }
        )
    return pd.DataFrame(
        rows,
        columns=[
            "env",
            "random",
            "random_ci_low",
            "random_ci_high",
            "random_episodes",
            "best",
            "best_source",
            "usable",
        ],
    )


def normalized_runs(
    df: pd.DataFrame, group_by: Sequence[str] | None = None, best: Mapping[str, float] | None = None
) -> pd.DataFrame:
    """The complete runs of the usable envs (:func:`normalization`) with ``final_norm`` and
    ``auc_norm``: (return - random) / (best - random)."""
    from torchrl_dqbs.train.report import stats

    extra = _resolve_group_by(df, group_by)
    runs = _complete_runs(df, extra)
    norm = normalization(df, best).set_index("env")
    runs = runs[
        runs["env"].map(lambda e: bool(norm.loc[e, "usable"]) if e in norm.index else False)
    ].copy()
    for metric in METRICS:
        runs[f"{metric}_norm"] = [
            float(stats.normalize(v, norm.loc[e, "random"], norm.loc[e, "best"]))
            for e, v in zip(runs["env"], runs[metric])
        ]
    runs.attrs["group_by"] = extra
    return runs


def _score_matrix(
    members: pd.DataFrame, column: str, envs: Sequence[Any]
) -> tuple[np.ndarray, int, list[int]]:
    """(runs, envs) matrix of ``column``; each env keeps its first n seeds (sorted), n the
    smallest seed count among ``envs`` (rliable's bootstrap needs a rectangle)."""
    per_env = [
        members[members["env"] == e].sort_values("seed", key=lambda s: s.map(_value_key))
        for e in envs
    ]
    counts = [len(p) for p in per_env]
    n = min(counts)
    return np.column_stack([p[column].to_numpy(float)[:n] for p in per_env]), n, counts


def _profile_key(gkey: tuple) -> tuple:
    """Across envs a group is (buffer, algo, *swept values)."""
    return gkey[1:]


def aggregate(
    df: pd.DataFrame,
    group_by: Sequence[str] | None = None,
    best: Mapping[str, float] | None = None,
    reps: int = DEFAULT_REPS,
) -> pd.DataFrame:
    """Across envs, per buffer x algo (x swept keys) and metric, on normalized scores
    (:func:`normalized_runs`): mean, IQM and optimality gap (mean shortfall below 1) of
    all runs of all envs, with 95% stratified bootstrap CIs (runs resampled within each env;
    rliable). ``n_runs`` seeds per env enter (``n_runs_available`` lists each env's count:
    where they differ each env keeps its first ``n_runs`` seeds in sorted order)."""
    from torchrl_dqbs.train.report import stats

    runs = normalized_runs(df, group_by, best)
    extra = runs.attrs["group_by"]
    funcs = {"mean": stats.mean, "iqm": stats.iqm, "optimality_gap": stats.optimality_gap}
    keys = ["buffer", "algo", *extra]
    rows = []
    groups = sorted(
        {_profile_key(g) for g in runs["_gkey"]}, key=lambda r: _group_sort_key((None, *r), extra)
    )
    for pkey in groups:
        members = runs[runs["_gkey"].map(_profile_key) == pkey]
        envs = sorted(members["env"].unique(), key=lambda e: _order(e, _ENV_ORDER))
        for metric in METRICS:
            m, n, counts = _score_matrix(members, f"{metric}_norm", envs)
            est = stats.interval_estimates(m, funcs, reps=reps)
            row = dict(zip(keys, pkey))
            row.update(
                metric=metric,
                envs=" ".join(map(str, envs)),
                n_envs=len(envs),
                n_runs=n,
                n_runs_available=" ".join(map(str, counts)),
            )
            for name, (p, lo, hi) in est.items():
                row[name], row[f"{name}_ci_low"], row[f"{name}_ci_high"] = p, lo, hi
            rows.append(row)
    cols = [*keys, "metric", "envs", "n_envs", "n_runs", "n_runs_available"]
    cols += [f"{k}{s}" for k in funcs for s in ("", "_ci_low", "_ci_high")]
    out = pd.DataFrame(rows, columns=cols)
    out.attrs["group_by"] = extra
    return out


def aggregate_improvement(
    df: pd.DataFrame,
    group_by: Sequence[str] | None = None,
    algo: str = "dqbs",
    reps: int = DEFAULT_REPS,
    best: Mapping[str, float] | None = None,
) -> pd.DataFrame:
    """Across envs, per buffer and metric: P(``algo`` > each other group) averaged over the
    envs both ran (rliable's average probability of improvement), with its 95% stratified
    independent bootstrap CI. Scale-free: the same on raw and normalized returns."""
    from torchrl_dqbs.train.report import stats

    runs = normalized_runs(df, group_by, best)
    extra = runs.attrs["group_by"]
    rows = []
    for buf in sorted(runs["buffer"].unique(), key=lambda b: _order(b, _BUFFER_ORDER)):
        here = runs[runs["buffer"] == buf]
        pseudo = sorted(
            {(None, *_profile_key(g)) for g in here["_gkey"]},
            key=lambda r: _group_sort_key(r, extra),
        )
        for a, b in _improvement_pairs(pseudo, extra, algo):
            xa = here[here["_gkey"].map(_profile_key) == a[1:]]
            xb = here[here["_gkey"].map(_profile_key) == b[1:]]
            envs = sorted(set(xa["env"]) & set(xb["env"]), key=lambda e: _order(e, _ENV_ORDER))
            if not envs:
                continue
            for metric in METRICS:
                ma, na, _ = _score_matrix(xa, f"{metric}_norm", envs)
                mb, nb, _ = _score_matrix(xb, f"{metric}_norm", envs)
                p, lo, hi = stats.probability_of_improvement_ci(ma, mb, reps=reps)
                rows.append(
                    {
                        "buffer": buf,
                        "metric": metric,
                        "algo": a[2],
                        "algo_setting": _setting(a, extra),
                        "baseline": b[2],
                        "baseline_setting": _setting(b, extra),
                        "envs": " ".join(map(str, envs)),
                        "n_algo": na,
                        "n_baseline": nb,
                        "p_improvement": p,
                        "ci_low": lo,
                        "ci_high": hi,
                    }
                )
    return pd.DataFrame(
        rows,
        columns=[
            "buffer",
            "metric",
            "algo",
            "algo_setting",
            "baseline",
            "baseline_setting",
            "envs",
            "n_algo",
            "n_baseline",
            "p_improvement",
            "ci_low",
            "ci_high",
        ],
    )
