"""results/paper_analysis.py: the paper's material on top of the report (Figure 2's values,
the paper code's buffer against standard PER), the verdict families with their replication, and
the committed report folders it rebuilds."""

from __future__ import annotations

import filecmp
import importlib.util
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from torchrl_dqbs.train import report
from torchrl_dqbs.train.report import stats

ROOT = Path(__file__).parents[1]


@pytest.fixture(scope="module")
def paper():
    spec = importlib.util.spec_from_file_location(
        "paper_analysis", ROOT / "results" / "paper_analysis.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_figure2_values_only_at_the_papers_settings(
    paper, tmp_path, ablation_runs, curve, make_run, run_seeds
):
    """The paper's value where the runs trained its length in an unsplit cell; the paper's
    prioritized panel (made with its own buffer) is paper_prioritized's too."""
    for i, seed in enumerate(run_seeds):
        make_run(
            tmp_path / "c" / f"q{i}", algo="dqbs", seed=seed, episodes=200, smoothed=curve(170, 40)
        )
        make_run(
            tmp_path / "c" / f"p{i}",
            env="acrobot",
            algo="dqn",
            buffer="paper_prioritized",
            seed=seed,
            episodes=200,
            smoothed=curve(-200, 40),
        )
        make_run(
            tmp_path / "c" / f"a{i}", env="acrobot", algo="dqbs", seed=seed, smoothed=curve(-100)
        )  # 20 episodes
    written = paper.write_report(str(tmp_path / "out"), [str(tmp_path / "c")])
    summary = pd.read_csv(Path(written) / "summary.csv").set_index(["env", "buffer", "algo"])[
        "paper_final"
    ]
    assert summary[("cartpole", "random", "dqbs")] == 180.0
    assert summary[("acrobot", "paper_prioritized", "dqn")] == -290.0
    assert math.isnan(summary[("acrobot", "random", "dqbs")])  # not the paper's 200 episodes
    md = (Path(written) / "summary.md").read_text()
    assert "| paper final (approx.) |" in md and "| ~180 |" in md and "Paper = its Figure 2" in md
    ablation_runs(tmp_path / "abl")  # the paper's length, but a cell the ablation splits
    df = report.load_runs(tmp_path / "abl")
    s = report.summarize(df)
    assert all(math.isnan(v) for v in paper.figure2_values(s, report.run_table(df)))


