"""The report's figures: learning curves (seaborn) and performance profiles (rliable's
``plot_utils``), saved as PNG where a path is given."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from torchrl_dqbs.train.report import catalog, stats

from .runs import (
    ReportError,
    algo_label,
    env_label,
    fmt_value,
    in_budget,
    order_key,
    resolve_group_by,
)
from .tables import (
    DEFAULT_REPS,
    METRICS,
    envs_of,
    groups,
    normalized_runs,
    score_matrix,
    with_groups,
)


def _label(gkey: tuple, extra: Sequence[str], n: int) -> str:
    parts = [algo_label(gkey[2])] + [f"{k}={fmt_value(v)}" for k, v in zip(extra, gkey[3:])]
    return f"{' '.join(parts)} (n={n})"


def _palette(labels: dict[tuple, str], extra: Sequence[str]) -> dict:
    """Label -> colour, from group -> label: each algorithm's ``colour`` (``conf/algo/``)
    without swept keys; with them a sequential map over the settings, one per algorithm."""
    import seaborn as sns

    if not extra:
        spare = iter(sns.color_palette("tab10", len(labels)))
        known = lambda a: getattr(catalog.algos().get(a), "colour", None)  # noqa: E731
        return {lab: known(g[2]) or next(spare) for g, lab in labels.items()}
    out, algos = {}, sorted({g[2] for g in labels}, key=order_key)
    for a, cmap in zip(algos, ["viridis", "plasma", "cividis", "magma"] * len(algos)):
        mine = [lab for g, lab in labels.items() if g[2] == a]
        out |= dict(zip(mine, sns.color_palette(cmap, len(mine) + 1)))
    return out


def _curves(df: pd.DataFrame, extra: Sequence[str]):
    """The complete runs' evaluations in budget, each labelled with its group, the groups'
    labels in order and their palette."""
    d = with_groups(in_budget(df), extra)
    labels = {g: _label(g, extra, x["run_dir"].nunique()) for g, x in groups(d)}
    d["line"] = d["_gkey"].map(labels)
    return d, list(labels.values()), _palette(labels, extra)


def _ylabel(df: pd.DataFrame) -> str:
    gammas = sorted(df["eval_gamma"].dropna().unique())
    return f"smoothed greedy return (gamma {', '.join(f'{g:g}' for g in gammas) or '0.999'})"


def _save(grid_or_fig, path) -> None:
    import matplotlib.pyplot as plt

    fig = getattr(grid_or_fig, "figure", grid_or_fig)
    if path is not None:
        fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_comparison(df: pd.DataFrame, path: str | os.PathLike | None = None, group_by=None):
    """One panel per env (rows) x buffer (columns): the mean ``return_smoothed`` over seeds with
    a +-1 sample-std band (``seaborn.relplot``, ``errorbar="sd"``), one line per group (algo,
    plus the swept keys: an ablation's figure is this of its env x buffer); complete runs
    only. Returns the ``FacetGrid``."""
    import seaborn as sns

    extra = resolve_group_by(df, group_by)
    d, labels, palette = _curves(df, extra)
    if d.empty:
        raise ReportError("no complete run to plot")
    envs = envs_of(d)
    bufs = sorted(d["buffer"].unique(), key=order_key)
    grid = sns.relplot(
        d, x="episode", y="return_smoothed", hue="line", hue_order=labels, palette=palette,
        row="env", row_order=envs, col="buffer", col_order=bufs, kind="line", errorbar="sd",
        height=3.8, aspect=1.35, facet_kws={"sharey": False, "sharex": False},
    )  # fmt: skip
    for (env, buf), ax in grid.axes_dict.items():
        ax.set_title(f"{env_label(env)} / {buf} replay")
        ax.grid(True, alpha=0.3)
    grid.set_axis_labels("episode", _ylabel(d))
    grid.legend.set_title("mean over seeds,\nband +-1 std")
    _save(grid, path)
    return grid


def plot_performance_profile(
    df: pd.DataFrame, path=None, group_by=None, best: Mapping[str, float] | None = None,
    reps: int = DEFAULT_REPS,
):  # fmt: skip
    """Performance profiles (Agarwal et al. 2021) per buffer (columns) and metric (rows): the
    fraction of runs over all usable envs whose normalized score exceeds tau, one line per
    group with its 95% stratified bootstrap band (:func:`~.stats.performance_profile`, drawn
    by ``rliable.plot_utils.plot_performance_profiles``). Returns the ``Figure``."""
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    runs = normalized_runs(df, group_by, best)
    if runs.empty:
        raise ReportError("no complete run of an env with a normalization to profile")
    extra = runs.attrs["group_by"]
    bufs = sorted(runs["buffer"].unique(), key=order_key)
    scores = runs[[f"{m}_norm" for m in METRICS]].to_numpy(float)
    lo = min(0.0, math.floor(np.nanmin(scores) * 20) / 20)
    taus = np.linspace(lo, max(1.0, math.ceil(np.nanmax(scores) * 20) / 20), 101)
    envs = envs_of(runs)
    fig, axes = plt.subplots(len(METRICS), len(bufs), squeeze=False, layout="constrained",
                             figsize=(5.2 * len(bufs), 3.8 * len(METRICS)))  # fmt: skip
    for c, buf in enumerate(bufs):
        here = runs[runs["buffer"] == buf]
        for r, metric in enumerate(METRICS):
            profiles, cis, labels = {}, {}, {}
            for g, members in groups(here, "_xkey"):
                mine = envs_of(members)
                m, _, _ = score_matrix(members, f"{metric}_norm", mine)
                label = _label(g, extra, m.size)
                if mine != envs:
                    label += f" [{', '.join(map(env_label, mine))}]"
                prof, ci = stats.performance_profile({label: m}, taus, reps=reps)
                profiles[label] = prof[label]
                if np.isfinite(ci[label]).all():
                    cis[label] = ci[label]
                labels[g] = label
            palette = _palette(labels, extra)
            ax = plot_utils.plot_performance_profiles(
                profiles, taus, cis, ax=axes[r][c], colors=palette,
                xlabel="normalized score tau (0 = random policy, 1 = best)",
                ylabel="fraction of runs with score > tau", labelsize="medium",
                ticklabelsize="small",
            )  # fmt: skip
            ax.set_title(f"{buf} replay: {'final' if metric == 'final' else 'AUC'}")
            ax.set_ylim(-0.02, 1.02)
            ax.legend(fontsize="small", loc="best")
    fig.suptitle(
        f"performance profiles over {', '.join(map(env_label, envs))} "
        "(n = runs; band: 95% stratified bootstrap CI)"
    )
    _save(fig, path)
    return fig
