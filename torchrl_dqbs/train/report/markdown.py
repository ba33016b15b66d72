"""``summary.md`` and ``aggregate.md``: the report's tables as display strings, written with
``DataFrame.to_markdown`` (tabulate)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from tabulate import DataRow, TableFormat

from torchrl_dqbs.train.report import catalog

from .runs import CELL_KEYS, algo_label, env_label, fmt_value, run_table

#: GitHub's pipe table, its cells unpadded and its rule ``|---|`` whatever a column's width.
_PIPE = TableFormat(
    lineabove=None, linebelowheader=lambda widths, _: "|" + "---|" * len(widths),
    linebetweenrows=None, linebelow=None, headerrow=DataRow("|", "|", "|"),
    datarow=DataRow("|", "|", "|"), padding=1, with_header_hide=None,
)  # fmt: skip


def _escape(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def md_table(frame: pd.DataFrame) -> list[str]:
    """A frame of display strings as the lines of a markdown table (``|`` escaped)."""
    kw = {"tablefmt": _PIPE, "stralign": None, "numalign": None, "disable_numparse": True}
    return frame.map(_escape).to_markdown(index=False, **kw).splitlines()


def fmt(x, nd: int = 1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def fmt_ci(lo: float, hi: float, nd: int = 1) -> str:
    return "-" if not (np.isfinite(lo) and np.isfinite(hi)) else f"[{lo:.{nd}f}, {hi:.{nd}f}]"


def fmt_p(p: float) -> str:
    """A p-value: 3 decimals, ``<0.001`` below that, ``-`` for none."""
    return "-" if not np.isfinite(p) else "<0.001" if p < 0.001 else f"{p:.3f}"


def _cis(t: pd.DataFrame, prefix: str = "", nd: int = 1) -> list[str]:
    """The CIs of columns ``<prefix>ci_low`` and ``<prefix>ci_high``, as shown."""
    return [fmt_ci(lo, hi, nd) for lo, hi in zip(t[f"{prefix}ci_low"], t[f"{prefix}ci_high"])]


def _estimates(shown: pd.DataFrame, t: pd.DataFrame, names: dict, nd: int = 1, prefix=None):
    """``shown`` with, per column -> header of ``names``, its value (``nd`` decimals) and its
    ``95% CI`` (of ``<prefix or column_>ci_low/high``)."""
    for name, head in names.items():
        shown[head] = t[name].map(lambda x: fmt(x, nd))
        shown[f"{head} CI"] = _cis(t, f"{name}_" if prefix is None else prefix, nd)
    return shown


def _reps(frame: pd.DataFrame) -> str:
    return f"{frame.attrs['reps']} resamples, seeded" if frame.attrs.get("reps") else "seeded"


def _groups(t: pd.DataFrame, extra: Sequence[str], env: bool = True) -> pd.DataFrame:
    """A table's env (``env``), buffer, algo and swept keys, as shown."""
    shown = pd.DataFrame({"env": t["env"].map(env_label)} if env else {}, index=t.index)
    shown["buffer"], shown["algo"] = t["buffer"].astype(str), t["algo"].map(algo_label)
    for k in extra:
        shown[k] = t[k].map(fmt_value)
    return shown


def holm_note(n_tests: int, family: str) -> str:
    """The sentence on p and the Holm verdict of a comparison section."""
    return f" p = the two-sided p-value of the difference from the same bootstrap resamples (twice the share of resamples on the far side of 0: below 0.05 only where the CI excludes 0). After Holm = the verdict after Holm-Bonferroni correction over the {n_tests} comparisons of this report ({family}): better / worse only where the Holm-adjusted p is below 0.05."


