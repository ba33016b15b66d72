"""Lanes against single runs of the same seeds, cell by cell: are they one distribution?

For each env x buffer x algo cell that both sets of runs hold, and for the final smoothed return
and the area under the curve (the mean smoothed return over the evaluations, the report's
``auc``): each side's mean, the difference lanes - single with its 95% percentile-bootstrap CI
(the report's ``stats.difference_test``: each side's seeds resampled independently), and the two-sample
Kolmogorov-Smirnov test (``scipy.stats.ks_2samp``). A cell is "separated" where the CI excludes 0
or the KS test rejects at 5%; ``ks_p_holm`` is the KS p-value Holm-corrected over every
comparison of the table (the report's ``stats.holm``), and "separated after Holm" reads it.

    python scripts/lanes_distribution.py --lanes LANES_SWEEP --single SINGLE_RUNS_SWEEP \\
        [--out results/lanes_distribution/cartpole]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
from scipy import stats

from torchrl_dqbs.train import report
from torchrl_dqbs.train.report.runs import run_table
from torchrl_dqbs.train.report.stats import difference_test
from torchrl_dqbs.train.report.stats import holm as stats_holm

CELL = ["env", "buffer", "algo"]


def compare(lanes: pd.DataFrame, single: pd.DataFrame) -> pd.DataFrame:
    """One row per cell and metric (see the module's docstring)."""
    rows = []
    sides = {
        name: run_table(df).query("status == 'complete'")
        for name, df in (("b", lanes), ("e", single))
    }
    cells = sorted(
        set(map(tuple, sides["b"][CELL].values)) & set(map(tuple, sides["e"][CELL].values))
    )
    for cell in cells:
        b, e = (s[(s[CELL] == cell).all(axis=1)] for s in (sides["b"], sides["e"]))
        for metric in ("final", "auc"):
            x, y = b[metric].to_numpy(float), e[metric].to_numpy(float)
            lo, hi, _ = difference_test(x, y)
            ks = stats.ks_2samp(x, y)
            rows.append(
                {
                    **dict(zip(CELL, cell)),
                    "metric": metric,
                    "n_lanes": x.size,
                    "n_single": y.size,
                    "lanes_mean": x.mean(),
                    "single_mean": y.mean(),
                    "difference": x.mean() - y.mean(),
                    "ci_low": lo,
                    "ci_high": hi,
                    "ks_statistic": ks.statistic,
                    "ks_p": ks.pvalue,
                    "separated": bool(lo > 0 or hi < 0 or ks.pvalue < 0.05),
                }
            )
    table = pd.DataFrame(rows)
    if len(table):
        table["ks_p_holm"] = stats_holm(table["ks_p"].to_numpy())
    return table


def markdown(table: pd.DataFrame) -> str:
    lines = [
        "| env | buffer | algo | metric | n | lanes | single | lanes - single [95% CI] | KS p | separated | KS p, Holm | separated after Holm |",
        "|---|---|---|---|---|---:|---:|---|---:|---|---:|---|",
    ]
    for r in table.itertuples():
        lines.append(
            f"| {r.env} | {r.buffer} | {r.algo} | {r.metric} | {r.n_lanes} / {r.n_single} | "
            f"{r.lanes_mean:.1f} | {r.single_mean:.1f} | {r.difference:+.1f} "
            f"[{r.ci_low:.1f}, {r.ci_high:.1f}] | {r.ks_p:.2f} | {'yes' if r.separated else 'no'} | "
            f"{r.ks_p_holm:.2f} | {'yes' if r.ks_p_holm < 0.05 else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lanes", nargs="+", required=True, help="run directories or sweeps")
    parser.add_argument("--single", nargs="+", required=True, help="run directories or sweeps")
    parser.add_argument("--out", type=Path, help="writes lanes_distribution.csv and .md there")
    args = parser.parse_args()
    table = compare(report.load_runs(args.lanes), report.load_runs(args.single))
    text = markdown(table)
    print(text, end="")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out / "lanes_distribution.csv", index=False)
        (args.out / "lanes_distribution.md").write_text(text)


if __name__ == "__main__":
    main()
