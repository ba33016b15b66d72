"""torchrl_dqbs.train.report.stats (Agarwal et al. 2021's statistics through rliable) and the report
tables and figure built with them, against numbers computed by hand on tiny made-up data."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rliable")

from rliable import metrics

from torchrl_dqbs.train import report
from torchrl_dqbs.train.report import catalog, stats

REPS = 500  # enough for the checks below, cheap on 2 cores
#: 200 steps of +1 at gamma 0.999, by hand: CartPole-v0's best return, MountainCar-v0's floor
STEPS_200 = sum(0.999**t for t in range(200))


# --------------------------------------------------------------------------- estimators


def test_iqm_of_eight_known_numbers():
    """8 values, sorted -50, 1, 2, 3, 4, 5, 100, 1000: the lowest 2 and the highest 2 are
    cut, the IQM is the mean of 2, 3, 4, 5 = 3.5 (the mean, 133.125, follows the outliers)."""
    x = [100.0, 1.0, 5.0, 2.0, 1000.0, 3.0, 4.0, -50.0]
    assert stats.iqm(x) == pytest.approx((2 + 3 + 4 + 5) / 4)
    assert stats.iqm(np.reshape(x, (4, 2))) == pytest.approx(3.5)  # over runs and tasks
    assert stats.iqm([1.0, 2.0, 3.0, 10.0]) == pytest.approx(2.5)  # 4 seeds: middle 2
    assert stats.iqm([7.0]) == 7.0
    assert stats.mean(x) == pytest.approx(sum(x) / 8)


def test_iqm_and_optimality_gap_equal_rliable():
    rng = np.random.default_rng(1)
    for shape in [(4, 1), (5, 3), (7, 2), (10, 1), (3, 3)]:
        m = rng.normal(size=shape).round(1)  # rounded: ties too
        assert stats.iqm(m) == pytest.approx(float(metrics.aggregate_iqm(m)), abs=1e-12)
        assert stats.optimality_gap(m) == pytest.approx(
            float(metrics.aggregate_optimality_gap(m)), abs=1e-12
        )
        assert stats.mean(m) == pytest.approx(float(metrics.aggregate_mean(m)), abs=1e-12)
    # optimality gap by hand: shortfalls below 1 of 0.5, 1.2, 0.9, -0.1 are 0.5, 0, 0.1, 1.1
    assert stats.optimality_gap([0.5, 1.2, 0.9, -0.1]) == pytest.approx(1.7 / 4)


def test_probability_of_improvement_by_hand():
    """X = 1, 3, 5; Y = 2, 3, 4. Pairs with x > y: (3, 2), (5, 2), (5, 3), (5, 4) = 4; ties:
    (3, 3) = 1. P = (4 + 0.5) / 9 = 0.5; with X = 3, 4, 6: > pairs (3,2), (4,2), (4,3), (6,*)
    = 6, ties (3,3), (4,4) = 2: (6 + 1) / 9."""
    assert stats.probability_of_improvement([1, 3, 5], [2, 3, 4]) == pytest.approx(4.5 / 9)
    assert stats.probability_of_improvement([3, 4, 6], [2, 3, 4]) == pytest.approx(7 / 9)
    assert stats.probability_of_improvement([10, 20], [1, 2, 3]) == 1.0
    assert stats.probability_of_improvement([1, 2, 3], [10, 20]) == 0.0
    assert stats.probability_of_improvement([2, 2], [2, 2, 2]) == 0.5
    # two tasks: averaged over tasks, 1 on the first, 0.5 on the second
    x, y = np.array([[5, 1], [6, 2]]), np.array([[1, 1], [2, 2]])
    assert stats.probability_of_improvement(x, y) == pytest.approx(0.75)
    # the same numbers as rliable's (Mann-Whitney U per task), ties and unequal sizes included
    rng = np.random.default_rng(2)
    for nx, ny, tasks in [(4, 4, 1), (3, 5, 2), (6, 2, 3)]:
        a = rng.integers(0, 4, (nx, tasks)).astype(float)
        b = rng.integers(0, 4, (ny, tasks)).astype(float)
        assert stats.probability_of_improvement(a, b) == pytest.approx(
            float(metrics.probability_of_improvement(a, b)), abs=1e-12
        )


def test_probability_of_improvement_ci():
    p, lo, hi = stats.probability_of_improvement_ci([3, 4, 6, 7], [2, 3, 4, 5], reps=REPS)
    # by hand: > pairs 3>2, 4>2, 4>3, 6>all 4, 7>all 4 = 11; ties 3=3, 4=4 = 2 -> 12/16
    assert p == pytest.approx(12 / 16)
    assert 0.0 <= lo <= p <= hi <= 1.0 and lo < hi
    again = stats.probability_of_improvement_ci([3, 4, 6, 7], [2, 3, 4, 5], reps=REPS)
    assert again == (p, lo, hi)  # seeded
    assert stats.probability_of_improvement_ci([10, 11], [1, 2], reps=REPS) == (1.0, 1.0, 1.0)
    p1, lo1, hi1 = stats.probability_of_improvement_ci([3.0], [1.0, 2.0])
    assert p1 == 1.0 and math.isnan(lo1) and math.isnan(hi1)


def test_bootstrap_ci_contains_the_estimate_and_shrinks_with_more_seeds():
    rng = np.random.default_rng(3)
    few, many = rng.normal(10, 2, 4), rng.normal(10, 2, 64)
    widths = {}
    for name, x in (("few", few), ("many", many)):
        est = stats.interval_estimates(x, reps=REPS)
        for stat, (point, lo, hi) in est.items():
            assert lo <= point <= hi, (name, stat)
        assert est["mean"][0] == pytest.approx(x.mean())
        assert est["iqm"][0] == pytest.approx(stats.iqm(x))
        widths[name] = {k: v[2] - v[1] for k, v in est.items()}
    assert widths["many"]["mean"] < widths["few"]["mean"] / 2
    assert widths["many"]["iqm"] < widths["few"]["iqm"] / 2
    # seeded, and NumPy's global generator is left as it was
    state = np.random.get_state()[1].copy()
    assert stats.interval_estimates(few, reps=REPS) == stats.interval_estimates(few, reps=REPS)
    assert (np.random.get_state()[1] == state).all()
    one = stats.interval_estimates([5.0])
    assert one["mean"][0] == 5.0 and math.isnan(one["mean"][1]) and math.isnan(one["iqm"][2])
    assert stats.interval_estimates([2.0, 2.0, 2.0])["iqm"] == (2.0, 2.0, 2.0)


def test_stratified_bootstrap_resamples_within_tasks():
    """Task 0's runs are 0, 1, 2, 3, task 1's all 100: a stratified resample keeps four 100s,
    so the mean stays within (0 + 100) / 2 .. (3 + 100) / 2; resampling the 8 values
    together would reach far outside."""
    m = np.column_stack([[0.0, 1.0, 2.0, 3.0], np.full(4, 100.0)])
    point, lo, hi = stats.interval_estimates(m, {"mean": stats.mean}, reps=REPS)["mean"]
    assert point == pytest.approx(50.75)
    assert 50.0 <= lo < point < hi <= 51.5


def test_performance_profile():
    taus = np.array([-0.5, 0.0, 0.25, 0.5, 0.75, 1.0])
    scores = np.array([0.1, 0.3, 0.6, 0.9])  # fraction above each tau: 1, 1, .75, .5, .25, 0
    prof, ci = stats.performance_profile({"a": scores, "one": np.array([0.5])}, taus, reps=REPS)
    assert prof["a"] == pytest.approx([1, 1, 0.75, 0.5, 0.25, 0])
    assert ci["a"].shape == (2, taus.size)
    assert (ci["a"][0] <= prof["a"] + 1e-12).all() and (prof["a"] <= ci["a"][1] + 1e-12).all()
    assert prof["one"] == pytest.approx([1, 1, 1, 0, 0, 0]) and np.isnan(ci["one"]).all()
    # rliable's own score distribution gives the same profile
    from rliable import library as rly

    assert prof["a"] == pytest.approx(rly.score_distributions(scores[:, None], taus))


def test_normalization_arithmetic():
    # (R - random) / (best - random): random 20, best 180 -> 100 is 0.5, 20 is 0, 180 is 1
    assert stats.normalize([20.0, 100.0, 180.0, 0.0], 20.0, 180.0) == pytest.approx(
        [0.0, 0.5, 1.0, -0.125]
    )
    # negative returns (Acrobot-like): random -400, best -100; -250 is halfway
    assert stats.normalize(-250.0, -400.0, -100.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="not above"):
        stats.normalize([1.0], -181.35, -181.35)


def test_random_policy_returns_follow_the_eval_protocol():
    """A few CartPole episodes: deterministic for a seed, whole numbers of discounted +1 steps,
    and the first one replayed by hand: the trainer's evaluation env of run seed 227 seeds
    its episode 0 with 227 + 1_000_000; actions from the action space seeded with 227."""
    import importlib.util
    import warnings

    import gymnasium as gym

    path = Path(__file__).parents[1] / "scripts" / "random_policy_returns.py"
    spec = importlib.util.spec_from_file_location("random_policy_returns", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    r = script.random_policy_returns("CartPole-v0", episodes=3, seed=227)
    assert r.shape == (3,)
    assert (r >= 1.0).all() and (r <= STEPS_200 + 1e-9).all()
    assert (script.random_policy_returns("CartPole-v0", episodes=3, seed=227) == r).all()
    steps = [np.log(1 - v * (1 - 0.999)) / np.log(0.999) for v in r]
    assert steps == pytest.approx(np.round(steps), abs=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("CartPole-v0")
    env.reset(seed=227 + 1_000_000)
    env.action_space.seed(227)
    total, t, done = 0.0, 0, False
    while not done:
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        total += 0.999**t * reward
        t, done = t + 1, terminated or truncated
    assert r[0] == pytest.approx(total, abs=1e-9)


# --------------------------------------------------------------------------- the report


@pytest.fixture(scope="module")
def two_env_sweep(tmp_path_factory, curve, make_run, run_seeds):
    """CartPole and Acrobot, DQBS and DQN with random replay, 4 seeds each, and DQBS with
    prioritized replay on CartPole only with 3 seeds. Finals (CartPole): DQBS 170, 175, 180,
    181; DQN 150, 160, 170, 176; Acrobot: DQBS -100, -110, -120, -130; DQN -120, -200, -300,
    -400 (its best, -100, is the Acrobot normalization's best)."""
    root = tmp_path_factory.mktemp("two_env")
    finals = {
        ("cartpole", "dqbs"): (170, 175, 180, 181),
        ("cartpole", "dqn"): (150, 160, 170, 176),
        ("acrobot", "dqbs"): (-100, -110, -120, -130),
        ("acrobot", "dqn"): (-120, -200, -300, -400),
    }
    job = 0
    for (env, algo), fs in finals.items():
        for seed, f in zip(run_seeds, fs):
            make_run(root / str(job), env=env, algo=algo, seed=seed, smoothed=curve(f))
            job += 1
    for seed, f in zip(run_seeds[:3], (178, 179, 181)):
        make_run(root / str(job), algo="dqbs", buffer="prioritized", seed=seed, smoothed=curve(f))
        job += 1
    return root, finals


def test_cell_statistics_and_improvement_tables(two_env_sweep):
    root, _finals = two_env_sweep
    df = report.load_runs(root)
    cells = report.cell_statistics(df, reps=REPS)
    row = cells[
        (cells.env == "cartpole")
        & (cells.algo == "dqn")
        & (cells.metric == "final")
        & (cells.buffer == "random")
    ].iloc[0]
    assert row.n_seeds == 4 and row["mean"] == pytest.approx(164.0)
    assert row["iqm"] == pytest.approx((160 + 170) / 2)
    assert row.iqm_ci_low <= row["iqm"] <= row.iqm_ci_high
    auc = cells[(cells.env == "acrobot") & (cells.algo == "dqbs") & (cells.metric == "auc")].iloc[0]
    assert auc["mean"] == pytest.approx(-115 / 2)  # a linear rise from 0: AUC = final / 2
    poi = report.improvement(df, "dqbs", reps=REPS)
    assert set(poi.baseline) == {"dqn"}  # the prioritized cell has no other group
    f = poi[(poi.env == "cartpole") & (poi.metric == "final")].iloc[0]
    # DQBS 170, 175, 180, 181 vs DQN 150, 160, 170, 176: 170 is above 2 and ties 1 (2.5),
    # 175 above 3, 180 and 181 above all 4: (2.5 + 3 + 4 + 4) / 16
    assert f.p_improvement == pytest.approx(13.5 / 16)
    assert f.ci_low <= f.p_improvement <= f.ci_high
    a = poi[(poi.env == "acrobot") & (poi.metric == "final")].iloc[0]
    # DQBS -100, -110, -120, -130 vs DQN -120, -200, -300, -400: -100 and -110 above all 4,
    # -120 above 3 and tied with one, -130 above 3: (4 + 4 + 3.5 + 3) / 16
    assert a.p_improvement == pytest.approx(14.5 / 16)


def test_normalized_aggregates(two_env_sweep):
    root, finals = two_env_sweep
    df = report.load_runs(root)
    norm = report.normalization(df).set_index("env")
    assert norm.loc["cartpole", "best"] == pytest.approx(STEPS_200)
    assert norm.loc["acrobot", "best"] == -100.0  # the best final in the data
    assert "observed" in norm.loc["acrobot", "best_source"]
    assert (
        report.normalization(df, {"acrobot": -60.0}).set_index("env").loc["acrobot", "best"] == -60
    )
    runs = report.tables.normalized_runs(df)
    r_cp, r_ac = (catalog.envs()[e].random_return[0] for e in ("cartpole", "acrobot"))
    hand = {
        ("cartpole", a): [(f - r_cp) / (STEPS_200 - r_cp) for f in fs]
        for (e, a), fs in finals.items()
        if e == "cartpole"
    }
    hand.update(
        {
            ("acrobot", a): [(f - r_ac) / (-100 - r_ac) for f in fs]
            for (e, a), fs in finals.items()
            if e == "acrobot"
        }
    )
    got = runs[runs.buffer == "random"].groupby(["env", "algo"])["final_norm"].apply(sorted)
    for key, vals in hand.items():
        assert got[key] == pytest.approx(sorted(vals))
    agg = report.aggregate(df, reps=REPS)
    dqn = agg[(agg.buffer == "random") & (agg.algo == "dqn") & (agg.metric == "final")].iloc[0]
    allv = hand[("cartpole", "dqn")] + hand[("acrobot", "dqn")]
    assert dqn["mean"] == pytest.approx(np.mean(allv))
    assert dqn["iqm"] == pytest.approx(np.mean(sorted(allv)[2:6]))  # 8 runs: middle 4
    assert dqn["optimality_gap"] == pytest.approx(np.mean([1 - min(v, 1) for v in allv]))
    assert dqn.n_envs == 2 and dqn.n_runs == 4
    for s in ("mean", "iqm", "optimality_gap"):
        assert dqn[f"{s}_ci_low"] <= dqn[s] <= dqn[f"{s}_ci_high"]
    per = agg[(agg.buffer == "prioritized") & (agg.metric == "final")].iloc[0]
    assert per.envs == "cartpole" and per.n_runs == 3
    avg = report.aggregate_improvement(df, "dqbs", reps=REPS)
    f = avg[(avg.buffer == "random") & (avg.metric == "final")].iloc[0]
    assert f.p_improvement == pytest.approx((13.5 / 16 + 14.5 / 16) / 2)  # the envs' mean


@pytest.mark.slow
def test_report_writes_the_new_tables_and_figure(two_env_sweep, tmp_path, is_png):
    root, _ = two_env_sweep
    out = tmp_path / "out"
    assert report.main([str(root), "--out", str(out), "--reps", str(REPS)]) == 0
    for name in (
        "summary.md",
        "summary.csv",
        "versus.csv",
        "runs.csv",
        "comparison.png",
        "cell_stats.csv",
        "improvement.csv",
        "aggregate.md",
        "aggregate.csv",
        "aggregate_improvement.csv",
        "normalization.csv",
        "performance_profile.png",
    ):
        assert (out / name).is_file(), name
    png = out / "performance_profile.png"
    assert is_png(png)
    # a panel per buffer x metric; a line per group: its profile over the runs of both envs
    fig = report.plot_performance_profile(report.load_runs(root), reps=REPS)
    axes = fig.axes
    assert [ax.get_title() for ax in axes] == [
        "random replay: final", "prioritized replay: final", "random replay: AUC", "prioritized replay: AUC"
    ]  # fmt: skip
    labels = [ln.get_label() for ln in axes[0].get_lines()]
    assert labels == ["DQN (n=8)", "DQBS (n=8)"]
    dqbs = axes[0].get_lines()[1]
    assert dqbs.get_ydata()[0] == 1.0 and dqbs.get_ydata()[-1] == 0.0  # tau from <= 0 to >= 1
    md = (out / "summary.md").read_text()
    assert "## Mean and IQM per cell" in md and "## Probability of improvement" in md
    assert "| CartPole-v0 | random | DQN | 4 | 164.0 | [" in md
    assert "| CartPole-v0 | random | DQBS (n=4) | DQN (n=4) | 0.84 | [" in md
    # the new sections come before the list of bad runs (tests split summary.md there)
    assert md.index("## Probability of improvement") < md.index("## Incomplete / failed runs")
    agg = (out / "aggregate.md").read_text()
    assert "MEASURED" in agg and "best final return observed" in agg
    assert "| Acrobot-v1 | -392.49 [" in agg
    assert "| random | DQN | final | CartPole-v0, Acrobot-v1 | 4 |" in agg
    assert "| prioritized | DQBS | final | CartPole-v0 | 3 |" in agg
    csv = pd.read_csv(out / "cell_stats.csv")
    assert list(csv.columns[-6:]) == [
        "mean",
        "mean_ci_low",
        "mean_ci_high",
        "iqm",
        "iqm_ci_low",
        "iqm_ci_high",
    ]
    assert len(csv) == 5 * 2  # 5 groups x (final, AUC)
    assert len(pd.read_csv(out / "improvement.csv")) == 2 * 2  # 2 cells x 2 metrics
    # --best replaces the data's best; a bad --best is one line, exit 2
    assert (
        report.main(
            [str(root), "--out", str(tmp_path / "o2"), "--reps", "50", "--best", "acrobot=-60"]
        )
        == 0
    )
    assert (
        "| Acrobot-v1 | -392.49 [-393.47, -391.20], n=100 | -60.00 | given (--best) |"
        in (tmp_path / "o2" / "aggregate.md").read_text()
    )
    assert report.main([str(root), "--out", str(tmp_path / "o3"), "--best", "acrobot"]) == 2


@pytest.mark.slow
def test_ablation_improvement_pairs_settings_once(tmp_path, curve, make_run, run_seeds):
    """DQBS at backward_steps 1, 3, 5 and one DQN group: P(DQBS k > DQN) per k, and each
    pair of DQBS settings once (k=1 vs 3, 1 vs 5, 3 vs 5)."""
    job = 0
    for k in (1, 3, 5):
        for seed in run_seeds[:2]:
            make_run(
                tmp_path / "runs" / str(job),
                backward_steps=k,
                seed=seed,
                smoothed=curve(10.0 * k + seed % 2),
            )
            job += 1
    for seed in run_seeds[:2]:
        make_run(
            tmp_path / "runs" / str(job),
            algo="dqn",
            backward_steps=3,
            seed=seed,
            smoothed=curve(25.0 + seed % 2),
        )
        job += 1
    df = report.load_runs(tmp_path / "runs")
    poi = report.improvement(df, "dqbs", reps=50)
    fin = poi[poi.metric == "final"]
    pairs = list(zip(fin.algo_setting, fin.baseline, fin.baseline_setting))
    assert pairs == [
        ("backward_steps=1", "dqn", "backward_steps=3"),
        ("backward_steps=1", "dqbs", "backward_steps=3"),
        ("backward_steps=1", "dqbs", "backward_steps=5"),
        ("backward_steps=3", "dqn", "backward_steps=3"),
        ("backward_steps=3", "dqbs", "backward_steps=5"),
        ("backward_steps=5", "dqn", "backward_steps=3"),
    ]
    assert fin.p_improvement.tolist() == [0.0, 0.0, 0.0, 1.0, 0.0, 1.0]
    written = report.write_report([tmp_path / "runs"], tmp_path / "out", reps=50, algo="dqbs")
    assert "performance_profile.png" in written
    md = written["summary.md"].read_text()
    assert (
        "| CartPole-v0 | random | DQBS backward_steps=5 (n=2) | DQN backward_steps=3 (n=2) | 1.00 |"
        in md
    )
