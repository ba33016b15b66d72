"""The report's figures: the paper's Figure 2 form, ablation curves, performance profiles.

They build :class:`matplotlib.figure.Figure` objects directly (no pyplot, no global
backend switch; PNGs are rendered by Agg)."""

from __future__ import annotations

import math
import os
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
    ReportError,
    _fmt_value,
    _group_sort_key,
    _hashable,
    _in_budget,
    _order,
    _resolve_group_by,
    algo_label,
    env_label,
)
from .tables import (
    DEFAULT_REPS,
    METRICS,
    _profile_key,
    _score_matrix,
    normalized_runs,
)


def _group_curves(df: pd.DataFrame, keys: Sequence[str]):
    """(group key tuple, episodes, mean, std, n) per group of complete runs, sorted."""
    d = _in_budget(df)
    groups: dict[tuple, pd.DataFrame] = {}
    for _, part in d.groupby("run_dir", sort=False):
        first = part.iloc[0]
        groups.setdefault(tuple(_hashable(first[k]) for k in keys), []).append(part)
    out = []
    extra = keys[3:]
    for gkey in sorted(groups, key=lambda r: _group_sort_key(r, extra)):
        wide = pd.concat(
            [
                p.set_index("episode")["return_smoothed"].rename(i)
                for i, p in enumerate(groups[gkey])
            ],
            axis=1,
        ).sort_index()
        full = wide.dropna()  # the episodes every seed evaluated
        wide = full if len(full) else wide
        vals = wide.to_numpy(float)
        mean = np.nanmean(vals, axis=1)
        std = np.nanstd(vals, axis=1)  # population std (ddof=0), as numpy.std
        out.append((gkey, wide.index.to_numpy(float), mean, std, len(groups[gkey])))
    return out


def _cells(df: pd.DataFrame) -> tuple[list, list]:
    runs = df.drop_duplicates("run_dir")
    runs = runs[runs["status"] == "complete"]
    envs = sorted(runs["env"].dropna().unique(), key=lambda e: _order(e, _ENV_ORDER))
    bufs = sorted(runs["buffer"].dropna().unique(), key=lambda b: _order(b, _BUFFER_ORDER))
    return envs, bufs


def _line_label(gkey: tuple, extra: Sequence[str], n: int, with_algo: bool = True) -> str:
    parts = [algo_label(gkey[2])] if with_algo else []
    parts += [f"{k}={_fmt_value(v)}" for k, v in zip(extra, gkey[3:])]
    return f"{' '.join(parts)} (n={n})"


def _style_panel(ax, df: pd.DataFrame, env: Any, buf: Any, suffix: str = "") -> None:
    ax.set_title(f"{env_label(env)} / {buf} replay{suffix}")
    ax.set_xlabel("episode")
    gammas = sorted(df.loc[df["env"] == env, "eval_gamma"].dropna().unique())
    discount = ", ".join(f"{g:g}" for g in gammas) or "0.999"  # the trainer's default
    ax.set_ylabel(f"smoothed greedy return (gamma {discount})")
    ax.grid(True, alpha=0.3)


def plot_comparison(
    df: pd.DataFrame, path: str | os.PathLike | None = None, group_by: Sequence[str] | None = None
):
    """The paper's Figure 2 form: one panel per env x buffer (rows env, columns buffer),
    mean ``return_smoothed`` over seeds with a +-1 std band, one line per group (algo,
    plus the swept keys if any), complete runs only. Saved as PNG to ``path`` if given;
    returns the :class:`~matplotlib.figure.Figure`."""
    from matplotlib.figure import Figure

    extra = _resolve_group_by(df, group_by)
    keys = [*CELL_KEYS, *extra]
    envs, bufs = _cells(df)
    if not envs:
        raise ReportError("no complete run to plot")
    curves = _group_curves(df, keys)
    fig = Figure(figsize=(5.2 * len(bufs), 3.8 * len(envs)), layout="constrained")
    axes = fig.subplots(len(envs), len(bufs), squeeze=False)
    colors = _colors([c[0] for c in curves], extra)
    for r, env in enumerate(envs):
        for c, buf in enumerate(bufs):
            ax = axes[r][c]
            mine = [cv for cv in curves if cv[0][0] == env and cv[0][1] == buf]
            if not mine:
                ax.set_axis_off()
                ax.text(
                    0.5,
                    0.5,
                    f"{env_label(env)} / {buf} replay:\nno complete run",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                )
                continue
            for gkey, x, mean, std, n in mine:
                col = colors[gkey]
                ax.plot(x, mean, color=col, lw=1.6, label=_line_label(gkey, extra, n))
                ax.fill_between(x, mean - std, mean + std, color=col, alpha=0.2, lw=0)
            _style_panel(ax, df, env, buf)
            ax.legend(fontsize="small", loc="best")
    fig.suptitle("mean over seeds, band +-1 std")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def _colors(gkeys: list[tuple], extra: Sequence[str]) -> dict[tuple, Any]:
    """Per algorithm a fixed colour without ablation keys; with them, a sequential map
    over the swept values (per algorithm if several)."""
    from matplotlib import colormaps

    if not extra:
        cycle = colormaps["tab10"].colors
        algos = catalog.algos()
        return {
            g: getattr(algos.get(g[2]), "colour", None) or cycle[i % len(cycle)]
            for i, g in enumerate(gkeys)
        }
    out = {}
    by_cell: dict[tuple, list[tuple]] = {}
    for g in gkeys:
        by_cell.setdefault(g[:3], []).append(g)
    maps = ["viridis", "plasma", "cividis", "magma"]
    algos = sorted({g[2] for g in gkeys}, key=lambda a: _order(a, _ALGO_ORDER))
    for cell, members in by_cell.items():
        cmap = colormaps[maps[algos.index(cell[2]) % len(maps)]]
        members = sorted(members, key=lambda r: _group_sort_key(r, extra))
        for i, g in enumerate(members):
            out[g] = cmap(0.85 * i / max(1, len(members) - 1))
    return out


