"""The report's tables as DataFrames: per-group summaries, comparisons, the rliable statistics
and the normalized aggregates across envs (every estimator is :mod:`.stats`'s)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from torchrl_dqbs.train.report import catalog, stats

from .runs import (
    CELL_KEYS,
    ReportError,
    fmt_value,
    group_key,
    hashable,
    order_key,
    resolve_group_by,
    run_table,
    swept_keys,
    value_key,
)

#: Bootstrap resamples of the rliable statistics (``--reps``).
DEFAULT_REPS = 2000
METRICS = ("final", "auc")
VERSUS_COLUMNS = tuple(
    "env buffer metric algo baseline n_algo n_baseline algo_mean baseline_mean difference ci_low "
    "ci_high p_improvement verdict p_value".split()
)
_PAIR = ("algo", "algo_setting", "baseline", "baseline_setting")
_POI = ("n_algo", "n_baseline", "p_improvement", "ci_low", "ci_high")


def with_groups(runs: pd.DataFrame, extra=()) -> pd.DataFrame:
    """``runs`` with env, buffer and algo, and their group ``_gkey`` (those and ``extra``)."""
    runs = runs.dropna(subset=list(CELL_KEYS)).copy()
    rows = runs[[*CELL_KEYS, *extra]].itertuples(index=False)
    runs["_gkey"] = [tuple(map(hashable, r)) for r in rows]
    return runs


def complete_runs(df: pd.DataFrame, extra=()) -> pd.DataFrame:
    runs = run_table(df)
    return with_groups(runs[runs["status"] == "complete"], extra)


def groups(runs: pd.DataFrame, column: str = "_gkey") -> list[tuple[tuple, pd.DataFrame]]:
    """Each group key of ``column`` (tuples, compared whole) in order, with its runs."""
    order = sorted(runs[column].unique(), key=group_key)
    return [(k, runs[runs[column].map(lambda g: g == k)]) for k in order]  # noqa: B023


def envs_of(runs: pd.DataFrame) -> list:
    return sorted(runs["env"].unique(), key=order_key)


def summarize(df: pd.DataFrame, group_by=None) -> pd.DataFrame:
    """Per group (env, buffer, algo, the swept keys or ``group_by``, in ``attrs['group_by']``):
    the complete seeds, the others' count, and the final return's and AUC's mean, sample std
    and 95% bootstrap CI (:func:`~.stats.bootstrap_ci`)."""
    extra = resolve_group_by(df, group_by)
    keys, rows = [*CELL_KEYS, *extra], []
    for gkey, members in groups(with_groups(run_table(df), extra)):
        done = members[members["status"] == "complete"]
        row = dict(zip(keys, gkey), n_seeds=len(done), n_not_complete=len(members) - len(done))
        row["seeds"] = " ".join(str(s) for s in sorted(done["seed"], key=value_key))
        for m in METRICS:
            x = done[m].to_numpy(float)
            row[f"{m}_mean"] = float(np.mean(x)) if x.size else math.nan
            row[f"{m}_std"] = float(np.std(x, ddof=1)) if x.size > 1 else math.nan
            row[f"{m}_ci_low"], row[f"{m}_ci_high"] = stats.bootstrap_ci(x)
        rows.append(row)
    columns = [*keys, "n_seeds", "seeds", "n_not_complete"]
    columns += [f"{m}_{s}" for m in METRICS for s in ("mean", "std", "ci_low", "ci_high")]
    out = pd.DataFrame(rows, columns=columns)
    out.attrs["group_by"] = extra
    return out


def verdict(ci_low: float, ci_high: float) -> str:
    """``better`` / ``worse`` / ``not separated``: the 95% CI of a difference above, below or
    around 0 (``-`` without a CI)."""
    if not (np.isfinite(ci_low) and np.isfinite(ci_high)):
        return "-"
    return "better" if ci_low > 0 else "worse" if ci_high < 0 else "not separated"


def _comparison(x: np.ndarray, y: np.ndarray, **keys) -> dict:
    """``keys`` and :data:`VERSUS_COLUMNS`' statistics of ``x`` against ``y``."""
    lo, hi, p = stats.difference_test(x, y)
    out = {"n_algo": x.size, "n_baseline": y.size, "algo_mean": x.mean(), "ci_low": lo}
    out |= {"baseline_mean": y.mean(), "difference": x.mean() - y.mean(), "ci_high": hi}
    pi = stats.probability_of_improvement(x, y)
    return keys | out | {"p_improvement": pi, "verdict": verdict(lo, hi), "p_value": p}


