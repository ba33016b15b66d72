"""``summary.md`` and ``aggregate.md`` from the report's tables."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from .runs import (
    CELL_KEYS,
    _fmt_value,
    algo_label,
    env_label,
    incomplete_runs,
    run_table,
)
from .tables import (
    _paper_buffer_table,
    _versus_table,
    cell_statistics,
    improvement,
    with_holm,
)


def _fmt(x: Any, nd: int = 1) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def _fmt_ci(lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "-"
    return f"[{lo:.1f}, {hi:.1f}]"


def _md_escape(s: Any) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def summary_markdown(
    summary: pd.DataFrame,
    df: pd.DataFrame,
    dirs: Sequence[str],
    vs: pd.DataFrame | None = None,
    cell_table: pd.DataFrame | None = None,
    poi_table: pd.DataFrame | None = None,
    paper: pd.DataFrame | None = None,
) -> str:
    """``summary.md``; ``vs`` and ``paper`` are the DQBS and paper-buffer tables with their
    Holm columns (:func:`with_holm`), ``cell_table`` and ``poi_table`` :func:`cell_statistics`'s
    and :func:`improvement`'s (each computed here when not given)."""
    extra = summary.attrs.get("group_by", [])
    runs = run_table(df)
    n_complete = int((runs["status"] == "complete").sum())
    lines = [
        "# DQBS report",
        "",
        (
            f"Sources: {', '.join(f'`{d}`' for d in dirs)}. "
            f"{len(runs)} run(s) found, {n_complete} complete, {len(runs) - n_complete} not."
        ),
        "Grouped by env x buffer x algo"
        + (f" x {' x '.join(f'`{k}`' for k in extra)}" if extra else "")
        + "; seeds are the replicates.",
        "",
        (
            "Final = `return_smoothed` at the last evaluation (episode = configured `episodes`); "
            "AUC = mean of `return_smoothed` over the evaluations (normalized area under the "
            "smoothed curve). Mean over complete seeds; CI = 95% percentile bootstrap of the mean "
            "(scipy, fixed seed; `-` with one seed, and crude with few). "
            "Paper = its Figure 2 at the last episode, read by eye off its plots at its own "
            "settings (approximate: +-5 CartPole, +-15 elsewhere; `-` unless the runs trained "
            "the paper's 200 episodes, 400 on MountainCar, and `-` in a cell that an ablation "
            "splits: Figure 2 is not the paper's ablation figures)."
        ),
        "",
    ]
    head = [
        "env",
        "buffer",
        "algo",
        *extra,
        "n seeds",
        "final mean",
        "final 95% CI",
        "AUC mean",
        "AUC 95% CI",
        "paper final (approx.)",
    ]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for _, r in summary.iterrows():
        n = f"{r['n_seeds']}" + (
            f" (+{r['n_not_complete']} not complete)" if r["n_not_complete"] else ""
        )
        paper_final = "-" if not np.isfinite(r["paper_final"]) else f"~{r['paper_final']:.0f}"
        cells = [
            env_label(r["env"]),
            r["buffer"],
            algo_label(r["algo"]),
            *(_fmt_value(r[k]) for k in extra),
            n,
            _fmt(r["final_mean"]),
            _fmt_ci(r["final_ci_low"], r["final_ci_high"]),
            _fmt(r["auc_mean"]),
            _fmt_ci(r["auc_ci_low"], r["auc_ci_high"]),
            paper_final,
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    if vs is None or paper is None:
        vs, paper = with_holm(_versus_table(df), _paper_buffer_table(df))
    n_tests = int(np.isfinite(np.r_[vs.get("p_value", []), paper.get("p_value", [])]).sum())
    holm_note = (
        " p = the two-sided p-value of the difference from the same bootstrap resamples "
        "(twice the share of resamples on the far side of 0: below 0.05 only where the CI "
        "excludes 0). After Holm = the verdict after Holm-Bonferroni correction over the "
        f"{n_tests} comparisons of this report (this table and the paper-buffer table, if "
        "any): better / worse only where the Holm-adjusted p is below 0.05."
    )
    if not vs.empty:
        lines += [
            "",
            "## DQBS against DQN and the ablations",
            "",
            (
                "Difference of the means (DQBS - baseline) with its 95% percentile-bootstrap CI "
                "(each algorithm's seeds resampled independently; crude with 4 seeds), the "
                "probability of improvement P(DQBS seed > baseline seed) over all seed pairs "
                "(Mann-Whitney U / (n x m); 1 = every DQBS seed above every baseline seed, "
                "0.5 = no difference) and the verdict: better / worse where the CI of the "
                "difference excludes 0, else not separated." + holm_note
            ),
            "",
            "| env | buffer | metric | baseline | DQBS | baseline's | DQBS - baseline | 95% CI "
            "| P(improvement) | verdict | p | after Holm |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for _, r in vs.iterrows():
            cells = [
                env_label(r["env"]),
                r["buffer"],
                r["metric"].replace("auc", "AUC"),
                algo_label(r["baseline"]),
                *_difference_cells(r),
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    if not paper.empty:
        lines += [
            "",
            "## The paper code's prioritized replay against standard PER",
            "",
            (
                "Each algorithm with `buffer=paper_prioritized` (a reproduction of the paper "
                "code's prioritized replay) against itself with `buffer=prioritized` (standard "
                "PER): difference of the means (paper's - standard) with its 95% CI, P(a seed "
                "with the paper's buffer > a seed with standard PER) and the verdict, as above."
                + holm_note
            ),
            "",
            "| env | algo | metric | paper's buffer | standard PER | paper's - standard | "
            "95% CI | P(improvement) | verdict | p | after Holm |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for _, r in paper.iterrows():
            cells = [
                env_label(r["env"]),
                algo_label(r["buffer"]),  # the column holds the algorithm (between="buffer")
                r["metric"].replace("auc", "AUC"),
                *_difference_cells(r),
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    if cell_table is None:
        cell_table = cell_statistics(df, extra)
    if poi_table is None:
        poi_table = improvement(df, extra)
    lines += _cells_markdown(cell_table, extra) + _improvement_markdown(poi_table, extra)
    lines += ["", "## Incomplete / failed runs (excluded from the statistics and figures)", ""]
    bad = incomplete_runs(df)
    if bad.empty:
        lines.append("None.")
    else:
        lines.append("| run dir | status | env | buffer | algo | seed | reason |")
        lines.append("|---|---|---|---|---|---|---|")
        for _, r in bad.iterrows():
            cells = [
                f"`{r['run_dir']}`",
                r["status"],
                _fmt_value(r["env"]),
                _fmt_value(r["buffer"]),
                _fmt_value(r["algo"]),
                _fmt_value(r["seed"]),
                r["reason"],
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    warn = runs[(runs["status"] == "complete") & (runs["reason"] != "")]
    if not warn.empty:
        lines += ["", "## Notes on complete runs", ""]
        lines += [f"- `{r['run_dir']}`: {_md_escape(r['reason'])}" for _, r in warn.iterrows()]
    return "\n".join(lines) + "\n"


def _difference_cells(r: Any) -> list[str]:
    """A :func:`versus` row's cells from the two means on: means (n), difference, CI, P,
    verdict, p-value and the verdict after Holm."""
    return [
        f"{_fmt(r['algo_mean'])} (n={r['n_algo']})",
        f"{_fmt(r['baseline_mean'])} (n={r['n_baseline']})",
        f"{r['difference']:+.1f}",
        _fmt_ci(r["ci_low"], r["ci_high"]),
        f"{r['p_improvement']:.2f}",
        r["verdict"],
        fmt_p(r["p_value"]),
        r["verdict_holm"],
    ]


def fmt_p(p: float) -> str:
    """A p-value for the tables: 3 decimals, ``<0.001`` below that, ``-`` for none."""
    if not np.isfinite(p):
        return "-"
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def _ci(r: Any, name: str) -> str:
    return _fmt_ci(r[f"{name}_ci_low"], r[f"{name}_ci_high"])


def _cells_markdown(cells: pd.DataFrame, extra: Sequence[str]) -> list[str]:
    if cells.empty:
        return []
    lines = [
        "",
        "## Mean and IQM per cell",
        "",
        (
            "Over the complete seeds of each cell, with 95% percentile bootstrap CIs over seeds "
            "(rliable's stratified bootstrap with one task, i.e. the plain bootstrap; "
            f"{_reps_note(cells)}; `-` with one seed). IQM = interquartile mean, "
            "`scipy.stats.trim_mean(x, 0.25)`: with 4 seeds the mean of the middle 2. "
            "The mean's CI here is rliable's (other resamples than the first table's scipy "
            "CI, so its ends can differ slightly)."
        ),
        "",
    ]
    head = [
        "env",
        "buffer",
        "algo",
        *extra,
        "n seeds",
        "final mean",
        "95% CI",
        "final IQM",
        "95% CI",
        "AUC mean",
        "95% CI",
        "AUC IQM",
        "95% CI",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    keys = [*CELL_KEYS, *extra]
    for _, part in cells.groupby(keys, sort=False, dropna=False):
        f = part[part["metric"] == "final"].iloc[0]
        a = part[part["metric"] == "auc"].iloc[0]
        row = [
            env_label(f["env"]),
            f["buffer"],
            algo_label(f["algo"]),
            *(_fmt_value(f[k]) for k in extra),
            str(f["n_seeds"]),
            _fmt(f["mean"]),
            _ci(f, "mean"),
            _fmt(f["iqm"]),
            _ci(f, "iqm"),
            _fmt(a["mean"]),
            _ci(a, "mean"),
            _fmt(a["iqm"]),
            _ci(a, "iqm"),
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    return lines


def _reps_note(frame: pd.DataFrame) -> str:
    reps = frame.attrs.get("reps")
    return f"{reps} resamples, seeded" if reps else "seeded"


def _pair_label(algo: Any, setting: str) -> str:
    return algo_label(algo) + (f" {setting}" if setting else "")


def _fmt_p_ci(lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "-"
    return f"[{lo:.2f}, {hi:.2f}]"


def _improvement_markdown(poi: pd.DataFrame, extra: Sequence[str]) -> list[str]:
    if poi.empty:
        return []
    lines = [
        "",
        "## Probability of improvement",
        "",
        (
            "P(X > Y) = P(a seed of X ends above a seed of Y) + 0.5 P(tie), counted over all "
            "seed pairs of the cell (Agarwal et al. 2021; 1 = every X seed above every Y seed, "
            "0.5 = no difference), with its 95% percentile bootstrap CI (each side's seeds "
            f"resampled independently, rliable; {_reps_note(poi)}; `-` unless both have 2 seeds; "
            "with 4 seeds a side the CI is wide)."
        ),
        "",
        "| env | buffer | X | Y | P(X > Y) final | 95% CI | P(X > Y) AUC | 95% CI |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, part in poi.groupby(
        ["env", "buffer", "algo", "algo_setting", "baseline", "baseline_setting"],
        sort=False,
        dropna=False,
    ):
        f = part[part["metric"] == "final"].iloc[0]
        a = part[part["metric"] == "auc"].iloc[0]
        row = [
            env_label(f["env"]),
            f["buffer"],
            f"{_pair_label(f['algo'], f['algo_setting'])} (n={f['n_algo']})",
            f"{_pair_label(f['baseline'], f['baseline_setting'])} (n={f['n_baseline']})",
            f"{f['p_improvement']:.2f}",
            _fmt_p_ci(f["ci_low"], f["ci_high"]),
            f"{a['p_improvement']:.2f}",
            _fmt_p_ci(a["ci_low"], a["ci_high"]),
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    return lines


def aggregate_markdown(
    agg: pd.DataFrame, agg_poi: pd.DataFrame, norm: pd.DataFrame, dirs: Sequence[str]
) -> str:
    """``aggregate.md``: the normalization constants, the across-env aggregates
    (:func:`aggregate`) and the average probability of improvement
    (:func:`aggregate_improvement`)."""
    from torchrl_dqbs.train.report import catalog

    extra = agg.attrs.get("group_by", [])
    lines = [
        "# DQBS report: aggregates across envs",
        "",
        (
            f"Sources: {', '.join(f'`{d}`' for d in dirs)}. Statistics of Agarwal et al., "
            '"Deep Reinforcement Learning at the Edge of the Statistical Precipice" (NeurIPS '
            "2021), computed with rliable."
        ),
        "",
        "## Normalization",
        "",
        (
            "Each run's final and AUC return (as in `summary.md`) is scaled to "
            "(return - random) / (best - random): 0 = a uniformly random policy, 1 = the best "
            "reachable return. The random policy's return is MEASURED with the trainer's "
            "evaluation protocol (`python scripts/random_policy_returns.py --episodes 25`: "
            "25 episodes x the seeds 227, 222, 1003, 1123, seeded as the trainer's evaluation "
            "episodes, returns discounted by 0.999; `random_return` in `conf/env/<env>.yaml`, "
            "mean and its 95% bootstrap CI). The best return is exact for CartPole-v0 "
            "((1 - 0.999^200) / (1 - 0.999) = "
            f"{catalog.envs()['cartpole'].best_return:.2f}); for Acrobot-v1 and "
            "MountainCar-v0 it is not known exactly, and is the best final return observed over "
            "all complete runs of that env in these data (unless given with `--best ENV=VALUE`): "
            "the normalized scores there are relative to the best run in this report, so they "
            "change with the data it reads, and that run scores exactly 1."
        ),
        "",
        "| env | random policy return (95% CI, episodes) | best return | source of the best |",
        "|---|---|---|---|",
    ]
    for _, r in norm.iterrows():
        rnd = (
            "not measured"
            if not np.isfinite(r["random"])
            else f"{r['random']:.2f} [{r['random_ci_low']:.2f}, {r['random_ci_high']:.2f}], "
            f"n={r['random_episodes']}"
        )
        src = r["best_source"] + ("" if r["usable"] else "; NOT USABLE, env left out")
        lines.append(
            "| "
            + " | ".join(_md_escape(c) for c in [env_label(r["env"]), rnd, f"{r['best']:.2f}", src])
            + " |"
        )
    lines += [
        "",
        "## Aggregate normalized scores",
        "",
        (
            "Over all runs of all envs a group ran: mean, IQM (25% trimmed mean over runs x envs) "
            "and optimality gap (mean of max(0, 1 - score)), each with its 95% percentile "
            "stratified bootstrap CI (seeds resampled within each env; "
            f"{_reps_note(agg)}). Runs per env: where envs have different seed counts, each "
            "keeps its first n seeds (sorted). Groups that ran different envs are not "
            "comparable."
        ),
        "",
    ]
    head = [
        "buffer",
        "algo",
        *extra,
        "metric",
        "envs",
        "runs per env",
        "mean",
        "95% CI",
        "IQM",
        "95% CI",
        "optimality gap",
        "95% CI",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for _, r in agg.iterrows():
        nr = (
            str(r["n_runs"])
            if len(set(str(r["n_runs_available"]).split())) == 1
            else (f"{r['n_runs']} (of {r['n_runs_available']})")
        )
        row = [
            r["buffer"],
            algo_label(r["algo"]),
            *(_fmt_value(r[k]) for k in extra),
            "final" if r["metric"] == "final" else "AUC",
            ", ".join(env_label(e) for e in str(r["envs"]).split()),
            nr,
            _fmt(r["mean"], 3),
            _fmt_p_ci3(r, "mean"),
            _fmt(r["iqm"], 3),
            _fmt_p_ci3(r, "iqm"),
            _fmt(r["optimality_gap"], 3),
            _fmt_p_ci3(r, "optimality_gap"),
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    if not agg_poi.empty:
        lines += [
            "",
            "## Average probability of improvement across envs",
            "",
            (
                "P(X > Y) per env (seed pairs, ties half), averaged over the envs both ran, "
                "with its 95% stratified independent bootstrap CI (rliable; "
                f"{_reps_note(agg_poi)})."
            ),
            "",
            "| buffer | X | Y | envs | P(X > Y) final | 95% CI | P(X > Y) AUC | 95% CI |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for _, part in agg_poi.groupby(
            ["buffer", "algo", "algo_setting", "baseline", "baseline_setting"],
            sort=False,
            dropna=False,
        ):
            f = part[part["metric"] == "final"].iloc[0]
            a = part[part["metric"] == "auc"].iloc[0]
            row = [
                f["buffer"],
                f"{_pair_label(f['algo'], f['algo_setting'])} (n={f['n_algo']})",
                f"{_pair_label(f['baseline'], f['baseline_setting'])} (n={f['n_baseline']})",
                ", ".join(env_label(e) for e in str(f["envs"]).split()),
                f"{f['p_improvement']:.2f}",
                _fmt_p_ci(f["ci_low"], f["ci_high"]),
                f"{a['p_improvement']:.2f}",
                _fmt_p_ci(a["ci_low"], a["ci_high"]),
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    lines += [
        "",
        (
            "Figure: `performance_profile.png`, the fraction of runs whose normalized "
            "score exceeds tau, per buffer and metric, with 95% stratified bootstrap bands."
        ),
    ]
    return "\n".join(lines) + "\n"


def _fmt_p_ci3(r: Any, name: str) -> str:
    lo, hi = r[f"{name}_ci_low"], r[f"{name}_ci_high"]
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "-"
    return f"[{lo:.3f}, {hi:.3f}]"
