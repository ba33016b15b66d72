"""torchrl_dqbs.train.report on synthetic run directories whose statistics are known by hand.

Each run dir is written the way the trainer's contract says (``.hydra/config.yaml``,
``.hydra/overrides.yaml``, ``eval.csv`` with one row per 5 episodes, maybe ``FAILED``),
so the expected means, AUCs and listings are computed here independently of the report.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from torchrl_dqbs.train import report


@pytest.fixture(scope="module")
def comparison_sweep(tmp_path_factory, curve, make_run, run_seeds) -> Path:
    """Multirun layout <sweep>/<job>/: CartPole (200 episodes, the paper's length) dqbs x 4
    seeds (finals 10, 20, 30, 40), dqn x 1 seed, an incomplete dqbs run and a crashed one;
    Acrobot runs of 20 episodes; lr differs per env only."""
    root = tmp_path_factory.mktemp("sweep")
    job = 0
    for seed, final in zip(run_seeds, (10, 20, 30, 40)):
        make_run(root / str(job), algo="dqbs", seed=seed, episodes=200, smoothed=curve(final, 40))
        job += 1
    make_run(root / str(job), algo="dqn", seed=227, episodes=200, smoothed=curve(50, 40))
    job += 1
    make_run(root / str(job), algo="dqbs", seed=9, episodes=200, smoothed=[1000.0, 1000.0])  # short
    job += 1
    make_run(
        root / str(job),
        algo="dqbs",
        seed=10,
        episodes=200,
        eval_csv=False,
        failed="RuntimeError: CUDA out of memory\nTraceback ...",
    )
    job += 1
    make_run(
        root / str(job),
        env="acrobot",
        algo="dqbs",
        lr=5e-4,
        seed=227,
        smoothed=[-500.0, -400.0, -300.0, -200.0],
    )
    job += 1
    make_run(
        root / str(job),
        env="acrobot",
        algo="dqbs",
        buffer="prioritized",
        lr=1e-4,
        seed=227,
        smoothed=[-500.0, -400.0, -300.0, -100.0],
    )
    return root


@pytest.fixture(scope="module")
def comparison_report(comparison_sweep, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    assert report.main([str(comparison_sweep), "--out", str(out)]) == 0
    return out


def test_load_runs_one_row_per_evaluation(comparison_sweep, run_seeds):
    df = report.load_runs(comparison_sweep)
    runs = df.drop_duplicates("run_dir")
    assert len(runs) == 9
    assert len(df) == 4 * 40 + 40 + 2 + 1 + 4 + 4  # the crashed run keeps one NaN row
    assert dict(runs["status"].value_counts()) == {"complete": 7, "incomplete": 1, "failed": 1}
    assert set(runs["episodes"]) == {200, 20}  # ${env.episodes} resolved
    assert runs["buffer.alpha"].isna().sum() == 8  # only the PER run has alpha
    assert set(report.runs.EVAL_COLUMNS) <= set(df.columns)
    assert set(runs["seed"]) == {*run_seeds, 9, 10}


def test_known_means_and_ci(comparison_sweep, curve):
    df = report.load_runs(comparison_sweep)
    s = report.summarize(df)
    assert s.attrs["group_by"] == []  # lr varies only across envs: not a swept key
    row = s[(s.env == "cartpole") & (s.algo == "dqbs")].iloc[0]
    assert row.n_seeds == 4 and row.n_not_complete == 2
    assert row.final_mean == pytest.approx(25.0, abs=1e-12)  # the short run's 1000s stay out
    assert 10.0 <= row.final_ci_low <= 25.0 <= row.final_ci_high <= 40.0
    assert row.final_ci_low < row.final_ci_high
    hand_auc = np.mean([np.mean(curve(f, 40)) for f in (10, 20, 30, 40)])
    assert hand_auc == pytest.approx(12.5)  # each linear curve averages final / 2
    assert row.auc_mean == pytest.approx(hand_auc, abs=1e-12)
    assert row.auc_ci_low <= hand_auc <= row.auc_ci_high
    # the CI is stats.bootstrap_ci's of the complete seeds' finals
    assert (row.final_ci_low, row.final_ci_high) == report.bootstrap_ci([10.0, 20.0, 30.0, 40.0])
    # same CI again: the bootstrap is seeded
    again = report.summarize(df)
    assert again.loc[row.name, "final_ci_low"] == row.final_ci_low
    assert again.loc[row.name, "auc_ci_high"] == row.auc_ci_high


def test_single_seed_has_no_ci(comparison_sweep):
    s = report.summarize(report.load_runs(comparison_sweep))
    dqn = s[(s.env == "cartpole") & (s.algo == "dqn")].iloc[0]
    assert dqn.n_seeds == 1 and dqn.final_mean == 50.0
    assert math.isnan(dqn.final_ci_low) and math.isnan(dqn.final_ci_high)
    assert math.isnan(dqn.auc_ci_low) and math.isnan(dqn.auc_ci_high)
    assert report.bootstrap_ci([3.0]) == (pytest.approx(math.nan, nan_ok=True),) * 2


def test_summary_files_list_incomplete_and_failed(comparison_sweep, comparison_report):
    md = (comparison_report / "summary.md").read_text()
    assert "| CartPole-v0 | random | DQBS | 4 (+2 not complete) | 25.0 | [" in md
    assert "| CartPole-v0 | random | DQN | 1 | 50.0 | - |" in md  # n=1: CI missing
    lo, hi = report.bootstrap_ci([10.0, 20.0, 30.0, 40.0])
    head = "| env | buffer | algo | n seeds | final mean | final 95% CI | AUC mean | AUC 95% CI |"
    row = f"| CartPole-v0 | random | DQBS | 4 (+2 not complete) | 25.0 | [{lo:.1f}, {hi:.1f}] |"
    assert f"{head}\n|---|---|---|---|---|---|---|---|\n" in md and row in md
    _, bad = md.split("## Incomplete / failed runs")
    assert str((comparison_sweep / "5").resolve()) in bad
    assert "last evaluation at episode 10 of 200" in bad
    assert str((comparison_sweep / "6").resolve()) in bad
    assert "no eval.csv; FAILED: RuntimeError: CUDA out of memory" in bad
    assert "Traceback" not in bad  # only the FAILED file's first line
    import pandas as pd

    csv = pd.read_csv(comparison_report / "summary.csv")
    # DQN, DQBS, acrobot random, acrobot prioritized
    assert len(csv) == 4 and csv["n_seeds"].tolist() == [1, 4, 1, 1]
    runs = pd.read_csv(comparison_report / "runs.csv")
    assert sorted(runs["status"]) == ["complete"] * 7 + ["failed", "incomplete"]


def test_comparison_figure_written(comparison_sweep, comparison_report, is_png):
    png = comparison_report / "comparison.png"
    assert is_png(png)
    assert not list(comparison_report.glob("ablation_*.png"))  # nothing was swept
    # one panel per env x buffer; a line per group, its mean over the complete seeds
    grid = report.plot_comparison(report.load_runs(comparison_sweep))
    assert set(grid.axes_dict) == {
        (e, b) for e in ("cartpole", "acrobot") for b in ("random", "prioritized")
    }
    ax = grid.axes_dict[("cartpole", "random")]
    assert ax.get_title() == "CartPole-v0 / random replay"
    assert grid.axes_dict[("acrobot", "random")].get_xlabel() == "episode"  # the bottom row
    lines = {t.get_text(): t for t in grid.legend.get_texts()}
    assert {"DQN (n=1)", "DQBS (n=4)"} <= set(lines)
    dqbs = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 40 and ln.get_ydata()[-1] == 25.0]
    assert len(dqbs) == 1  # the mean of the finals 10, 20, 30, 40 at episode 200
    assert list(dqbs[0].get_xdata()) == list(range(5, 205, 5))
    assert not grid.axes_dict[("cartpole", "prioritized")].get_lines()  # no such run


@pytest.mark.slow
def test_ablation_sweep_detected_and_plotted(tmp_path, curve, is_png, make_run, run_seeds):
    root = tmp_path / "ablation"
    job = 0
    for k in (1, 3, 5):
        for seed in run_seeds[:2]:
            make_run(
                root / str(job),
                backward_steps=k,
                seed=seed,
                episodes=200,
                smoothed=curve(10.0 * k + seed % 2, 40),
                overrides=[f"backward_steps={k}"],
            )
            job += 1
    df = report.load_runs(root)
    assert report.swept_keys(df) == ["backward_steps"]
    s = report.summarize(df)
    assert "backward_steps" in s.columns and s["backward_steps"].tolist() == [1, 3, 5]
    assert s["n_seeds"].tolist() == [2, 2, 2]
    assert s["final_mean"].tolist() == pytest.approx([10.5, 30.5, 50.5])
    with pytest.raises(report.ReportError, match="backward_steps vary inside a cell"):
        report.versus(df, "dqbs", "dqn")  # the seeds of different settings are not one sample
    assert report.main([str(root)]) == 0  # default out: <sweep>/report
    out = root / "report"
    abl = out / "ablation_cartpole_random.png"
    assert is_png(abl)
    ax = report.plot_comparison(df[df["buffer"] == "random"]).axes_dict[("cartpole", "random")]
    labels = [t.get_text() for t in ax.figure.legends[0].get_texts()]
    assert labels == [f"DQBS backward_steps={k} (n=2)" for k in (1, 3, 5)]
    assert "| CartPole-v0 | random | DQBS | 3 | 2 |" in (out / "summary.md").read_text()
    # --group-by overrides the detection; with no key, env x buffer x algo only
    assert report.main([str(root), "--out", str(tmp_path / "o2"), "--group-by"]) == 0
    s2 = (tmp_path / "o2" / "summary.md").read_text()
    assert "| CartPole-v0 | random | DQBS | 6 |" in s2
    assert report.summarize(report.load_runs(root, keys=["gamma"]), ["gamma"]).shape[0] == 1


def test_half_written_last_line_is_dropped(tmp_path, curve, make_run):
    job = make_run(tmp_path / "run", smoothed=curve(40))
    with open(job / "eval.csv", "a") as f:
        f.write("25,2500,3")  # the trainer died mid-write
    df = report.load_runs(tmp_path)
    assert df["episode"].tolist() == [5, 10, 15, 20]
    assert (df["status"] == "complete").all()


@pytest.mark.parametrize("what", ["missing", "empty"])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, what):
    path = tmp_path / "nope" if what == "missing" else tmp_path
    assert report.main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("report: error:") and str(path) in err
    assert "Traceback" not in err


@pytest.mark.filterwarnings("ignore:.*found in sys.modules:RuntimeWarning")
def test_module_entry_point_exits_2(tmp_path, monkeypatch, capsys):
    """``python -m torchrl_dqbs.train.report`` (run in-process: a subprocess re-imports torch)."""
    import runpy
    import sys

    monkeypatch.setattr(sys, "argv", ["report", str(tmp_path / "x")])
    with pytest.raises(SystemExit) as e:
        runpy.run_module("torchrl_dqbs.train.report", run_name="__main__")
    assert e.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


# a sweep without the ablations: no pandas warning about concatenating their empty tables
@pytest.mark.slow
@pytest.mark.filterwarnings("error::FutureWarning")
def test_versus_difference_ci_and_probability_of_improvement(tmp_path, curve, make_run):
    """DQBS finals 10, 20, 30, 40 against DQN finals 5, 15, 25: difference 25 - 15 = 10; 9
    of the 12 seed pairs have DQBS above (40 > all three, 30 > 5 and 15, 20 > 5 and 15,
    10 > 5), so P(improvement) = 9 / 12; a cell without DQN is left out."""
    for i, final in enumerate((10, 20, 30, 40)):
        make_run(tmp_path / f"q{i}", algo="dqbs", seed=i, smoothed=curve(final))
    for i, final in enumerate((5, 15, 25)):
        make_run(tmp_path / f"d{i}", algo="dqn", seed=i, smoothed=curve(final))
    make_run(tmp_path / "other", env="acrobot", algo="dqbs", smoothed=curve(-100))
    vs = report.versus(report.load_runs(tmp_path), "dqbs", "dqn")
    assert list(vs["metric"]) == ["final", "auc"] and set(vs["env"]) == {"cartpole"}
    final = vs.iloc[0]
    assert final["difference"] == pytest.approx(10.0)
    assert (final["n_algo"], final["n_baseline"]) == (4, 3)
    assert final["p_improvement"] == pytest.approx(9 / 12)
    assert final["ci_low"] < 10.0 < final["ci_high"]
    # the CI of a difference is wider than either mean's own: both sides vary
    lo, hi = report.bootstrap_ci([10, 20, 30, 40])
    assert final["ci_high"] - final["ci_low"] > hi - lo
    # AUC of a linear rise over 4 evaluations is half the final
    assert vs.iloc[1]["difference"] == pytest.approx(5.0)
    written = report.write_report([tmp_path], tmp_path / "out", algo="dqbs")
    md = written["summary.md"].read_text()
    assert (
        "## DQBS against each other algorithm" in md
        and "| CartPole-v0 | random | final | DQN | 25.0 (n=4) | 15.0 (n=3) | +10.0 |" in md
    )
    assert len(written["versus.csv"].read_text().splitlines()) == 3


@pytest.mark.slow
def test_versus_table_has_each_baseline_and_a_verdict(tmp_path, curve, make_run):
    """DQBS far above BackwardDQN (better), far below MultiBatchDQN (worse), and overlapping
    DQN (not separated); rows by baseline, DQN first, final before AUC."""
    for i, final in enumerate((100, 101, 102, 103)):
        make_run(tmp_path / f"q{i}", algo="dqbs", seed=i, smoothed=curve(final))
        make_run(tmp_path / f"b{i}", algo="backward_dqn", seed=i, smoothed=curve(final - 90))
        make_run(tmp_path / f"m{i}", algo="multibatch_dqn", seed=i, smoothed=curve(final + 90))
    for i, final in enumerate((90, 100, 110, 120)):
        make_run(tmp_path / f"d{i}", algo="dqn", seed=i, smoothed=curve(final))
    written = report.write_report([tmp_path], tmp_path / "out", algo="dqbs")
    vs = pd.read_csv(written["versus.csv"])
    final = vs[vs["metric"] == "final"]
    assert list(final["baseline"]) == ["dqn", "backward_dqn", "multibatch_dqn"]
    assert list(final["verdict"]) == ["not separated", "better", "worse"]
    assert list(vs["metric"])[:2] == ["final", "auc"]
    assert report.tables.verdict(float("nan"), 1.0) == "-"
    # the CSV's difference and CI are stats.difference_test's, to 2 places
    lo, hi, p = report.difference_test([100, 101, 102, 103], [90, 100, 110, 120])
    assert (final.iloc[0]["ci_low"], final.iloc[0]["ci_high"]) == (round(lo, 2), round(hi, 2))
    assert final.iloc[0]["p_value"] == round(p, 4)


def test_difference_ci_separated_samples_excludes_zero():
    lo, hi, p = report.difference_test([100, 101, 102, 103], [0, 1, 2, 3])
    assert 97 <= lo < 100 < hi <= 103 and p == 0.0
    assert math.isnan(report.difference_test([1.0], [0.0, 1.0])[0])
    assert report.difference_test([2, 2], [1, 1]) == (1.0, 1.0, 0.0)


def test_markdown_tables_are_tabulates_pipe_tables_unpadded():
    frame = pd.DataFrame({"env": ["CartPole-v0", "a|b"], "95% CI": ["[1.0, 2.0]", "-"]})
    assert report.markdown.md_table(frame) == [
        "| env | 95% CI |",
        "|---|---|",
        "| CartPole-v0 | [1.0, 2.0] |",
        "| a\\|b | - |",
    ]
