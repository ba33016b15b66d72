#!/usr/bin/env python
"""The paper's analysis of the committed runs: every report folder under results/, the verdicts
per family of comparisons with their replication, and the README's headline figure.

    python results/paper_analysis.py                 # all of it (about 20 minutes on one core)
    python results/paper_analysis.py -j 2            # the report folders two at a time
    python results/paper_analysis.py report OUT SOURCE [SOURCE ...]   # one report folder
    python results/paper_analysis.py verdicts [FAMILIES.yaml]  # beside it (default results/verdicts/)
    python results/paper_analysis.py figure          # results/figures/headline.png

Run it from the repository's root: the reports name their sources as given. A report folder is
``python -m torchrl_dqbs.train.report`` of its runs (DQBS against each other algorithm) with the
paper's own material added here: the value of its Figure 2 per cell, and the paper code's
prioritized replay (``buffer=paper_prioritized``) against standard PER in the same Holm family.

The verdicts (``results/verdicts/``): a claim such as "the paper's Figure 2, answered" spans
several reports, so its family of comparisons is written down in ``families.yaml``, one key per
family: ``about`` and ``comparisons``, each ``{table, runs, setting, replication}``: ``table``
is ``versus`` (DQBS against each other algorithm), ``paper_buffer`` or ``settings`` (an
ablation: DQBS at each swept setting against each other group of its cell); ``runs`` and
``replication`` are run folders (relative to the YAML file). Each family is Holm-corrected on
its own. Where a comparison names its replication on fresh seeds, the family is also judged on
the replication alone and on both sets of seeds pooled (Holm over the whole family again): a
better / worse verdict *stands* where the replication's difference has the same sign and the
pooled, corrected verdict is the same. Writes ``verdicts.csv``, ``verdicts.md`` and
``replication.csv``.
"""

from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from torchrl_dqbs.train import report
from torchrl_dqbs.train.report import catalog
from torchrl_dqbs.train.report.cli import VERSUS_DECIMALS
from torchrl_dqbs.train.report.markdown import fmt_ci, fmt_p, holm_note, md_table
from torchrl_dqbs.train.report.runs import CELL_KEYS, algo_label, env_label, fmt_value

RESULTS = Path("results")
HEADLINE = RESULTS / "figures" / "headline.png"
HEADLINE_RUNS = [
    f"results/comparison_16_seeds/{env}/runs" for env in ("cartpole", "acrobot", "mountaincar")
]
#: Report folders of several sweeps; every other report folder is its own ``runs/``.
COMBINED = {
    "comparison_16_seeds/both_envs": ["comparison_16_seeds/cartpole", "comparison_16_seeds/acrobot"],
    "comparison_16_seeds/all_envs": [f"comparison_16_seeds/{e}" for e in ("cartpole", "acrobot", "mountaincar")],
    **{f"paper_buffer/{e}_with_standard_per": [f"comparison_16_seeds/{e}", f"paper_buffer/{e}"] for e in ("cartpole", "acrobot")},
}  # fmt: skip

#: The paper's Figure 2 at the last episode, read by eye off its plots (APPROXIMATE: +-5 on
#: CartPole, +-15 elsewhere): the mean over 4 seeds of the smoothed greedy return (gamma 0.999)
#: at the paper's own settings, by (env, buffer) and the algorithms DQN, BackwardDQN,
#: MultiBatchDQN, DQBS.
FIGURE2 = {
    ("cartpole", "random"): (165, 160, 155, 180),
    ("acrobot", "random"): (-140, -210, -200, -225),
    ("mountaincar", "random"): (-145, -150, -145, -120),
    ("cartpole", "prioritized"): (168, 110, 153, 178),
    ("acrobot", "prioritized"): (-290, -350, -350, -220),
    ("mountaincar", "prioritized"): (-181, -181, -181, -167),
}
FIGURE2_FINAL = {
    (env, buf, algo): float(v)
    for (env, buf), values in FIGURE2.items()
    for algo, v in zip(("dqn", "backward_dqn", "multibatch_dqn", "dqbs"), values)
}