@dataclass
class Comparison:
    """A section of ``summary.md`` and the CSV ``name``: a :func:`~.tables.versus` table
    (``between`` as there), its heading, ``about(n_tests)`` (its prose, given how many
    comparisons the report's one Holm family holds) and its column names."""

    name: str
    table: pd.DataFrame
    heading: str
    about: Callable[[int], str]
    header: Sequence[str]
    between: str = "algo"

    def lines(self, n_tests: int) -> list[str]:
        t = self.table
        shown = pd.DataFrame(
            {"env": t["env"].map(env_label), "within": t["buffer"].map(algo_label)}
        )
        shown["metric"] = t["metric"].replace("auc", "AUC")
        if self.between == "algo":  # comparing buffers, the buffer column holds the algorithm
            shown["baseline"] = t["baseline"].map(algo_label)
        shown["a"] = [f"{fmt(m)} (n={n})" for m, n in zip(t["algo_mean"], t["n_algo"])]
        shown["b"] = [f"{fmt(m)} (n={n})" for m, n in zip(t["baseline_mean"], t["n_baseline"])]
        shown["d"], shown["ci"] = t["difference"].map("{:+.1f}".format), _cis(t)
        shown["poi"], shown["verdict"] = t["p_improvement"].map("{:.2f}".format), t["verdict"]
        shown["p"], shown["holm"] = t["p_value"].map(fmt_p), t["verdict_holm"]
        shown.columns = list(self.header)
        return ["", f"## {self.heading}", "", self.about(n_tests), "", *md_table(shown)]


def versus_comparison(table, algo: str, heading: str | None = None, family: str = "this table"):
    """``versus.csv`` and its section: ``algo`` against each other algorithm
    (:func:`~.tables.versus_all`)."""
    a = algo_label(algo)
    about = lambda n: (  # noqa: E731
        f"Difference of the means ({a} - baseline) with its 95% percentile-bootstrap CI (each algorithm's seeds resampled independently; crude with 4 seeds), the probability of improvement P({a} seed > baseline seed) over all seed pairs (Mann-Whitney U / (n x m); 1 = every {a} seed above every baseline seed, 0.5 = no difference) and the verdict: better / worse where the CI of the difference excludes 0, else not separated."
        + holm_note(n, family)
    )
    header = ["env", "buffer", "metric", "baseline", a, "baseline's", f"{a} - baseline", "95% CI"]
    header += ["P(improvement)", "verdict", "p", "after Holm"]
    heading = heading or f"{a} against each other algorithm"
    return Comparison("versus.csv", table, heading, about, header)


@dataclass
class Reference:
    """A column of reference values (e.g. a published figure's) in the summary:
    ``values(summary, runs)`` gives one float per summary row (NaN: none), shown as
    ``shown.format(value)`` under ``header``; ``note`` ends the summary's prose."""

    column: str
    header: str
    note: str
    values: Callable[[pd.DataFrame, pd.DataFrame], Sequence[float]]
    shown: str = "{:g}"