def versus(df: pd.DataFrame, algo: str, baseline=None, *, between: str = "algo") -> pd.DataFrame:
    """``algo`` against ``baseline`` (None: each other algorithm) per env x buffer and metric
    (:func:`settings_versus`' rows); ``between="buffer"``: two buffers, per env x algorithm
    (the ``buffer`` column then holds the algorithm). Refused for an ablation: its cells'
    seeds are not one sample."""
    if between not in ("algo", "buffer"):
        raise ValueError(f"between={between!r} is invalid: 'algo' or 'buffer'.")
    if swept := swept_keys(df):
        raise ReportError(
            f"versus() pools a cell's seeds, but {', '.join(swept)} vary inside "
            "a cell (an ablation); select one setting of it first"
        )
    if between == "buffer":
        df = df.rename(columns={"algo": "buffer", "buffer": "algo"})
    return settings_versus(df, algo, [], baseline)[list(VERSUS_COLUMNS)]


def versus_all(df: pd.DataFrame, algo: str) -> pd.DataFrame:
    """:func:`versus` of ``algo`` against each other algorithm; empty, without columns, where
    there is none or for an ablation."""
    t = pd.DataFrame() if swept_keys(df) else versus(df, algo)
    return t if len(t) else pd.DataFrame()


def with_holm(*frames: pd.DataFrame, alpha: float = 0.05) -> list[pd.DataFrame]:
    """The frames as ONE family, Holm-corrected: each gains ``p_holm`` and ``verdict_holm``
    (its ``verdict`` where ``p_holm < alpha``, else ``not separated``; ``-`` without a p)."""
    raw = [q for f in frames if len(f) for q in f["p_value"].to_numpy(float)]
    adjusted, out, start = stats.holm(raw), [], 0
    for frame in frames:
        f, n = frame.copy(), len(frame)
        if n:  # an empty table (no such comparison) has no columns to add to
            f["p_holm"] = adjusted[start : start + n]
            f["verdict_holm"] = [
                "-" if not np.isfinite(q) else v if q < alpha else "not separated"
                for v, q in zip(f["verdict"], f["p_holm"])
            ]
        out.append(f)
        start += n
    return out


def _interval_columns(funcs) -> list[str]:
    return [f"{k}{s}" for k in funcs for s in ("", "_ci_low", "_ci_high")]


def _interval_row(keys: dict, matrix, funcs=None, reps: int = DEFAULT_REPS) -> dict:
    for name, (p, lo, hi) in stats.interval_estimates(matrix, funcs, reps=reps).items():
        keys |= {name: p, f"{name}_ci_low": lo, f"{name}_ci_high": hi}
    return keys


def cell_statistics(df: pd.DataFrame, group_by=None, reps: int = DEFAULT_REPS) -> pd.DataFrame:
    """Per group and metric: the mean and IQM of the complete seeds with their 95% bootstrap
    CIs (:func:`~.stats.interval_estimates`)."""
    extra = resolve_group_by(df, group_by)
    keys, rows = [*CELL_KEYS, *extra], []
    for gkey, members in groups(complete_runs(df, extra)):
        for m in METRICS:
            row = dict(zip(keys, gkey), metric=m, n_seeds=len(members))
            rows.append(_interval_row(row, members[m].to_numpy(float), reps=reps))
    return pd.DataFrame(
        rows, columns=[*keys, "metric", "n_seeds", *_interval_columns(["mean", "iqm"])]
    )


def _setting(gkey: tuple, extra) -> str:
    return " ".join(f"{k}={fmt_value(v)}" for k, v in zip(extra, gkey[len(CELL_KEYS) :]))