def figure2_values(summary: pd.DataFrame, runs: pd.DataFrame) -> list[float]:
    """Figure 2's value of each summary row, or NaN where the runs are not at its settings: a
    length other than the paper's (the env's default ``episodes``), or a cell an ablation
    splits. The paper's prioritized panels were made with its own buffer: paper_prioritized's
    value is prioritized's."""
    per_cell = summary.groupby(list(CELL_KEYS), sort=False).size()
    out = []
    for r in summary.itertuples(index=False):
        env, buf, algo = r.env, r.buffer, r.algo
        mine = runs[(runs["env"] == env) & (runs["buffer"] == buf) & (runs["algo"] == algo)]
        done = mine[mine["status"] == "complete"]
        lengths = set((done if len(done) else mine)["episodes"])
        facts = catalog.envs().get(env)
        usual = (
            facts is not None and lengths == {facts.episodes} and per_cell[(env, buf, algo)] == 1
        )
        key = (env, "prioritized" if buf == "paper_prioritized" else buf, algo)
        out.append(FIGURE2_FINAL.get(key, math.nan) if usual else math.nan)
    return out


FIGURE2_REFERENCE = report.Reference(
    column="paper_final",
    header="paper final (approx.)",
    note="Paper = its Figure 2 at the last episode, read by eye off its plots at its own settings (approximate: +-5 CartPole, +-15 elsewhere; `-` unless the runs trained the paper's 200 episodes, 400 on MountainCar, and `-` in a cell that an ablation splits: Figure 2 is not the paper's ablation figures).",
    values=figure2_values,
    shown="~{:.0f}",
)


def paper_buffer_table(df: pd.DataFrame) -> pd.DataFrame:
    """Each algorithm with the paper code's prioritized replay against itself with standard
    PER, per env; empty unless the runs hold both, or for an ablation."""
    if report.swept_keys(df) or not {"paper_prioritized", "prioritized"} <= set(df["buffer"]):
        return pd.DataFrame()
    return report.versus(df, "paper_prioritized", "prioritized", between="buffer")


FAMILY = "this table and the paper-buffer table, if any"


def comparisons(df: pd.DataFrame) -> list[report.Comparison]:
    """DQBS against DQN and the ablations, and the paper-buffer table: one Holm family."""
    versus = report.versus_comparison(
        report.versus_all(df, "dqbs"), "dqbs", "DQBS against DQN and the ablations", FAMILY
    )
    about = lambda n: (  # noqa: E731
        "Each algorithm with `buffer=paper_prioritized` (a reproduction of the paper code's prioritized replay) against itself with `buffer=prioritized` (standard PER): difference of the means (paper's - standard) with its 95% CI, P(a seed with the paper's buffer > a seed with standard PER) and the verdict, as above."
        + holm_note(n, FAMILY)
    )
    header = ["env", "algo", "metric", "paper's buffer", "standard PER", "paper's - standard"]
    header += ["95% CI", "P(improvement)", "verdict", "p", "after Holm"]
    paper = report.Comparison(
        "paper_buffer.csv", paper_buffer_table(df), "The paper code's prioritized replay against standard PER", about, header, between="buffer"
    )  # fmt: skip
    return [versus, paper]


def write_report(out: str, sources: list[str]) -> str:
    report.write_report(
        sources, out, algo="dqbs", reference=FIGURE2_REFERENCE, comparisons=comparisons
    )
    return out


def _is_report(summary: Path) -> bool:
    return summary.is_file() and summary.read_text().startswith("# DQBS report\n")


def report_folders() -> dict[str, list[str]]:
    """Every report folder under results/ (one holding the report's ``summary.md`` beside ``runs/``, or one of
    :data:`COMBINED`) -> its sources."""
    single = {
        str(p.parent): [str(p)]
        for p in sorted(RESULTS.glob("**/runs"))
        if _is_report(p.parent / "summary.md") and "runs" not in p.parent.parts
    }
    combined = {
        str(RESULTS / o): [str(RESULTS / s / "runs") for s in src] for o, src in COMBINED.items()
    }
    return single | combined


# --------------------------------------------------------------------------- verdicts