def summary_markdown(df, dirs, t, comparisons, cells, poi, ref: Reference | None = None) -> str:
    """``summary.md`` of the runs ``df`` loaded from ``dirs``: :func:`~.tables.summarize`'s
    table ``t``, the comparisons (one Holm family), :func:`~.tables.cell_statistics`' and
    :func:`~.tables.improvement`'s."""
    extra = t.attrs.get("group_by", [])
    runs = run_table(df)
    done = int((runs["status"] == "complete").sum())
    shown = _groups(t, extra)
    shown["n seeds"] = [
        f"{a}" + (f" (+{b} not complete)" if b else "")
        for a, b in zip(t["n_seeds"], t["n_not_complete"])
    ]
    for m, label in (("final", "final"), ("auc", "AUC")):
        shown[f"{label} mean"], shown[f"{label} 95% CI"] = t[f"{m}_mean"].map(fmt), _cis(t, f"{m}_")
    if ref:
        shown[ref.header] = [
            "-" if not np.isfinite(v) else ref.shown.format(v) for v in t[ref.column]
        ]
    lines = [
        "# DQBS report", "",
        f"Sources: {', '.join(f'`{d}`' for d in dirs)}. {len(runs)} run(s) found, {done} complete, {len(runs) - done} not.",
        f"Grouped by env x buffer x algo{''.join(f' x `{k}`' for k in extra)}; seeds are the replicates.", "",
        "Final = `return_smoothed` at the last evaluation (episode = configured `episodes`); AUC = mean of `return_smoothed` over the evaluations (normalized area under the smoothed curve). Mean over complete seeds; CI = 95% percentile bootstrap of the mean (scipy, fixed seed; `-` with one seed, and crude with few)."
        + (f" {ref.note}" if ref else ""), "", *md_table(shown),
    ]  # fmt: skip
    n_tests = sum(
        int(np.isfinite(c.table.get("p_value", pd.Series()).astype(float)).sum())
        for c in comparisons
    )
    for c in comparisons:
        lines += c.lines(n_tests) if not c.table.empty else []
    if not cells.empty:
        lines += ["", "## Mean and IQM per cell", "", f"Over the complete seeds of each cell, with 95% percentile bootstrap CIs over seeds (rliable's stratified bootstrap with one task, i.e. the plain bootstrap; {_reps(cells)}; `-` with one seed). IQM = interquartile mean, `scipy.stats.trim_mean(x, 0.25)`: with 4 seeds the mean of the middle 2. The mean's CI here is rliable's (other resamples than the first table's scipy CI, so its ends can differ slightly).", ""]  # fmt: skip
        lines += md_table(_cells(cells, extra))
    if not poi.empty:
        lines += ["", "## Probability of improvement", "", f"P(X > Y) = P(a seed of X ends above a seed of Y) + 0.5 P(tie), counted over all seed pairs of the cell (Agarwal et al. 2021; 1 = every X seed above every Y seed, 0.5 = no difference), with its 95% percentile bootstrap CI (each side's seeds resampled independently, rliable; {_reps(poi)}; `-` unless both have 2 seeds; with 4 seeds a side the CI is wide).", ""]  # fmt: skip
        shown = _pairs(poi, ["env", "buffer"])
        lines += md_table(shown.assign(env=shown["env"].map(env_label)))
    lines += ["", "## Incomplete / failed runs (excluded from the statistics and figures)", ""]
    bad = runs[runs["status"] != "complete"]
    if bad.empty:
        lines.append("None.")
    else:
        shown = bad[["run_dir", "status", *CELL_KEYS, "seed", "reason"]].copy()
        shown["run_dir"] = shown["run_dir"].map("`{}`".format)
        shown[[*CELL_KEYS, "seed"]] = shown[[*CELL_KEYS, "seed"]].map(fmt_value)
        lines += md_table(shown.rename(columns={"run_dir": "run dir"}))
    warn = runs[(runs["status"] == "complete") & (runs["reason"] != "")]
    if not warn.empty:
        lines += ["", "## Notes on complete runs", ""]
        lines += [f"- `{d}`: {_escape(r)}" for d, r in zip(warn["run_dir"], warn["reason"])]
    return "\n".join(lines) + "\n"