def _paired(runs: pd.DataFrame, algo: str, extra, column: str = "_gkey"):
    """Per env x buffer cell (of ``column``'s groups: ``_xkey``, per buffer across envs), each
    pair (A, B) of its groups with A ``algo`` at any setting and B any other group (two
    settings of ``algo`` once, in order): ``(cell, keys of the pair, runs of A, runs of B)``."""
    for cell in sorted({g[:2] for g in runs[column]}, key=lambda c: group_key((*c, None))):
        here = groups(runs[[g[:2] == cell for g in runs[column]]], column)
        for i, (a, xa) in enumerate(here):
            for j, (b, xb) in enumerate(here):
                if a[2] == algo and b != a and not (b[2] == algo and j < i):
                    pair = (a[2], _setting(a, extra), b[2], _setting(b, extra))
                    yield cell, dict(zip(_PAIR, pair)), xa, xb


def _improvement(runs, algo: str, extra, reps: int, across_envs: bool) -> pd.DataFrame:
    """P(A > B) of each pair of :func:`_paired` with its 95% bootstrap CI (across envs:
    averaged over the envs both ran, on the first n seeds of each, :func:`score_matrix`)."""
    rows = []
    for (env, buf), pair, xa, xb in _paired(runs, algo, extra, "_xkey" if across_envs else "_gkey"):
        envs = [e for e in envs_of(xa) if e in set(xb["env"])]
        for m in METRICS if envs else ():
            if across_envs:
                (a, na, _), (b, nb, _) = (score_matrix(x, f"{m}_norm", envs) for x in (xa, xb))
            else:
                a, b, na, nb = xa[m].to_numpy(float), xb[m].to_numpy(float), len(xa), len(xb)
            p, lo, hi = stats.probability_of_improvement_ci(a, b, reps=reps)
            where = {"envs": " ".join(map(str, envs))} if across_envs else {"env": env}
            row = where | {"buffer": buf, "metric": m} | pair
            rows.append(row | dict(zip(_POI, (na, nb, p, lo, hi))))
    cell = (
        ["buffer", "metric", *_PAIR, "envs"] if across_envs else ["env", "buffer", "metric", *_PAIR]
    )
    return pd.DataFrame(rows, columns=[*cell, *_POI])


def improvement(df, algo: str, group_by=None, reps: int = DEFAULT_REPS) -> pd.DataFrame:
    """Per env x buffer and metric: P(a seed of ``algo`` at each setting ends above a seed of
    each other group) + 0.5 P(tie), with its 95% bootstrap CI."""
    extra = resolve_group_by(df, group_by)
    return _improvement(complete_runs(df, extra), algo, extra, reps, across_envs=False)


def settings_versus(df: pd.DataFrame, algo: str, group_by=None, baseline=None) -> pd.DataFrame:
    """Per env x buffer and metric, ``algo`` at each swept setting against each other group of
    the cell (``baseline``: of that algorithm): the seed counts, the means, the difference with
    its 95% bootstrap CI and p-value (:func:`~.stats.difference_test`), P(improvement), the
    verdict, ``algo_setting`` and ``baseline_setting``."""
    extra, rows = resolve_group_by(df, group_by), []
    for (env, buf), pair, xa, xb in _paired(complete_runs(df, extra), algo, extra):
        for m in METRICS if baseline in (None, pair["baseline"]) else ():
            keys = {"env": env, "buffer": buf, "metric": m, "algo": pair["algo"]}
            row = _comparison(xa[m].to_numpy(float), xb[m].to_numpy(float), **keys)
            rows.append(row | {"baseline": pair["baseline"]} | pair)
    return pd.DataFrame(rows, columns=[*VERSUS_COLUMNS, "algo_setting", "baseline_setting"])