TABLES = {
    "versus": lambda df: report.versus_all(df, "dqbs"),
    "paper_buffer": paper_buffer_table,
    "settings": lambda df: report.settings_versus(df, "dqbs"),
}
COLUMNS = ["family", "family_size", "table", "setting", "runs", *report.tables.VERSUS_COLUMNS]
COLUMNS += ["algo_setting", "baseline_setting", "p_holm", "verdict_holm"]
#: What identifies one comparison across its original runs, its replication and both pooled.
KEY = [
    "table",
    "setting",
    "env",
    "buffer",
    "algo",
    "algo_setting",
    "baseline",
    "baseline_setting",
    "metric",
]
PARTS = [
    "n_algo",
    "n_baseline",
    "difference",
    "ci_low",
    "ci_high",
    "p_value",
    "p_holm",
    "verdict",
    "verdict_holm",
]


def read_families(path: Path) -> dict:
    """The families of a YAML file, checked, with their paths resolved; one line otherwise."""
    try:
        spec = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise report.ReportError(
            f"cannot read {path}: {type(e).__name__}: {e}".splitlines()[0]
        ) from None
    if not isinstance(spec, dict) or not spec:
        raise report.ReportError(f"{path}: expected a mapping of family names to families")
    out = {}
    for name, fam in spec.items():
        where = f"{path}: family {name!r}"
        if not isinstance(fam, dict) or not isinstance(fam.get("comparisons"), list):
            raise report.ReportError(f"{where} needs a list 'comparisons'")
        entries = []
        for i, c in enumerate(fam["comparisons"]):
            ok = (
                isinstance(c, dict)
                and c.get("table") in TABLES
                and isinstance(c.get("runs"), list)
                and c["runs"]
            )
            if not ok:
                raise report.ReportError(
                    f"{where}, comparison {i}: needs 'table' ({' | '.join(TABLES)}) and a non-empty list 'runs'"
                )
            if not isinstance(c.get("replication", []), list):
                raise report.ReportError(
                    f"{where}, comparison {i}: 'replication' must be a list of runs"
                )
            resolve = lambda runs: [str(path.parent / r) for r in runs]  # noqa: E731
            entries.append(
                {
                    "table": c["table"],
                    "runs": resolve(c["runs"]),
                    "replication": resolve(c.get("replication", [])),
                    "setting": str(c.get("setting", "")),
                }
            )
        out[str(name)] = {"about": str(fam.get("about", "")), "comparisons": entries}
    return out  # fmt: skip


def _comparisons(name: str, c: dict, runs: list[str]) -> pd.DataFrame:
    table = TABLES[c["table"]](report.load_runs(runs))
    if table.empty:
        raise report.ReportError(f"family {name!r}: no {c['table']} comparison in {' '.join(runs)}")
    return table.assign(table=c["table"], setting=c["setting"], runs=" ".join(runs))


def _one_family(name: str, parts: list[pd.DataFrame]) -> pd.DataFrame:
    corrected = report.with_holm(*parts)
    size = sum(map(len, corrected))
    out = pd.concat([p.assign(family=name, family_size=size) for p in corrected])
    for col in ("algo_setting", "baseline_setting"):
        out[col] = out[col].fillna("") if col in out else ""
    return out[COLUMNS].reset_index(drop=True)


def family_verdicts(families: dict) -> pd.DataFrame:
    """One row per comparison of every family, Holm-corrected per family."""
    return pd.concat(
        [_one_family(n, [_comparisons(n, c, c["runs"]) for c in f["comparisons"]]) for n, f in families.items()],
        ignore_index=True,
    )  # fmt: skip


def _stands(r: pd.Series) -> str:
    if r["verdict"] not in ("better", "worse"):
        return "-"
    if not np.isfinite(r["difference_replication"]):
        return "not replicated"
    agrees = np.sign(r["difference_replication"]) == np.sign(r["difference"])
    return "yes" if agrees and r["verdict_holm_pooled"] == r["verdict"] else "no"


