"""``python -m torchrl_dqbs.train.report``: write every table and figure of a set of sweeps."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from torchrl_dqbs.train.report.catalog import CatalogError

from .figures import (
    _cells,
    plot_ablation,
    plot_comparison,
    plot_performance_profile,
)
from .markdown import (
    aggregate_markdown,
    summary_markdown,
)
from .runs import (
    CELL_KEYS,
    ReportError,
    load_runs,
    run_table,
)
from .tables import (
    DEFAULT_REPS,
    _paper_buffer_table,
    _require_rliable,
    _versus_table,
    aggregate,
    aggregate_improvement,
    cell_statistics,
    improvement,
    normalization,
    summarize,
    with_holm,
)


def _versus_csv(frame: pd.DataFrame) -> pd.DataFrame:
    columns = ("algo_mean", "baseline_mean", "difference", "ci_low", "ci_high", "p_improvement")
    return frame.round({c: 2 for c in columns} | {"p_value": 4, "p_holm": 4})


def _csv_ready(frame: pd.DataFrame) -> pd.DataFrame:
    out = frame.copy()
    stat = [
        c
        for c in out.columns
        if c in ("final", "auc", "paper_final") or c.startswith(("final_", "auc_"))
    ]
    out[stat] = out[stat].astype(float).round(2)
    return out


def write_report(
    dirs: Sequence[str | os.PathLike],
    out: str | os.PathLike | None = None,
    group_by: Sequence[str] | None = None,
    reps: int = DEFAULT_REPS,
    best: Mapping[str, float] | None = None,
) -> dict[str, Path]:
    """Load, summarize, plot and write everything; returns the written paths by name.
    ``reps``: bootstrap resamples of the rliable statistics; ``best``: env -> best reachable
    return, replacing the default (:func:`normalization`)."""
    dirs = [str(d) for d in dirs]
    _require_rliable()
    df = load_runs(dirs, keys=[k for k in (group_by or []) if k not in CELL_KEYS])
    summary = summarize(df, group_by)
    extra = summary.attrs["group_by"]
    out = Path(out) if out is not None else Path(dirs[0]) / "report"
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}

    written["summary.csv"] = out / "summary.csv"
    _csv_ready(summary).to_csv(written["summary.csv"], index=False)
    written["runs.csv"] = out / "runs.csv"
    _csv_ready(run_table(df)).to_csv(written["runs.csv"], index=False)
    # every verdict this report gives is one family for the correction
    vs, paper = with_holm(_versus_table(df), _paper_buffer_table(df))
    for name, frame in (("versus.csv", vs), ("paper_buffer.csv", paper)):
        if not frame.empty:
            written[name] = out / name
            _versus_csv(frame).to_csv(written[name], index=False)
    cells = cell_statistics(df, extra, reps=reps)
    poi = improvement(df, extra, reps=reps)
    for frame in (cells, poi):
        frame.attrs["reps"] = reps
    written["cell_stats.csv"] = out / "cell_stats.csv"
    _round(cells).to_csv(written["cell_stats.csv"], index=False)
    if not poi.empty:
        written["improvement.csv"] = out / "improvement.csv"
        _round(poi).to_csv(written["improvement.csv"], index=False)
    written["summary.md"] = out / "summary.md"
    written["summary.md"].write_text(summary_markdown(summary, df, dirs, vs, cells, poi, paper))

    norm = normalization(df, best)
    if norm["usable"].any():
        agg = aggregate(df, extra, best, reps=reps)
        agg_poi = aggregate_improvement(df, extra, reps=reps, best=best)
        for frame in (agg, agg_poi):
            frame.attrs["reps"] = reps
        written["normalization.csv"] = out / "normalization.csv"
        _round(norm, 3).to_csv(written["normalization.csv"], index=False)
        written["aggregate.csv"] = out / "aggregate.csv"
        _round(agg, 4).to_csv(written["aggregate.csv"], index=False)
        if not agg_poi.empty:
            written["aggregate_improvement.csv"] = out / "aggregate_improvement.csv"
            _round(agg_poi).to_csv(written["aggregate_improvement.csv"], index=False)
        written["aggregate.md"] = out / "aggregate.md"
        written["aggregate.md"].write_text(aggregate_markdown(agg, agg_poi, norm, dirs))
        written["performance_profile.png"] = out / "performance_profile.png"
        plot_performance_profile(df, written["performance_profile.png"], extra, best, reps)

    envs, bufs = _cells(df)
    if envs:
        written["comparison.png"] = out / "comparison.png"
        plot_comparison(df, written["comparison.png"], group_by=extra)
        if extra:
            complete = df[df["status"] == "complete"]
            for env in envs:
                for buf in bufs:
                    if not ((complete["env"] == env) & (complete["buffer"] == buf)).any():
                        continue
                    name = f"ablation_{_slug(env)}_{_slug(buf)}.png"
                    written[name] = out / name
                    plot_ablation(df, env, buf, extra, written[name])
    return written


def _round(frame: pd.DataFrame, nd: int = 4) -> pd.DataFrame:
    out = frame.copy()
    floats = [
        c
        for c in out.columns
        if pd.api.types.is_float_dtype(out[c]) and c not in ("buffer.alpha", "buffer.beta", "lr")
    ]
    out[floats] = out[floats].round(nd)
    return out


def _parse_best(items: Sequence[str] | None) -> dict[str, float]:
    out = {}
    for item in items or []:
        env, sep, value = item.partition("=")
        try:
            out[env.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not env.strip():
            raise ReportError(f"--best takes ENV=VALUE (e.g. acrobot=-60), not {item!r}")
    return out


def _slug(v: Any) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(v))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchrl_dqbs.train.report",
        description="Figures (paper's Figure 2 form, ablations) and a summary table "
        "(final and AUC returns with 95%% bootstrap CIs) from trainer run "
        "directories / Hydra multirun sweeps.",
    )
    p.add_argument(
        "dirs",
        nargs="+",
        metavar="sweep_dir",
        help="run or sweep directories, searched recursively for .hydra/config.yaml",
    )
    p.add_argument(
        "--out", default=None, help="output directory (default: <first sweep_dir>/report)"
    )
    p.add_argument(
        "--group-by",
        nargs="*",
        default=None,
        metavar="KEY",
        help="dotted config keys to group by besides env, buffer, algo, "
        "replacing the detected swept keys (none given: those three only)",
    )
    p.add_argument(
        "--reps",
        type=int,
        default=DEFAULT_REPS,
        help="bootstrap resamples of the rliable statistics (mean / IQM CIs, "
        f"probability of improvement, aggregates, profiles; default {DEFAULT_REPS})",
    )
    p.add_argument(
        "--best",
        nargs="*",
        default=None,
        metavar="ENV=VALUE",
        help="best reachable return of an env for the normalized scores (e.g. a "
        "literature value), replacing the default: exact for cartpole, the "
        "best final return in the data for acrobot and mountaincar",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code (0 ok, 2 bad input)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed its message already
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        if args.reps < 1:
            raise ReportError(f"--reps must be >= 1, not {args.reps}")
        written = write_report(
            args.dirs, args.out, args.group_by, reps=args.reps, best=_parse_best(args.best)
        )
    except (ReportError, CatalogError) as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    out_dir = written["summary.md"].parent
    print(f"report: wrote {', '.join(written)} to {out_dir}")
    return 0
