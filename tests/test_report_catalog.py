"""torchrl_dqbs.train.report.catalog: the env and algorithm facts in conf/, one source for the trainer
(through its composed Hydra config) and for the report and stats (by config name)."""

from __future__ import annotations

import shutil

import pytest
from hydra import compose, initialize_config_dir

from torchrl_dqbs.train import report
from torchrl_dqbs.train.report import catalog

STEPS_200 = sum(0.999**t for t in range(200))  # by hand


@pytest.fixture
def conf_copy(tmp_path, monkeypatch):
    """A copy of the repository's conf/ that the catalog reads instead (caches cleared)."""
    conf = tmp_path / "conf"
    shutil.copytree(catalog.CONF_DIR, conf)
    monkeypatch.setattr(catalog, "CONF_DIR", conf)
    for f in (catalog.envs, catalog.algos, catalog.eval_seed_offset):
        f.cache_clear()
    yield conf
    for f in (catalog.envs, catalog.algos, catalog.eval_seed_offset):
        f.cache_clear()


def test_the_trainer_and_the_catalog_read_the_same_facts():
    from torchrl_dqbs.train import schema  # noqa: F401 - registers the schema config.yaml names

    with initialize_config_dir(config_dir=str(catalog.CONF_DIR), version_base=None):
        for name, env in catalog.envs().items():
            cfg = compose("config", overrides=[f"env={name}"])
            assert (cfg.env.name, cfg.env.id, cfg.env.episodes) == (name, env.id, env.episodes)
        assert cfg.eval.seed_offset == catalog.eval_seed_offset() == 1_000_000
        for name, algo in catalog.algos().items():
            cfg = compose("config", overrides=[f"algo={name}"])
            assert (cfg.algo.label, cfg.algo.colour) == (algo.label, algo.colour)
    assert set(catalog.envs()) == {
        "cartpole",
        "acrobot",
        "mountaincar",
        "cartpole_v1",
        "lunarlander",
        "minatar_breakout",
        "minatar_space_invaders",
    }


def test_the_measured_and_exact_returns():
    envs = catalog.envs()
    assert envs["cartpole"].best_return == pytest.approx(STEPS_200, rel=1e-15)
    assert envs["mountaincar"].random_return[:3] == pytest.approx((-STEPS_200,) * 3, rel=1e-15)
    for name, env in envs.items():
        mean, lo, hi, n = env.random_return
        assert lo <= mean <= hi and n == 100, name
        if env.best_return is not None:
            assert mean < env.best_return
    assert envs["acrobot"].random_return[0] >= -sum(0.999**t for t in range(500))
    assert envs["acrobot"].best_return is None  # not known exactly: the report uses the data


def test_a_new_env_is_one_file_in_conf(conf_copy, tmp_path, curve, make_run, run_seeds):
    """An env the code has never heard of: its label, its Figure-2-free summary and its
    normalization come from its conf/env file alone."""
    (conf_copy / "env" / "pendulum.yaml").write_text(
        "name: pendulum\nid: MyPendulum-v9\nepisodes: 20\n"
        "random_return: {mean: -10.0, ci: [-11.0, -9.0], episodes: 100}\n"
        "best_return: {value: 30.0, source: a made-up exact value}\n"
    )
    for i, seed in enumerate(run_seeds):
        make_run(tmp_path / "runs" / str(i), env="pendulum", seed=seed, smoothed=curve(10.0))
    df = report.load_runs(tmp_path / "runs")
    norm = report.normalization(df).set_index("env").loc["pendulum"]
    assert (norm["random"], norm["best"], norm["best_source"]) == (
        -10.0,
        30.0,
        "a made-up exact value",
    )
    assert norm["usable"]
    assert report.tables.normalized_runs(df)["final_norm"].tolist() == pytest.approx([0.5] * 4)
    written = report.write_report([tmp_path / "runs"], tmp_path / "out", reps=20, algo="dqbs")
    assert "| MyPendulum-v9 | random | DQBS | 4 |" in written["summary.md"].read_text()


def test_a_broken_fact_file_is_one_line(conf_copy, tmp_path, capsys, curve, make_run, run_seeds):
    (conf_copy / "env" / "cartpole.yaml").write_text("name: cartpole\nid: CartPole-v0\n")
    for i, seed in enumerate(run_seeds[:2]):
        make_run(tmp_path / "runs" / str(i), seed=seed, smoothed=curve(10.0))
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cartpole.yaml: needs name, id, episodes" in err
    shutil.rmtree(conf_copy / "algo")
    catalog.algos.cache_clear()
    with pytest.raises(catalog.CatalogError, match="no algo files in"):
        catalog.algos()