def _by_metric(t: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A per-metric table's final rows and auc rows, aligned (each group has both, in order)."""
    return tuple(t[t["metric"] == m].reset_index(drop=True) for m in ("final", "auc"))


def _cells(cells: pd.DataFrame, extra) -> pd.DataFrame:
    final, auc = _by_metric(cells)
    shown = _groups(final, extra)
    shown["n seeds"] = final["n_seeds"].astype(str)
    for label, part in (("final", final), ("AUC", auc)):
        _estimates(shown, part, {"mean": f"{label} mean", "iqm": f"{label} IQM"})
    return shown.set_axis([c if not c.endswith(" CI") else "95% CI" for c in shown.columns], axis=1)


def _pairs(poi: pd.DataFrame, first: Sequence[str]) -> pd.DataFrame:
    """A probability-of-improvement table: ``first`` (as they are), X, Y, then P and its CI for
    the final return and the AUC."""
    final, auc = _by_metric(poi)
    label = lambda a, s, n: algo_label(a) + (f" {s}" if s else "") + f" (n={n})"  # noqa: E731
    shown = final[list(first)].astype(str)
    for col, who in (("X", "algo"), ("Y", "baseline")):
        shown[col] = [label(*r) for r in final[[who, f"{who}_setting", f"n_{who}"]].values]
    for name, part in (("final", final), ("AUC", auc)):
        _estimates(shown, part, {"p_improvement": f"P(X > Y) {name}"}, nd=2, prefix="")
    return shown.set_axis([c if not c.endswith(" CI") else "95% CI" for c in shown.columns], axis=1)


def aggregate_markdown(agg: pd.DataFrame, agg_poi: pd.DataFrame, norm: pd.DataFrame, dirs) -> str:
    """``aggregate.md``: the normalization constants, the across-env aggregates and the
    average probability of improvement."""
    rnd = zip(
        norm["random"], norm["random_ci_low"], norm["random_ci_high"], norm["random_episodes"]
    )
    shown_norm = pd.DataFrame({
        "env": norm["env"].map(env_label),
        "random policy return (95% CI, episodes)": ["not measured" if not np.isfinite(r) else f"{r:.2f} [{lo:.2f}, {hi:.2f}], n={n}" for r, lo, hi, n in rnd],
        "best return": norm["best"].map("{:.2f}".format),
        "source of the best": [s + ("" if u else "; NOT USABLE, env left out") for s, u in zip(norm["best_source"], norm["usable"])],
    })  # fmt: skip
    extra = agg.attrs.get("group_by", [])
    shown = _groups(agg, extra, env=False)
    shown["metric"] = agg["metric"].replace("auc", "AUC")
    shown["envs"] = agg["envs"].map(lambda e: ", ".join(map(env_label, str(e).split())))
    shown["runs per env"] = [str(n) if len(set(str(a).split())) == 1 else f"{n} (of {a})" for n, a in zip(agg["n_runs"], agg["n_runs_available"])]  # fmt: skip
    _estimates(shown, agg, {"mean": "mean", "iqm": "IQM", "optimality_gap": "optimality gap"}, 3)
    shown.columns = [c if not c.endswith(" CI") else "95% CI" for c in shown.columns]
    best = catalog.envs()["cartpole"].best_return
    lines = [
        "# DQBS report: aggregates across envs", "",
        f"Sources: {', '.join(f'`{d}`' for d in dirs)}. Statistics of Agarwal et al., \"Deep Reinforcement Learning at the Edge of the Statistical Precipice\" (NeurIPS 2021), computed with rliable.", "",
        "## Normalization", "",
        f"Each run's final and AUC return (as in `summary.md`) is scaled to (return - random) / (best - random): 0 = a uniformly random policy, 1 = the best reachable return. The random policy's return is MEASURED with the trainer's evaluation protocol (`python scripts/random_policy_returns.py --episodes 25`: 25 episodes x the seeds 227, 222, 1003, 1123, seeded as the trainer's evaluation episodes, returns discounted by 0.999; `random_return` in `conf/env/<env>.yaml`, mean and its 95% bootstrap CI). The best return is exact for CartPole-v0 ((1 - 0.999^200) / (1 - 0.999) = {best:.2f}); for Acrobot-v1 and MountainCar-v0 it is not known exactly, and is the best final return observed over all complete runs of that env in these data (unless given with `--best ENV=VALUE`): the normalized scores there are relative to the best run in this report, so they change with the data it reads, and that run scores exactly 1.",
        "", *md_table(shown_norm), "",
        "## Aggregate normalized scores", "",
        f"Over all runs of all envs a group ran: mean, IQM (25% trimmed mean over runs x envs) and optimality gap (mean of max(0, 1 - score)), each with its 95% percentile stratified bootstrap CI (seeds resampled within each env; {_reps(agg)}). Runs per env: where envs have different seed counts, each keeps its first n seeds (sorted). Groups that ran different envs are not comparable.",
        "", *md_table(shown),
    ]  # fmt: skip
    if not agg_poi.empty:
        poi = _pairs(agg_poi, ["buffer", "envs"])
        poi["envs"] = poi["envs"].map(lambda e: ", ".join(map(env_label, e.split())))
        lines += ["", "## Average probability of improvement across envs", "", f"P(X > Y) per env (seed pairs, ties half), averaged over the envs both ran, with its 95% stratified independent bootstrap CI (rliable; {_reps(agg_poi)}).", ""]  # fmt: skip
        lines += md_table(poi.iloc[:, [0, 2, 3, 1, 4, 5, 6, 7]])
    lines += ["", "Figure: `performance_profile.png`, the fraction of runs whose normalized score exceeds tau, per buffer and metric, with 95% stratified bootstrap bands."]  # fmt: skip
    return "\n".join(lines) + "\n"