def replication_verdicts(families: dict, table: pd.DataFrame) -> pd.DataFrame:
    """Per family with replication runs, each comparison with a verdict at its original seeds
    or a replication: the original, the replication alone (``*_replication``, Holm over the
    family's replicated comparisons), both seed sets pooled (``*_pooled``, Holm over the whole
    family, pooled where replicated) and ``stands``."""
    frames = []
    for name, fam in families.items():
        entries = fam["comparisons"]
        if not any(c["replication"] for c in entries):
            continue
        original = table[table["family"] == name]
        replicated = [_comparisons(name, c, c["replication"]) for c in entries if c["replication"]]
        pooled = [
            _comparisons(name, c, c["runs"] + c["replication"]) if c["replication"]
            # not rerun: its original rows, corrected again within the pooled family
            else original[original["runs"] == " ".join(c["runs"])].drop(columns=["p_holm", "verdict_holm"])
            for c in entries
        ]  # fmt: skip
        out = original
        for part, s in ((replicated, "_replication"), (pooled, "_pooled")):
            rows = _one_family(name, part)[KEY + PARTS].rename(columns={p: p + s for p in PARTS})
            out = out.merge(rows, on=KEY, how="left")
        out = out[
            out["verdict"].isin(["better", "worse"]) | out["difference_replication"].notna()
        ].copy()
        out["stands"] = out.apply(_stands, axis=1)
        frames.append(out)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _labels(t: pd.DataFrame, sizes: bool = False) -> pd.DataFrame:
    """Env, buffer, setting, X, Y (with their seed counts: ``sizes``) and metric as shown;
    paper_buffer rows compare buffers: their buffer column holds the algorithm."""
    paper = t["table"] == "paper_buffer"

    def who(col: str, n: str) -> list[str]:
        names = [str(a) if p else algo_label(a) for a, p in zip(t[col], paper)]
        shown = [a + (f" {s}" if s else "") for a, s in zip(names, t[f"{col}_setting"])]
        return [f"{a} (n={k})" for a, k in zip(shown, t[n])] if sizes else shown

    return pd.DataFrame({
        "env": t["env"].map(env_label),
        "buffer": [algo_label(b) if p else fmt_value(b) for b, p in zip(t["buffer"], paper)],
        "setting": t["setting"].replace("", "-"),
        "X": who("algo", "n_algo"), "Y": who("baseline", "n_baseline"),
        "metric": t["metric"].replace("auc", "AUC"),
    })  # fmt: skip


def _with_ci(t: pd.DataFrame, s: str = "") -> list[str]:
    return [
        f"{d:+.1f} {fmt_ci(lo, hi)}"
        for d, lo, hi in zip(t["difference" + s], t["ci_low" + s], t["ci_high" + s])
    ]


def verdicts_markdown(table: pd.DataFrame, families: dict, replication: pd.DataFrame) -> str:
    lines = [
        "# Verdicts corrected per family of comparisons",
        "",
        "Each comparison: the difference of the means (X - Y) with its 95% percentile bootstrap CI (each side's seeds resampled independently, scipy, 9999 resamples, seed 0), P(X > Y) over seed pairs, the two-sided p-value from the same resamples (twice the share on the far side of 0), the verdict (better / worse where the CI excludes 0), the Holm-adjusted p over the comparisons of its family, and the verdict after correction: better / worse only where the adjusted p is below 0.05. Each family is corrected on its own.",
    ]  # fmt: skip
    for name, fam in families.items():
        t = table[table["family"] == name].reset_index(drop=True)
        before, after = (t[c].isin(["better", "worse"]).sum() for c in ("verdict", "verdict_holm"))
        shown = _labels(t, sizes=True).assign(**{
            "X - Y": t["difference"].map("{:+.1f}".format),
            "95% CI": [fmt_ci(lo, hi) for lo, hi in zip(t["ci_low"], t["ci_high"])],
            "P(X > Y)": t["p_improvement"].map("{:.2f}".format), "p": t["p_value"].map(fmt_p),
            "verdict": t["verdict"], "Holm p": t["p_holm"].map(fmt_p), "after Holm": t["verdict_holm"],
        })  # fmt: skip
        lines += ["", f"## {name}", "", *([fam["about"], ""] if fam["about"] else [])]
        lines += [
            f"{len(t)} comparisons: {before} better or worse before correction, {after} after Holm.",
            "",
        ]
        lines += md_table(shown)
        if not replication.empty:
            lines += _replication_markdown(
                replication[replication["family"] == name].reset_index(drop=True)
            )
    return "\n".join(lines) + "\n"


