"""Verdicts after correction: the bootstrap p-value, Holm's step-down, and the families of
comparisons they are applied over (a report's own; across reports: test_paper_analysis.py),
against hand computations and, where installed, statsmodels as an oracle."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from torchrl_dqbs.train import report
from torchrl_dqbs.train.report import stats
from torchrl_dqbs.train.report.stats import difference_test
from torchrl_dqbs.train.report.tables import settings_versus, with_holm


def test_holm_by_hand():
    """p = .01, .04, .03, .005 (m = 4): sorted .005, .01, .03, .04 times 4, 3, 2, 1 gives
    .02, .03, .06, .04, made non-decreasing: .02, .03, .06, .06."""
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    # a comparison without a p-value is not in the family: m = 2 here
    np.testing.assert_allclose(stats.holm([np.nan, 0.01, 0.02]), [np.nan, 0.02, 0.02])
    np.testing.assert_allclose(stats.holm([0.5, 0.9]), [1.0, 1.0])  # capped at 1
    assert stats.holm([]).shape == (0,)


@pytest.mark.slow
def test_holm_equals_statsmodels():
    multitest = pytest.importorskip("statsmodels.stats.multitest")
    rng = np.random.default_rng(3)
    for m in (1, 2, 7, 46):
        p = rng.uniform(0, 0.2, m) ** 2
        p[: m // 3] = p[m // 3]  # ties
        expected = multitest.multipletests(p, alpha=0.05, method="holm")[1]
        np.testing.assert_allclose(stats.holm(p), expected)


def test_bootstrap_p_value_by_hand():
    assert stats.bootstrap_p_value([-1, 1, 2, 3]) == 0.5  # 1 of 4 below 0, twice
    assert stats.bootstrap_p_value([0, 1, 1, 1]) == 0.5  # 0 counts on both sides
    assert stats.bootstrap_p_value([1, 2]) == 0.0
    assert stats.bootstrap_p_value([-1, 1]) == 1.0
    assert math.isnan(stats.bootstrap_p_value([]))


def test_difference_p_value_inverts_the_percentile_ci():
    """scipy's percentile CI of the same resamples reaches 0 at the level p: at confidence
    1 - 1.3 p it excludes 0, at 1 - 0.7 p it does not; and p < 0.05 only with a verdict."""
    rng = np.random.default_rng(0)
    moderate = 0
    for shift in (0.0, 0.3, 0.6, 0.9, 1.2, -0.8):
        for n in (4, 16):
            a, b = rng.normal(shift, 1.0, n), rng.normal(0.0, 1.0, n)
            lo, hi, p = difference_test(a, b)
            assert (lo, hi) == report.difference_test(a, b)[:2]
            if p < 0.05:
                assert report.tables.verdict(lo, hi) == ("better" if lo > 0 else "worse")
            if 0.01 < p < 0.7:
                moderate += 1
                lo1, hi1 = report.difference_test(a, b, confidence=1 - 1.3 * p)[:2]
                assert lo1 > 0 or hi1 < 0
                lo2, hi2 = report.difference_test(a, b, confidence=1 - 0.7 * p)[:2]
                assert lo2 <= 0 <= hi2
    assert moderate >= 4  # the inversion was checked, not skipped
    assert difference_test([2, 2], [1, 1]) == (1.0, 1.0, 0.0)
    assert difference_test([1, 1], [1, 1]) == (0.0, 0.0, 1.0)
    assert all(math.isnan(v) for v in difference_test([1.0], [0.0, 1.0]))


def test_with_holm_corrects_across_tables_and_keeps_only_what_survives():
    """Two tables, one family of 4: Holm over .001, .02 (table one) and .03, .5 (table two)
    gives .004, .06, .06, .5; only the first verdict survives."""
    one = pd.DataFrame({"p_value": [0.001, 0.02], "verdict": ["better", "worse"]})
    two = pd.DataFrame(
        {"p_value": [0.03, 0.5, np.nan], "verdict": ["better", "not separated", "-"]}
    )
    a, b, empty = with_holm(one, two, pd.DataFrame())
    np.testing.assert_allclose(a["p_holm"], [0.004, 0.06])
    np.testing.assert_allclose(b["p_holm"], [0.06, 0.5, np.nan])
    assert list(a["verdict_holm"]) == ["better", "not separated"]
    assert list(b["verdict_holm"]) == ["not separated", "not separated", "-"]
    assert empty.empty and "p_holm" not in one  # the inputs are not changed


@pytest.mark.slow
def test_report_corrects_over_its_own_comparisons(tmp_path, curve, make_run):
    """DQBS against DQN, BackwardDQN and MultiBatchDQN: 6 comparisons in versus.csv; its Holm
    p is the statsmodels-free hand computation over exactly those 6 p-values."""
    for i, final in enumerate((100, 101, 102, 103)):
        make_run(tmp_path / f"q{i}", algo="dqbs", seed=i, smoothed=curve(final))
        make_run(tmp_path / f"b{i}", algo="backward_dqn", seed=i, smoothed=curve(final - 90))
        make_run(tmp_path / f"m{i}", algo="multibatch_dqn", seed=i, smoothed=curve(final + 1.5))
        make_run(tmp_path / f"d{i}", algo="dqn", seed=i, smoothed=curve(90 + 10 * i))
    written = report.write_report([tmp_path], tmp_path / "out", reps=50, algo="dqbs")
    vs = pd.read_csv(written["versus.csv"])
    assert list(vs.columns[-3:]) == ["p_value", "p_holm", "verdict_holm"]
    p = vs["p_value"].to_numpy()
    order = np.argsort(p, kind="stable")
    hand = np.empty(6)
    hand[order] = np.minimum(1, np.maximum.accumulate(np.sort(p) * np.arange(6, 0, -1)))
    np.testing.assert_allclose(vs["p_holm"], hand, atol=1e-4)  # the CSV keeps 4 decimals
    survives = vs["verdict_holm"] != "not separated"
    assert (vs.loc[survives, "verdict_holm"] == vs.loc[survives, "verdict"]).all()
    assert set(vs.loc[vs["baseline"] == "backward_dqn", "verdict_holm"]) == {"better"}
    md = written["summary.md"].read_text()
    assert "Holm-Bonferroni correction over the 6 comparisons of this report" in md
    assert "| P(improvement) | verdict | p | after Holm |" in md


def test_settings_versus_compares_an_ablations_settings(tmp_path, ablation_runs):
    ablation_runs(tmp_path)
    table = settings_versus(report.load_runs(tmp_path), "dqbs")
    final = table[table["metric"] == "final"].iloc[0]
    assert (final["algo_setting"], final["baseline_setting"]) == (
        "backward_steps=1",
        "backward_steps=3",
    )
    assert final["difference"] == pytest.approx(-20.0)
    assert final["p_improvement"] == 0.0 and final["verdict"] == "worse"
    assert final["p_value"] == 0.0  # every resample's difference is below 0
    assert len(table) == 2