def test_verdicts_command_corrects_each_family(
    paper, tmp_path, capsys, ablation_runs, curve, make_run
):
    """Family "grid": a comparison sweep (2 rows) and an ablation (2 rows), Holm over 4;
    family "other": the same comparison sweep alone, Holm over its 2."""
    for i, final in enumerate((100, 101, 102, 103)):
        make_run(tmp_path / "cmp" / f"q{i}", algo="dqbs", seed=i, smoothed=curve(final))
        make_run(tmp_path / "cmp" / f"d{i}", algo="dqn", seed=i, smoothed=curve(95 + 3 * i))
    ablation_runs(tmp_path / "abl")
    spec = {
        "grid": {
            "about": "the test's grid",
            "comparisons": [
                {"table": "versus", "runs": ["cmp"]},
                {"table": "settings", "runs": ["abl"], "setting": "+preset=x"},
            ],
        },
        "other": {"comparisons": [{"table": "versus", "runs": ["cmp"]}]},
    }
    (tmp_path / "families.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    assert paper.main(["verdicts", str(tmp_path / "families.yaml")]) == 0
    table = pd.read_csv(tmp_path / "verdicts.csv", keep_default_na=False)
    grid, other = table[table["family"] == "grid"], table[table["family"] == "other"]
    assert list(grid["family_size"]) == [4] * 4 and list(other["family_size"]) == [2] * 2
    assert list(grid["table"]) == ["versus", "versus", "settings", "settings"]
    assert list(grid["setting"])[2:] == ["+preset=x"] * 2
    for fam in (grid, other):
        np.testing.assert_allclose(fam["p_holm"], stats.holm(fam["p_value"]), atol=1e-4)
    md = (tmp_path / "verdicts.md").read_text()
    assert "## grid\n\nthe test's grid\n\n4 comparisons:" in md
    assert "| CartPole-v0 | random | +preset=x | DQBS backward_steps=1 (n=4) |" in md
    # bad input: one line, exit 2
    capsys.readouterr()
    (tmp_path / "bad.yaml").write_text("grid: {comparisons: [{table: nope, runs: [cmp]}]}\n")
    assert paper.main(["verdicts", str(tmp_path / "bad.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs 'table' (versus | paper_buffer | settings)" in err
    (tmp_path / "none.yaml").write_text("grid: {comparisons: [{table: versus, runs: [abl]}]}\n")
    assert paper.main(["verdicts", str(tmp_path / "none.yaml")]) == 2
    assert "no versus comparison in" in capsys.readouterr().err


@pytest.fixture
def cmp_runs(make_run, curve):
    """``cmp_runs(root, dqbs, dqn, seeds)``: DQBS and DQN runs of the given finals, one per
    seed."""

    def make(root, dqbs, dqn, seeds):
        for seed, q, d in zip(seeds, dqbs, dqn):
            make_run(root / f"q{seed}", algo="dqbs", seed=seed, smoothed=curve(q))
            make_run(root / f"d{seed}", algo="dqn", seed=seed, smoothed=curve(d))

    return make


def test_replication_stands_only_where_sign_and_pooled_corrected_verdict_agree(
    paper, tmp_path, ablation_runs, cmp_runs, run_seeds
):
    """One comparison sweep (DQBS +20 over DQN at 4 seeds, final and AUC: better), replicated
    twice: at +15 (agrees: pooled over 8 seeds +17.5, better after Holm over the family) and
    at -20 (the other sign: pooled 0). The ablation beside it has no replication."""
    orig = [100, 101, 102, 103]
    cmp_runs(tmp_path / "cmp", orig, [80, 81, 82, 83], run_seeds)
    cmp_runs(tmp_path / "agrees", orig, [85, 86, 87, 88], (10, 11, 12, 13))
    cmp_runs(tmp_path / "flips", [80, 81, 82, 83], orig, (10, 11, 12, 13))
    ablation_runs(tmp_path / "abl")
    result = {}
    for rep in ("agrees", "flips"):
        spec = {
            "grid": {
                "comparisons": [
                    {"table": "versus", "runs": ["../cmp"], "replication": [f"../{rep}"]},
                    {"table": "settings", "runs": ["../abl"]},
                ]
            }
        }
        out = tmp_path / f"v-{rep}"
        out.mkdir()
        (out / "families.yaml").write_text(yaml.safe_dump(spec))
        assert paper.main(["verdicts", str(out / "families.yaml")]) == 0
        result[rep] = pd.read_csv(out / "replication.csv")
        md = (out / "verdicts.md").read_text()
        assert "### grid: replicated on fresh seeds" in md
        original = pd.read_csv(out / "verdicts.csv")  # unchanged by the replication
        assert list(original["n_algo"]) == [4] * 4
    agrees, flips = result["agrees"], result["flips"]
    # every better / worse of the family is listed: 2 replicated, 1 of the ablation's not
    final = agrees[(agrees["table"] == "versus") & (agrees["metric"] == "final")].iloc[0]
    assert final["verdict"] == "better" and final["difference_replication"] == 15.0
    assert (final["n_algo_pooled"], final["n_baseline_pooled"]) == (8, 8)
    assert final["difference_pooled"] == 17.5  # (101.5 + 101.5) / 2 - (81.5 + 86.5) / 2
    assert final["verdict_holm_pooled"] == "better" and final["stands"] == "yes"
    assert set(agrees.loc[agrees["table"] == "versus", "stands"]) == {"yes"}
    assert set(agrees.loc[agrees["table"] == "settings", "stands"]) == {"not replicated"}
    # the pooled family: the pooled versus rows and the ablation's original rows, Holm over 4
    settings = agrees[agrees["table"] == "settings"]
    assert settings["p_holm_pooled"].notna().all()
    flipped = flips[flips["table"] == "versus"]
    assert (flipped["difference_replication"] < 0).all()
    assert (flipped["difference_pooled"] == 0).all()
    assert set(flipped["stands"]) == {"no"}
    assert set(flipped["verdict_holm_pooled"]) == {"not separated"}


def test_replication_pooled_holm_is_over_the_whole_family(
    paper, tmp_path, ablation_runs, cmp_runs, run_seeds
):
    """Overlapping seeds (p-values between 0 and 1): the pooled rows' Holm p is over the
    pooled versus rows and the ablation's original rows (4), the replication's over its 2."""
    cmp_runs(tmp_path / "cmp", [100, 90, 112, 96], [91, 99, 84, 90], run_seeds)
    cmp_runs(tmp_path / "rep", [104, 93, 99, 110], [95, 101, 88, 97], (10, 11, 12, 13))
    ablation_runs(tmp_path / "abl")
    entry = {"setting": "", "about": ""}
    families = {
        "grid": {
            "about": "",
            "comparisons": [
                {
                    **entry,
                    "table": "versus",
                    "runs": [str(tmp_path / "cmp")],
                    "replication": [str(tmp_path / "rep")],
                },
                {**entry, "table": "settings", "runs": [str(tmp_path / "abl")], "replication": []},
            ],
        }
    }
    table = paper.family_verdicts(families)
    rep = paper.replication_verdicts(families, table).set_index(["table", "metric"])
    pooled = report.versus(report.load_runs([tmp_path / "cmp", tmp_path / "rep"]), "dqbs", "dqn")
    ablation = table[table["table"] == "settings"]
    p = list(pooled["p_value"]) + list(ablation["p_value"])
    assert 0 < min(p[:2]) and max(p[:2]) < 1  # not a degenerate family
    expected = stats.holm(p)
    for i, metric in enumerate(pooled["metric"]):
        assert rep.loc[("versus", metric), "p_holm_pooled"] == pytest.approx(expected[i])
    for i, metric in enumerate(ablation["metric"]):
        assert rep.loc[("settings", metric), "p_holm_pooled"] == pytest.approx(expected[2 + i])
    alone = report.versus(report.load_runs([tmp_path / "rep"]), "dqbs", "dqn")
    for metric, q in zip(alone["metric"], stats.holm(alone["p_value"])):
        assert rep.loc[("versus", metric), "p_holm_replication"] == pytest.approx(q)


@pytest.mark.slow
def test_paper_buffer_table_compares_each_algorithm_across_buffers(
    paper, tmp_path, curve, make_run
):
    """DQN with the paper's buffer (finals 0, 10, 20, 30) against DQN with standard PER
    (100, 110, 120, 130): -100, every seed pair below, worse; DQBS alike but overlapping."""
    for i in range(4):
        make_run(
            tmp_path / f"dp{i}",
            algo="dqn",
            buffer="paper_prioritized",
            seed=i,
            smoothed=curve(10 * i),
        )
        make_run(
            tmp_path / f"ds{i}",
            algo="dqn",
            buffer="prioritized",
            seed=i,
            smoothed=curve(100 + 10 * i),
        )
        make_run(
            tmp_path / f"qp{i}",
            algo="dqbs",
            buffer="paper_prioritized",
            seed=i,
            smoothed=curve(50 + 10 * i),
        )
        make_run(
            tmp_path / f"qs{i}",
            algo="dqbs",
            buffer="prioritized",
            seed=i,
            smoothed=curve(45 + 10 * i),
        )
    written = report.write_report(
        [tmp_path], tmp_path / "out", algo="dqbs", comparisons=paper.comparisons
    )
    table = pd.read_csv(written["paper_buffer.csv"])
    final = table[table["metric"] == "final"]
    assert list(final["buffer"]) == ["dqn", "dqbs"]  # the column holds the algorithm
    assert set(final["algo"]) == {"paper_prioritized"} and set(final["baseline"]) == {"prioritized"}
    assert list(final["difference"]) == pytest.approx([-100.0, 5.0])
    assert list(final["p_improvement"]) == pytest.approx([0.0, 10 / 16], abs=0.01)  # 2 places
    assert list(final["verdict"]) == ["worse", "not separated"]
    md = written["summary.md"].read_text()
    assert "| CartPole-v0 | DQN | final | 15.0 (n=4) | 115.0 (n=4) | -100.0 |" in md
    # the paper's prioritized panel, made with its own buffer, is the reference of both
    for i in range(2):
        make_run(
            tmp_path / "a" / f"{i}",
            env="acrobot",
            algo="dqn",
            buffer="paper_prioritized",
            seed=i,
            episodes=200,
            smoothed=curve(-200),
        )
        make_run(
            tmp_path / "a" / f"s{i}",
            env="acrobot",
            algo="dqn",
            buffer="prioritized",
            seed=i,
            episodes=200,
            smoothed=curve(-200),
        )
    df = report.load_runs(tmp_path / "a")
    assert paper.figure2_values(report.summarize(df), report.run_table(df)) == [-290.0, -290.0]
    # without both buffers there is no such table
    for i in range(4):
        make_run(tmp_path / "q" / f"{i}", algo="dqbs", seed=i, smoothed=curve(i))
    assert "paper_buffer.csv" not in report.write_report(
        [tmp_path / "q"], tmp_path / "o2", algo="dqbs", comparisons=paper.comparisons
    )
    with pytest.raises(ValueError, match="between='env' is invalid"):
        report.versus(report.load_runs(tmp_path / "q"), "dqbs", "dqn", between="env")


@pytest.mark.slow
def test_a_committed_report_folder_rebuilds_byte_for_byte(paper, tmp_path, monkeypatch):
    """results/comparison/cartpole from its committed runs: every table the same bytes (the
    figures are PNGs of this matplotlib)."""
    monkeypatch.chdir(ROOT)  # the reports name their sources as given, relative to the root
    out = tmp_path / "cartpole"
    paper.write_report(str(out), ["results/comparison/cartpole/runs"])
    committed = ROOT / "results" / "comparison" / "cartpole"
    tables = sorted(p.name for p in out.iterdir() if p.suffix in (".md", ".csv"))
    assert tables == sorted(p.name for p in committed.iterdir() if p.suffix in (".md", ".csv"))
    _, differ, missing = filecmp.cmpfiles(out, committed, tables, shallow=False)
    assert differ == [] and missing == []
