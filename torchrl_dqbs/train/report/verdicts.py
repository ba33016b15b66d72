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

Writes ``verdicts.csv`` (one row per comparison) and ``verdicts.md`` (per family: how many
verdicts are better / worse before and after correction, and the table) to ``--out``
(default: the YAML file's folder).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from torchrl_dqbs.train.catalog import CatalogError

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
            runs = [str(path.parent / r) for r in c["runs"]]  # an absolute r stays itself
            entries.append(
                {"table": c["table"], "runs": runs, "setting": str(c.get("setting", ""))}
            )
        out[str(name)] = {"about": str(fam.get("about", "")), "comparisons": entries}
    return out


def family_verdicts(families: dict[str, dict[str, Any]]) -> pd.DataFrame:
    """One row per comparison of every family (:data:`COLUMNS`), Holm-corrected per family."""
    _require_rliable()
    frames = []
    for name, fam in families.items():
        parts = []
        for c in fam["comparisons"]:
            table = TABLES[c["table"]](load_runs(c["runs"]))
            if table.empty:
                raise ReportError(
                    f"family {name!r}: no {c['table']} comparison in {' '.join(c['runs'])}"
                )
            parts.append(
                table.assign(table=c["table"], setting=c["setting"], runs=" ".join(c["runs"]))
            )
        corrected = with_holm(*parts)
        size = sum(len(p) for p in corrected)
        frames += [p.assign(family=name, family_size=size) for p in corrected]
    out = pd.concat(frames, ignore_index=True)
    for col in ("algo_setting", "baseline_setting"):
        out[col] = out[col].fillna("") if col in out else ""
    return out[list(COLUMNS)]


def _who(algo: Any, setting: str, table: str) -> str:
    # paper_buffer rows compare buffers: their algo / baseline columns hold the buffers
    name = str(algo) if table == "paper_buffer" else algo_label(algo)
    return name + (f" {setting}" if setting else "")


def verdicts_markdown(table: pd.DataFrame, families: dict[str, dict[str, Any]]) -> str:
    """``verdicts.md``: per family its question, the counts and one row per comparison."""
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
            paper = r["table"] == "paper_buffer"
            cells = [
                env_label(r["env"]),
                # paper_buffer rows: the buffer column holds the algorithm
                algo_label(r["buffer"]) if paper else _fmt_value(r["buffer"]),
                r["setting"] or "-",
                f"{_who(r['algo'], r['algo_setting'], r['table'])} (n={r['n_algo']})",
                f"{_who(r['baseline'], r['baseline_setting'], r['table'])} (n={r['n_baseline']})",
                "AUC" if r["metric"] == "auc" else r["metric"],
                f"{r['difference']:+.1f}",
                _fmt_ci(r["ci_low"], r["ci_high"]),
                f"{r['p_improvement']:.2f}",
                fmt_p(r["p_value"]),
                r["verdict"],
                fmt_p(r["p_holm"]),
                r["verdict_holm"],
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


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
    except (ReportError, CatalogError) as e:
        print(f"verdicts: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.families).parent
    out.mkdir(parents=True, exist_ok=True)
    from .cli import _versus_csv

    _versus_csv(table).to_csv(out / "verdicts.csv", index=False)
    (out / "verdicts.md").write_text(verdicts_markdown(table, families))
    print(f"verdicts: wrote verdicts.csv, verdicts.md to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