def plot_ablation(
    df: pd.DataFrame,
    env: Any,
    buffer: Any,
    keys: Sequence[str],
    path: str | os.PathLike | None = None,
):
    """One env x buffer, one line (mean +- std over seeds) per value of the swept
    ``keys`` (and per algorithm where several were run); complete runs only."""
    from matplotlib.figure import Figure

    keys = list(keys)
    allkeys = [*CELL_KEYS, *keys]
    curves = [cv for cv in _group_curves(df, allkeys) if cv[0][0] == env and cv[0][1] == buffer]
    if not curves:
        raise ReportError(f"no complete run for {env} / {buffer}")
    with_algo = len({cv[0][2] for cv in curves}) > 1
    colors = _colors([cv[0] for cv in curves], keys)
    fig = Figure(figsize=(7.0, 4.6), layout="constrained")
    ax = fig.subplots()
    for gkey, x, mean, std, n in curves:
        col = colors[gkey]
        ax.plot(x, mean, color=col, lw=1.6, label=_line_label(gkey, keys, n, with_algo))
        ax.fill_between(x, mean - std, mean + std, color=col, alpha=0.15, lw=0)
    algos = "" if with_algo else f" / {algo_label(curves[0][0][2])}"
    _style_panel(ax, df, env, buffer, f"{algos}: {', '.join(keys)}")
    ax.legend(fontsize="small", loc="best")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def plot_performance_profile(
    df: pd.DataFrame,
    path: str | os.PathLike | None = None,
    group_by: Sequence[str] | None = None,
    best: Mapping[str, float] | None = None,
    reps: int = DEFAULT_REPS,
):
    """Performance profiles (Agarwal et al. 2021): per buffer (columns) and metric (rows:
    final, AUC) the fraction of runs, over all usable envs, whose normalized score
    (:func:`normalized_runs`) is above tau, one line per algo (x swept setting) with its 95%
    stratified bootstrap band (rliable's ``create_performance_profile``)."""
    from matplotlib.figure import Figure

    from torchrl_dqbs.train.report import stats

    runs = normalized_runs(df, group_by, best)
    extra = runs.attrs["group_by"]
    if runs.empty:
        raise ReportError("no complete run of an env with a normalization to profile")
    bufs = sorted(runs["buffer"].unique(), key=lambda b: _order(b, _BUFFER_ORDER))
    scores = runs[[f"{m}_norm" for m in METRICS]].to_numpy(float)
    lo = min(0.0, math.floor(np.nanmin(scores) * 20) / 20)
    hi = max(1.0, math.ceil(np.nanmax(scores) * 20) / 20)
    taus = np.linspace(lo, hi, 101)
    envs = sorted(runs["env"].unique(), key=lambda e: _order(e, _ENV_ORDER))
    fig = Figure(figsize=(5.2 * len(bufs), 3.8 * len(METRICS)), layout="constrained")
    axes = fig.subplots(len(METRICS), len(bufs), squeeze=False)
    pseudo = sorted(
        {(None, *_profile_key(g)) for g in runs["_gkey"]}, key=lambda r: _group_sort_key(r, extra)
    )
    colors = _colors(pseudo, extra)
    for c, buf in enumerate(bufs):
        here = runs[runs["buffer"] == buf]
        for r, metric in enumerate(METRICS):
            ax = axes[r][c]
            for g in pseudo:
                members = here[here["_gkey"].map(_profile_key) == g[1:]]
                if members.empty:
                    continue
                mine = sorted(members["env"].unique(), key=lambda e: _order(e, _ENV_ORDER))
                m, _n, _ = _score_matrix(members, f"{metric}_norm", mine)
                prof, ci = stats.performance_profile({"g": m}, taus, reps=reps)
                label = _line_label(g, extra, m.size)
                if mine != envs:
                    label += f" [{', '.join(env_label(e) for e in mine)}]"
                ax.plot(taus, prof["g"], color=colors[g], lw=1.6, label=label)
                if np.isfinite(ci["g"]).all():
                    ax.fill_between(taus, ci["g"][0], ci["g"][1], color=colors[g], alpha=0.15, lw=0)
            ax.set_title(f"{buf} replay: {'final' if metric == 'final' else 'AUC'}")
            ax.set_xlabel("normalized score tau (0 = random policy, 1 = best)")
            ax.set_ylabel("fraction of runs with score > tau")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize="small", loc="best")
    fig.suptitle(
        "performance profiles over "
        + ", ".join(env_label(e) for e in envs)
        + " (n = runs; band: 95% stratified bootstrap CI)"
    )
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