def _replication_markdown(t: pd.DataFrame) -> list[str]:
    if t.empty:
        return []
    verdicts, stands, missing = (
        (t["stands"] != "-").sum(),
        (t["stands"] == "yes").sum(),
        (t["stands"] == "not replicated").sum(),
    )

    def part(s: str) -> tuple[list[str], list[str]]:
        there = np.isfinite(t["difference" + s])
        n = [
            f"{int(a)}, {int(b)}" if ok else "-"
            for a, b, ok in zip(t["n_algo" + s], t["n_baseline" + s], there)
        ]
        return [d if ok else "missing" for d, ok in zip(_with_ci(t, s), there)], n

    (rep, rep_n), (pool, pool_n) = part("_replication"), part("_pooled")
    pooled = np.isfinite(t["difference_pooled"])
    shown = _labels(t)
    shown["original"], shown["verdict"] = _with_ci(t), t["verdict"]
    shown["replication"], shown["n1"], shown["pooled"], shown["n2"] = rep, rep_n, pool, pool_n
    shown["Holm p"] = [fmt_p(p) if ok else "-" for p, ok in zip(t["p_holm_pooled"], pooled)]
    shown["after Holm"] = [v if ok else "-" for v, ok in zip(t["verdict_holm_pooled"], pooled)]
    shown["stands"] = t["stands"]
    shown.columns = [
        *shown.columns[:6],
        "original: X - Y [95% CI]",
        "verdict",
        "replication: X - Y [95% CI]",
        "n",
        "pooled: X - Y [95% CI]",
        "n",
        "Holm p",
        "after Holm",
        "stands",
    ]
    return [
        "", f"### {t['family'].iloc[0]}: replicated on fresh seeds", "",
        f"{verdicts} better or worse verdicts at the original seeds (before correction); {stands} stand: the replication's difference has the same sign, and pooled over both sets of seeds the verdict after Holm (over every comparison of the family, pooled where replicated) is the same."
        + (f" {missing} had no replication runs." if missing else ""),
        "", *md_table(shown),
    ]  # fmt: skip


def write_verdicts(families_yaml: Path = RESULTS / "verdicts" / "families.yaml") -> None:
    families = read_families(families_yaml)
    table = family_verdicts(families)
    replication = replication_verdicts(families, table)
    out = families_yaml.parent
    table.round(VERSUS_DECIMALS).to_csv(out / "verdicts.csv", index=False)
    (out / "verdicts.md").write_text(verdicts_markdown(table, families, replication))
    if not replication.empty:
        cols = [
            c + s
            for c in ("difference", "ci_low", "ci_high")
            for s in ("", "_replication", "_pooled")
        ]
        nd = dict.fromkeys(cols, 2) | {
            c + s: 4 for c in ("p_value", "p_holm") for s in ("", "_replication", "_pooled")
        }
        replication.round(nd).to_csv(out / "replication.csv", index=False)


def write_headline() -> None:
    """The comparison at 16 seeds: learning curves of each algorithm per env x buffer."""
    HEADLINE.parent.mkdir(exist_ok=True)
    report.plot_comparison(report.load_runs(HEADLINE_RUNS), HEADLINE)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "what", nargs="?", default="all", choices=["all", "report", "verdicts", "figure"]
    )
    p.add_argument(
        "paths", nargs="*", help="report: OUT SOURCE [SOURCE ...]; verdicts: FAMILIES.yaml"
    )
    p.add_argument("-j", "--jobs", type=int, default=1, help="report folders built at once")
    args = p.parse_args(argv)
    try:
        if args.what == "report":
            if len(args.paths) < 2:
                raise report.ReportError("report takes OUT SOURCE [SOURCE ...]")
            write_report(args.paths[0], args.paths[1:])
        if args.what == "all":
            with ProcessPoolExecutor(args.jobs) as pool:
                for out in pool.map(write_report, *zip(*report_folders().items())):
                    print(f"paper_analysis: wrote {out}", flush=True)
        if args.what in ("all", "verdicts"):
            write_verdicts(*(Path(p) for p in args.paths[:1] if args.what == "verdicts"))
        if args.what in ("all", "figure"):
            write_headline()
    except (report.ReportError, report.CatalogError) as e:
        print(f"paper_analysis: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
