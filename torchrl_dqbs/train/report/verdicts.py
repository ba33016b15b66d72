"""Verdicts corrected per family of comparisons, across several reports.

Usage::

    python -m torchrl_dqbs.train.report.verdicts FAMILIES.yaml [--out DIR]

A report corrects the verdicts it gives over its own comparisons. A claim such as "the
paper's Figure 2, answered" spans several reports (each env's sweep, each setting), so its
family is written down in a YAML file, one key per family::

    figure2:
      about: DQBS against DQN and each ablation, per panel of the paper's Figure 2
      comparisons:
        - table: versus            # versus | paper_buffer | settings
          runs: [comparison_16_seeds/cartpole/runs, comparison_16_seeds/acrobot/runs]
        - table: versus
          runs: [comparison_16_seeds/mountaincar-paper-best/runs]
          setting: "+preset=paper_best"   # optional, shown beside each of its rows

``runs`` are read as one report reads them (paths relative to the YAML file); ``table`` names
which of its comparisons enter: ``versus`` (DQBS against each other algorithm,
:func:`~torchrl_dqbs.train.report.versus`), ``paper_buffer`` (the paper code's prioritized
replay against standard PER) or ``settings`` (an ablation: DQBS at each swept setting against
each other group of its cell, :func:`~torchrl_dqbs.train.report.tables.settings_versus`).
Each family is corrected on its own (Holm-Bonferroni over all its rows,
:func:`~torchrl_dqbs.train.report.tables.with_holm`).

A comparison may name the runs that replicate it on fresh seeds::

        - table: versus
          runs: [comparison_16_seeds/cartpole/runs]
          replication: [replication/cartpole/runs]

Its family is then also judged as :func:`replication_verdicts` says: the replication on its
own (Holm over the replication's comparisons), and every comparison pooled over both sets of
seeds (Holm over the whole family again). A better / worse verdict **stands** where the
replication's difference has the same sign and the pooled, corrected verdict is the same.

Writes ``verdicts.csv`` (one row per comparison) and ``verdicts.md`` (per family: how many
verdicts are better / worse before and after correction, and the table; then the replication
where there is one), and ``replication.csv`` where a family has a replication, to ``--out``
(default: the YAML file's folder).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from torchrl_dqbs.train.report.catalog import CatalogError

from .runs import ReportError, _fmt_value, algo_label, env_label, load_runs
from .tables import (
    VERSUS_COLUMNS,
    _paper_buffer_table,
    _require_rliable,
    _versus_table,
    settings_versus,
    with_holm,
)

TABLES = {"versus": _versus_table, "paper_buffer": _paper_buffer_table, "settings": settings_versus}

COLUMNS: tuple[str, ...] = (
    "family",
    "family_size",
    "table",
    "setting",
    "runs",
    *VERSUS_COLUMNS,
    "algo_setting",
    "baseline_setting",
    "p_holm",
    "verdict_holm",
)


def read_families(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """The families of a YAML file, checked: ``{name: {"about": str, "comparisons":
    [{"table", "runs" (resolved paths), "setting"}]}}``; :class:`ReportError` otherwise."""
    import yaml

    path = Path(path)
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ReportError(f"cannot read {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    if not isinstance(spec, dict) or not spec:
        raise ReportError(f"{path}: expected a mapping of family names to families")
    out = {}
    for name, fam in spec.items():
        where = f"{path}: family {name!r}"
        if not isinstance(fam, dict) or not isinstance(fam.get("comparisons"), list):
            raise ReportError(f"{where} needs a list 'comparisons'")
        entries = []
        for i, c in enumerate(fam["comparisons"]):
            ok = isinstance(c, dict) and c.get("table") in TABLES
            ok = ok and isinstance(c.get("runs"), list) and bool(c["runs"])
            if not ok:
                raise ReportError(
                    f"{where}, comparison {i}: needs 'table' ({' | '.join(TABLES)}) "
                    "and a non-empty list 'runs'"
                )
            replication = c.get("replication", [])
            if not isinstance(replication, list):
                raise ReportError(f"{where}, comparison {i}: 'replication' must be a list of runs")
            entries.append(
                {
                    "table": c["table"],
                    # an absolute path stays itself
                    "runs": [str(path.parent / r) for r in c["runs"]],
                    "replication": [str(path.parent / r) for r in replication],
                    "setting": str(c.get("setting", "")),
                }
            )
        out[str(name)] = {"about": str(fam.get("about", "")), "comparisons": entries}
    return out


def _comparisons(name: str, c: dict[str, Any], runs: list[str]) -> pd.DataFrame:
    """The rows of comparison ``c`` of family ``name`` over ``runs``, labelled as it says."""
    table = TABLES[c["table"]](load_runs(runs))
    if table.empty:
        raise ReportError(f"family {name!r}: no {c['table']} comparison in {' '.join(runs)}")
    return table.assign(table=c["table"], setting=c["setting"], runs=" ".join(runs))


def _one_family(name: str, parts: list[pd.DataFrame]) -> pd.DataFrame:
    """The parts as one family, Holm-corrected over all their rows (:data:`COLUMNS`)."""
    corrected = with_holm(*parts)
    size = sum(len(p) for p in corrected)
    out = pd.concat([p.assign(family=name, family_size=size) for p in corrected])
    for col in ("algo_setting", "baseline_setting"):
        out[col] = out[col].fillna("") if col in out else ""
    return out[list(COLUMNS)].reset_index(drop=True)


def family_verdicts(families: dict[str, dict[str, Any]]) -> pd.DataFrame:
    """One row per comparison of every family (:data:`COLUMNS`), Holm-corrected per family."""
    _require_rliable()
    frames = [
        _one_family(name, [_comparisons(name, c, c["runs"]) for c in fam["comparisons"]])
        for name, fam in families.items()
    ]
    return pd.concat(frames, ignore_index=True)


#: What identifies one comparison across its original runs, its replication and both pooled.
COMPARISON_KEY: tuple[str, ...] = (
    "table",
    "setting",
    "env",
    "buffer",
    "algo",
    "algo_setting",
    "baseline",
    "baseline_setting",
    "metric",
)

_PART_COLUMNS = ("n_algo", "n_baseline", "difference", "ci_low", "ci_high", "p_value", "p_holm")


def _stands(r: pd.Series) -> str:
    """``yes`` / ``no`` for a better / worse verdict at its original seeds, ``not replicated``
    without replication runs, ``-`` for a comparison that had no verdict to replicate."""
    if r["verdict"] not in ("better", "worse"):
        return "-"
    if not np.isfinite(r["difference_replication"]):
        return "not replicated"
    agrees = np.sign(r["difference_replication"]) == np.sign(r["difference"])
    return "yes" if agrees and r["verdict_holm_pooled"] == r["verdict"] else "no"


def replication_verdicts(families: dict[str, dict[str, Any]], table: pd.DataFrame) -> pd.DataFrame:
    """Per family with replication runs, one row per comparison with a verdict at its original
    seeds or a replication: the original (``table``, :func:`family_verdicts`'s), the
    replication on its own (``*_replication``, Holm over the family's replicated
    comparisons), the seeds of both pooled (``*_pooled``, Holm over every comparison of the
    family, pooled where replicated), and ``stands`` (:func:`_stands`)."""
    frames = []
    for name, fam in families.items():
        entries = fam["comparisons"]
        if not any(c["replication"] for c in entries):
            continue
        original = table[table["family"] == name]
        replicated = [_comparisons(name, c, c["replication"]) for c in entries if c["replication"]]
        pooled = []
        for c in entries:
            if c["replication"]:
                pooled.append(_comparisons(name, c, c["runs"] + c["replication"]))
            else:  # not rerun: its original rows, corrected again within the pooled family
                rows = original[original["runs"] == " ".join(c["runs"])]
                pooled.append(rows.drop(columns=["p_holm", "verdict_holm"]))
        key = list(COMPARISON_KEY)
        parts = [
            _one_family(name, p)[[*key, *_PART_COLUMNS, "verdict", "verdict_holm"]].add_suffix(s)
            for p, s in ((replicated, "_replication"), (pooled, "_pooled"))
        ]
        out = original
        for part, s in zip(parts, ("_replication", "_pooled")):
            out = out.merge(part.rename(columns={k + s: k for k in key}), on=key, how="left")
        keep = out["verdict"].isin(["better", "worse"]) | out["difference_replication"].notna()
        out = out[keep].copy()
        out["stands"] = out.apply(_stands, axis=1)
        frames.append(out)
    if not frames:
        return pd.DataFrame()
    return pd.concat(frames, ignore_index=True)


def _who(algo: Any, setting: str, table: str) -> str:
    # paper_buffer rows compare buffers: their algo / baseline columns hold the buffers
    name = str(algo) if table == "paper_buffer" else algo_label(algo)
    return name + (f" {setting}" if setting else "")


def _labels(r: pd.Series, sizes: bool = False) -> list[str]:
    """A comparison row's env, buffer, setting, X, Y (with their seed counts: ``sizes``) and
    metric, as ``verdicts.md`` shows them."""
    paper = r["table"] == "paper_buffer"
    x = _who(r["algo"], r["algo_setting"], r["table"])
    y = _who(r["baseline"], r["baseline_setting"], r["table"])
    if sizes:
        x, y = f"{x} (n={r['n_algo']})", f"{y} (n={r['n_baseline']})"
    return [
        env_label(r["env"]),
        # paper_buffer rows: the buffer column holds the algorithm
        algo_label(r["buffer"]) if paper else _fmt_value(r["buffer"]),
        r["setting"] or "-",
        x,
        y,
        "AUC" if r["metric"] == "auc" else r["metric"],
    ]


def verdicts_markdown(
    table: pd.DataFrame,
    families: dict[str, dict[str, Any]],
    replication: pd.DataFrame | None = None,
) -> str:
    """``verdicts.md``: per family its question, the counts and one row per comparison; then
    its replication (:func:`replication_verdicts`), if it has one."""
    from .markdown import _fmt_ci, _md_escape, fmt_p

    lines = [
        "# Verdicts corrected per family of comparisons",
        "",
        (
            "Each comparison: the difference of the means (X - Y) with its 95% percentile "
            "bootstrap CI (each side's seeds resampled independently, scipy, 9999 resamples, "
            "seed 0), P(X > Y) over seed pairs, the two-sided p-value from the same resamples "
            "(twice the share on the far side of 0), the verdict (better / worse where the "
            "CI excludes 0), the Holm-adjusted p over the comparisons of its family, and the "
            "verdict after correction: better / worse only where the adjusted p is below 0.05. "
            "Each family is corrected on its own."
        ),
    ]
    for name, fam in families.items():
        rows = table[table["family"] == name]
        before = rows["verdict"].isin(["better", "worse"]).sum()
        after = rows["verdict_holm"].isin(["better", "worse"]).sum()
        lines += [
            "",
            f"## {name}",
            "",
            *([fam["about"], ""] if fam["about"] else []),
            (
                f"{len(rows)} comparisons: {before} better or worse before correction, "
                f"{after} after Holm."
            ),
            "",
            "| env | buffer | setting | X | Y | metric | X - Y | 95% CI | P(X > Y) | p | verdict "
            "| Holm p | after Holm |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for _, r in rows.iterrows():
            cells = [
                *_labels(r, sizes=True),
                f"{r['difference']:+.1f}",
                _fmt_ci(r["ci_low"], r["ci_high"]),
                f"{r['p_improvement']:.2f}",
                fmt_p(r["p_value"]),
                r["verdict"],
                fmt_p(r["p_holm"]),
                r["verdict_holm"],
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
        if replication is not None and not replication.empty:
            lines += _replication_markdown(replication[replication["family"] == name])
    return "\n".join(lines) + "\n"


def _replication_markdown(rows: pd.DataFrame) -> list[str]:
    from .markdown import _fmt_ci, _md_escape, fmt_p

    if rows.empty:
        return []
    stands = (rows["stands"] == "yes").sum()
    verdicts = (rows["stands"] != "-").sum()
    missing = (rows["stands"] == "not replicated").sum()
    lines = [
        "",
        f"### {rows['family'].iloc[0]}: replicated on fresh seeds",
        "",
        (
            f"{verdicts} better or worse verdicts at the original seeds (before correction); "
            f"{stands} stand: the replication's difference has the same sign, and pooled over "
            "both sets of seeds the verdict after Holm (over every comparison of the family, "
            "pooled where replicated) is the same."
            + (f" {missing} had no replication runs." if missing else "")
        ),
        "",
        "| env | buffer | setting | X | Y | metric | original: X - Y [95% CI] | verdict "
        "| replication: X - Y [95% CI] | n | pooled: X - Y [95% CI] | n | Holm p | after Holm "
        "| stands |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def part(r: pd.Series, s: str) -> list[str]:
        if not np.isfinite(r["difference" + s]):
            return ["missing", "-"]
        n = f"{int(r['n_algo' + s])}, {int(r['n_baseline' + s])}"
        return [f"{r['difference' + s]:+.1f} {_fmt_ci(r['ci_low' + s], r['ci_high' + s])}", n]

    for _, r in rows.iterrows():
        pooled = np.isfinite(r["difference_pooled"])
        cells = [
            *_labels(r),
            f"{r['difference']:+.1f} {_fmt_ci(r['ci_low'], r['ci_high'])}",
            r["verdict"],
            *part(r, "_replication"),
            *part(r, "_pooled"),
            fmt_p(r["p_holm_pooled"]) if pooled else "-",
            r["verdict_holm_pooled"] if pooled else "-",
            r["stands"],
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code (0 ok, 2 bad input)."""
    p = argparse.ArgumentParser(
        prog="python -m torchrl_dqbs.train.report.verdicts",
        description="Verdicts Holm-corrected per family of comparisons, over several reports.",
    )
    p.add_argument("families", help="YAML file of the families (see the module's docstring)")
    p.add_argument("--out", default=None, help="output directory (default: the YAML's folder)")
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        families = read_families(args.families)
        table = family_verdicts(families)
        replication = replication_verdicts(families, table)
    except (ReportError, CatalogError) as e:
        print(f"verdicts: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.families).parent
    out.mkdir(parents=True, exist_ok=True)
    from .cli import _versus_csv

    _versus_csv(table).to_csv(out / "verdicts.csv", index=False)
    (out / "verdicts.md").write_text(verdicts_markdown(table, families, replication))
    written = "verdicts.csv, verdicts.md"
    if not replication.empty:
        rounded = {
            c + s: 2
            for c in ("difference", "ci_low", "ci_high")
            for s in ("", "_replication", "_pooled")
        }
        rounded |= {
            c + s: 4 for c in ("p_value", "p_holm") for s in ("", "_replication", "_pooled")
        }
        replication.round(rounded).to_csv(out / "replication.csv", index=False)
        written += ", replication.csv"
    print(f"verdicts: wrote {written} to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