def normalization(df: pd.DataFrame, best=None) -> pd.DataFrame:
    """Per env: the random policy's measured return (``conf/env/<env>.yaml``) and the best
    reachable one: ``best``'s, else the env's exact ``best_return``, else the best final
    return in these data; ``usable``: a random return exists and best > random."""
    best, rows, runs = dict(best or {}), [], complete_runs(df)
    for env in envs_of(runs):
        finals = runs.loc[runs["env"] == env, "final"].to_numpy(float)
        facts = catalog.envs().get(env)
        rnd = (facts.random_return if facts else None) or (math.nan, math.nan, math.nan, 0)
        if env in best:
            b, src = float(best[env]), "given (--best)"
        elif facts is not None and facts.best_return is not None:
            b, src = facts.best_return, facts.best_return_source
        else:
            b = float(np.max(finals))
            src = f"best final return observed over the {finals.size} complete run(s) of this env in these data"
        rows.append([env, *rnd, b, src, bool(np.isfinite(rnd[0]) and b > rnd[0])])
    cols = ["env", "random", "random_ci_low", "random_ci_high", "random_episodes", "best"]
    return pd.DataFrame(rows, columns=[*cols, "best_source", "usable"])


def normalized_runs(df: pd.DataFrame, group_by=None, best=None) -> pd.DataFrame:
    """The complete runs of the usable envs with ``final_norm`` and ``auc_norm``, and their
    groups across envs ``_xkey``: (None, buffer, algo, *swept values)."""
    extra = resolve_group_by(df, group_by)
    norm = normalization(df, best).set_index("env")
    runs = complete_runs(df, extra)
    runs = runs[runs["env"].map(lambda e: e in norm.index and bool(norm.loc[e, "usable"]))].copy()
    for m in METRICS:
        runs[f"{m}_norm"] = [
            float(stats.normalize(v, norm.loc[e, "random"], norm.loc[e, "best"]))
            for e, v in zip(runs["env"], runs[m])
        ]
    runs["_xkey"] = [(None, *g[1:]) for g in runs["_gkey"]]
    runs.attrs["group_by"] = extra
    return runs


def score_matrix(members: pd.DataFrame, column: str, envs):
    """``(matrix (runs, envs) of column, n, each env's count)``: each env keeps its first n
    seeds (sorted), n the smallest count (rliable's bootstrap needs a rectangle)."""
    by_seed = lambda s: s.map(value_key)  # noqa: E731
    per_env = [members[members["env"] == e].sort_values("seed", key=by_seed) for e in envs]
    n = min(map(len, per_env))
    matrix = np.column_stack([p[column].to_numpy(float)[:n] for p in per_env])
    return matrix, n, [len(p) for p in per_env]


def aggregate(df: pd.DataFrame, group_by=None, best=None, reps: int = DEFAULT_REPS):
    """Across envs, per group and metric, on normalized scores: mean, IQM and optimality gap
    with their 95% stratified bootstrap CIs (``n_runs`` seeds per env, :func:`score_matrix`)."""
    runs = normalized_runs(df, group_by, best)
    extra, rows = runs.attrs["group_by"], []
    funcs = {"mean": stats.mean, "iqm": stats.iqm, "optimality_gap": stats.optimality_gap}
    for group, members in groups(runs, "_xkey"):
        envs = envs_of(members)
        for m in METRICS:
            matrix, n, counts = score_matrix(members, f"{m}_norm", envs)
            row = dict(zip(["buffer", "algo", *extra], group[1:]), metric=m)
            row |= {"envs": " ".join(map(str, envs)), "n_envs": len(envs), "n_runs": n}
            row["n_runs_available"] = " ".join(map(str, counts))
            rows.append(_interval_row(row, matrix, funcs, reps))
    cols = ["buffer", "algo", *extra, "metric", "envs", "n_envs", "n_runs", "n_runs_available"]
    out = pd.DataFrame(rows, columns=cols + _interval_columns(funcs))
    out.attrs["group_by"] = extra
    return out


def aggregate_improvement(df, algo: str, group_by=None, reps: int = DEFAULT_REPS, best=None):
    """:func:`improvement` across envs, averaged over the envs both ran."""
    runs = normalized_runs(df, group_by, best)
    return _improvement(runs, algo, runs.attrs["group_by"], reps, across_envs=True)
