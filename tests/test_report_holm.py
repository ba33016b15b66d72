"""Verdicts after correction: the bootstrap p-value, Holm's step-down, and the families of
comparisons they are applied over (a report's own, and ``report.verdicts``'s across reports),
against hand computations and, where installed, statsmodels as an oracle."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import yaml

from tests.test_report import SEEDS, curve, make_run
from torchrl_dqbs.train import report
from torchrl_dqbs.train.report import stats, verdicts
from torchrl_dqbs.train.report.tables import difference_test, settings_versus, with_holm


def test_holm_by_hand():
    """p = .01, .04, .03, .005 (m = 4): sorted .005, .01, .03, .04 times 4, 3, 2, 1 gives
    .02, .03, .06, .04, made non-decreasing: .02, .03, .06, .06."""
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02])
    # a comparison without a p-value is not in the family: m = 2 here
    np.testing.assert_allclose(stats.holm([np.nan, 0.01, 0.02]), [np.nan, 0.02, 0.02])
    np.testing.assert_allclose(stats.holm([0.5, 0.9]), [1.0, 1.0])  # capped at 1
    assert stats.holm([]).shape == (0,)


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
            assert (lo, hi) == report.difference_ci(a, b)
            if p < 0.05:
                assert report.verdict(lo, hi) == ("better" if lo > 0 else "worse")
            if 0.01 < p < 0.7:
                moderate += 1
                lo1, hi1 = report.difference_ci(a, b, confidence=1 - 1.3 * p)
                assert lo1 > 0 or hi1 < 0
                lo2, hi2 = report.difference_ci(a, b, confidence=1 - 0.7 * p)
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


def test_report_corrects_over_its_own_comparisons(tmp_path):
    """DQBS against DQN, BackwardDQN and MultiBatchDQN: 6 comparisons in versus.csv; its Holm
    p is the statsmodels-free hand computation over exactly those 6 p-values."""
    for i, final in enumerate((100, 101, 102, 103)):
        make_run(tmp_path / f"q{i}", algo="dqbs", seed=i, smoothed=curve(final))
        make_run(tmp_path / f"b{i}", algo="backward_dqn", seed=i, smoothed=curve(final - 90))
        make_run(tmp_path / f"m{i}", algo="multibatch_dqn", seed=i, smoothed=curve(final + 1.5))
        make_run(tmp_path / f"d{i}", algo="dqn", seed=i, smoothed=curve(90 + 10 * i))
    written = report.write_report([tmp_path], tmp_path / "out", reps=50)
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


def _ablation(root):
    """DQBS at backward_steps 1 and 3, 4 seeds each: finals 10-13 and 30-33."""
    for k in (1, 3):
        for i, seed in enumerate(SEEDS):
            make_run(root / f"k{k}s{i}", backward_steps=k, seed=seed, smoothed=curve(10 * k + i))


def test_settings_versus_compares_an_ablations_settings(tmp_path):
    _ablation(tmp_path)
    table = settings_versus(report.load_runs(tmp_path))
    final = table[table["metric"] == "final"].iloc[0]
    assert (final["algo_setting"], final["baseline_setting"]) == (
        "backward_steps=1",
        "backward_steps=3",
    )
    assert final["difference"] == pytest.approx(-20.0)
    assert final["p_improvement"] == 0.0 and final["verdict"] == "worse"
    assert final["p_value"] == 0.0  # every resample's difference is below 0
    assert len(table) == 2


def test_verdicts_command_corrects_each_family(tmp_path, capsys):
    """Family "grid": a comparison sweep (2 rows) and an ablation (2 rows), Holm over 4;
    family "other": the same comparison sweep alone, Holm over its 2."""
    for i, final in enumerate((100, 101, 102, 103)):
        make_run(tmp_path / "cmp" / f"q{i}", algo="dqbs", seed=i, smoothed=curve(final))
        make_run(tmp_path / "cmp" / f"d{i}", algo="dqn", seed=i, smoothed=curve(95 + 3 * i))
    _ablation(tmp_path / "abl")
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
    assert verdicts.main([str(tmp_path / "families.yaml"), "--out", str(tmp_path / "v")]) == 0
    table = pd.read_csv(tmp_path / "v" / "verdicts.csv", keep_default_na=False)
    grid, other = table[table["family"] == "grid"], table[table["family"] == "other"]
    assert list(grid["family_size"]) == [4] * 4 and list(other["family_size"]) == [2] * 2
    assert list(grid["table"]) == ["versus", "versus", "settings", "settings"]
    assert list(grid["setting"])[2:] == ["+preset=x"] * 2
    for fam in (grid, other):
        np.testing.assert_allclose(fam["p_holm"], stats.holm(fam["p_value"]), atol=1e-4)
    md = (tmp_path / "v" / "verdicts.md").read_text()
    assert "## grid\n\nthe test's grid\n\n4 comparisons:" in md
    assert "| CartPole-v0 | random | +preset=x | DQBS backward_steps=1 (n=4) |" in md
    # bad input: one line, exit 2
    capsys.readouterr()
    (tmp_path / "bad.yaml").write_text("grid: {comparisons: [{table: nope, runs: [cmp]}]}\n")
    assert verdicts.main([str(tmp_path / "bad.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs 'table' (versus | paper_buffer | settings)" in err
    (tmp_path / "none.yaml").write_text("grid: {comparisons: [{table: versus, runs: [abl]}]}\n")
    assert verdicts.main([str(tmp_path / "none.yaml")]) == 2
    assert "no versus comparison in" in capsys.readouterr().err


def _cmp(root, dqbs, dqn, seeds):
    """DQBS and DQN runs of the given finals, one per seed."""
    for seed, q, d in zip(seeds, dqbs, dqn):
        make_run(root / f"q{seed}", algo="dqbs", seed=seed, smoothed=curve(q))
        make_run(root / f"d{seed}", algo="dqn", seed=seed, smoothed=curve(d))


def test_replication_stands_only_where_sign_and_pooled_corrected_verdict_agree(tmp_path):
    """One comparison sweep (DQBS +20 over DQN at 4 seeds, final and AUC: better), replicated
    twice: at +15 (agrees: pooled over 8 seeds +17.5, better after Holm over the family) and
    at -20 (the other sign: pooled 0). The ablation beside it has no replication."""
    orig = [100, 101, 102, 103]
    _cmp(tmp_path / "cmp", orig, [80, 81, 82, 83], SEEDS)
    _cmp(tmp_path / "agrees", orig, [85, 86, 87, 88], (10, 11, 12, 13))
    _cmp(tmp_path / "flips", [80, 81, 82, 83], orig, (10, 11, 12, 13))
    _ablation(tmp_path / "abl")
    result = {}
    for rep in ("agrees", "flips"):
        spec = {
            "grid": {
                "comparisons": [
                    {"table": "versus", "runs": ["cmp"], "replication": [rep]},
                    {"table": "settings", "runs": ["abl"]},
                ]
            }
        }
        (tmp_path / f"{rep}.yaml").write_text(yaml.safe_dump(spec))
        out = tmp_path / f"v-{rep}"
        assert verdicts.main([str(tmp_path / f"{rep}.yaml"), "--out", str(out)]) == 0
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


def test_replication_pooled_holm_is_over_the_whole_family(tmp_path):
    """Overlapping seeds (p-values between 0 and 1): the pooled rows' Holm p is over the
    pooled versus rows and the ablation's original rows (4), the replication's over its 2."""
    _cmp(tmp_path / "cmp", [100, 90, 112, 96], [91, 99, 84, 90], SEEDS)
    _cmp(tmp_path / "rep", [104, 93, 99, 110], [95, 101, 88, 97], (10, 11, 12, 13))
    _ablation(tmp_path / "abl")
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
    table = verdicts.family_verdicts(families)
    rep = verdicts.replication_verdicts(families, table).set_index(["table", "metric"])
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
