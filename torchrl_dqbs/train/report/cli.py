"""``python -m torchrl_dqbs.train.report``: write every table and figure of a set of sweeps."""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import pandas as pd

from torchrl_dqbs.train.report.catalog import CatalogError

from . import figures, tables
from .markdown import (
    Comparison,
    Reference,
    aggregate_markdown,
    summary_markdown,
    versus_comparison,
)
from .runs import CELL_KEYS, ReportError, group_key, load_runs, run_table

_KEEP = ("buffer.alpha", "buffer.beta", "lr")  # config values, written as they are


#: The decimals of a comparison table's CSV columns.
VERSUS_DECIMALS = dict.fromkeys(
    ("algo_mean", "baseline_mean", "difference", "ci_low", "ci_high", "p_improvement"), 2
) | {"p_value": 4, "p_holm": 4}


def write_report(
    dirs: Sequence[str | os.PathLike],
    out: str | os.PathLike | None = None,
    group_by: Sequence[str] | None = None,
    reps: int = tables.DEFAULT_REPS,
    best: Mapping[str, float] | None = None,
    *,
    algo: str,
    reference: Reference | None = None,
    comparisons: Callable[[pd.DataFrame], list[Comparison]] | None = None,
) -> dict[str, Path]:
    """Load, summarize, plot and write everything; returns the written paths by name.

    ``algo``: the algorithm the comparisons and probabilities of improvement are about;
    ``reps``: bootstrap resamples of the rliable statistics; ``best``: env -> best reachable
    return (:func:`~.tables.normalization`); ``reference``: a column of reference values in
    the summary; ``comparisons(df)``: the comparison sections, one Holm family (default:
    ``algo`` against each other algorithm, ``versus.csv``)."""
    dirs = [str(d) for d in dirs]
    try:
        import rliable.library  # noqa: F401
    except ImportError as e:
        raise ReportError(
            f"the report's statistics need rliable ({e}): pip install -e '.[report]' -c constraints.txt"
        ) from None
    df = load_runs(dirs, keys=[k for k in (group_by or []) if k not in CELL_KEYS])
    summary = tables.summarize(df, group_by)
    extra = summary.attrs["group_by"]
    out = Path(out) if out is not None else Path(dirs[0]) / "report"
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}

    def path(name: str) -> Path:
        written[name] = out / name
        return written[name]

    def write(name: str, frame: pd.DataFrame, decimals: int | dict[str, int] = 4) -> None:
        """``frame`` as CSV, a dict's columns rounded, else every float but :data:`_KEEP`."""
        if isinstance(decimals, int):
            floats = [c for c in frame if pd.api.types.is_float_dtype(frame[c]) and c not in _KEEP]
            decimals = dict.fromkeys(floats, decimals)
        frame.round(decimals).to_csv(path(name), index=False)

    runs = run_table(df)
    by_two = {c: 2 for c in (*summary, *runs) if c.split("_")[0] in tables.METRICS}
    if reference is not None:
        summary[reference.column] = list(reference.values(summary, runs))
        by_two[reference.column] = 2
    write("summary.csv", summary, by_two)
    write("runs.csv", runs, by_two)
    if comparisons is None:
        comparisons = lambda d: [versus_comparison(tables.versus_all(d, algo), algo)]  # noqa: E731
    sections = comparisons(df)
    for c, table in zip(sections, tables.with_holm(*(c.table for c in sections))):
        c.table = table
        if not table.empty:
            write(c.name, table, VERSUS_DECIMALS)
    cells = tables.cell_statistics(df, extra, reps=reps)
    poi = tables.improvement(df, algo, extra, reps=reps)
    cells.attrs["reps"] = poi.attrs["reps"] = reps
    write("cell_stats.csv", cells)
    if not poi.empty:
        write("improvement.csv", poi)
    text = summary_markdown(df, dirs, summary, sections, cells, poi, reference)
    path("summary.md").write_text(text)

    norm = tables.normalization(df, best)
    if norm["usable"].any():
        agg = tables.aggregate(df, extra, best, reps=reps)
        agg_poi = tables.aggregate_improvement(df, algo, extra, reps=reps, best=best)
        agg.attrs["reps"] = agg_poi.attrs["reps"] = reps
        write("normalization.csv", norm, 3)
        write("aggregate.csv", agg)
        if not agg_poi.empty:
            write("aggregate_improvement.csv", agg_poi)
        path("aggregate.md").write_text(aggregate_markdown(agg, agg_poi, norm, dirs))
        figures.plot_performance_profile(df, path("performance_profile.png"), extra, best, reps)

    complete = runs[runs["status"] == "complete"]
    if not complete.empty:
        figures.plot_comparison(df, path("comparison.png"), group_by=extra)
        cells_run = complete[["env", "buffer"]].drop_duplicates().itertuples(index=False)
        for env, buf in sorted(cells_run, key=lambda c: group_key((*c, None))) if extra else ():
            here = df[(df["env"] == env) & (df["buffer"] == buf)]
            figures.plot_comparison(here, path(f"ablation_{_slug(env)}_{_slug(buf)}.png"), extra)
    return written


def _slug(v) -> str:
    return re.sub(r"[^\w\-.]", "_", str(v), flags=re.ASCII)


def _parse_best(items: Sequence[str] | None) -> dict[str, float]:
    out = {}
    for item in items or []:
        env, _, value = item.partition("=")
        try:
            out[env.strip()] = float(value)
        except ValueError:
            env = ""
        if not env.strip():
            raise ReportError(f"--best takes ENV=VALUE (e.g. acrobot=-60), not {item!r}")
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchrl_dqbs.train.report",
        description="Learning curves, performance profiles and summary tables (final and AUC "
        "returns with 95%% bootstrap CIs, comparisons, IQM, aggregates) from trainer run "
        "directories / Hydra multirun sweeps.",
    )
    p.add_argument("dirs", nargs="+", metavar="sweep_dir",
                   help="run or sweep directories, searched recursively for .hydra/config.yaml")  # fmt: skip
    p.add_argument(
        "--out", default=None, help="output directory (default: <first sweep_dir>/report)"
    )
    p.add_argument("--group-by", nargs="*", default=None, metavar="KEY",
                   help="dotted config keys to group by besides env, buffer, algo, replacing the "
                   "detected swept keys (none given: those three only)")  # fmt: skip
    p.add_argument("--algo", default="dqbs",
                   help="the algorithm compared with the others (default: dqbs)")  # fmt: skip
    p.add_argument("--reps", type=int, default=tables.DEFAULT_REPS,
                   help="bootstrap resamples of the rliable statistics (mean / IQM CIs, probability "
                   f"of improvement, aggregates, profiles; default {tables.DEFAULT_REPS})")  # fmt: skip
    p.add_argument("--best", nargs="*", default=None, metavar="ENV=VALUE",
                   help="best reachable return of an env for the normalized scores (e.g. a "
                   "literature value), replacing the default: exact for cartpole, the best final "
                   "return in the data for the others")  # fmt: skip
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
        best = _parse_best(args.best)
        written = write_report(args.dirs, args.out, args.group_by, args.reps, best, algo=args.algo)
    except (ReportError, CatalogError) as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    print(f"report: wrote {', '.join(written)} to {written['summary.md'].parent}")
    return 0
