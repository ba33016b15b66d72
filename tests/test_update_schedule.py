"""The trainer's update schedule keys: frames_per_batch, updates_per_batch,
target_update_interval and exploration.annealing_frames; their defaults (the paper's
schedule), the TorchRL recipe preset and the experiment files that use them."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from torchrl.data import OneHot
from torchrl.modules import EGreedyModule

from torchrl_dqbs.train import build, loop, rundir
from torchrl_dqbs.train.loop import Progress, epsilon, train
from torchrl_dqbs.train.schema import check

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "results" / "comparison" / "cartpole" / "runs"
BATCHED = ["frames_per_batch=25", "updates_per_batch=3", "target_update_interval=4"]


def count_calls(monkeypatch, owner, name: str) -> list:
    """Replaces ``owner.name`` (a callable) with one that records each call, then calls it."""
    original, calls = getattr(owner, name), []

    def recorded(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, recorded)
    return calls


def count_target_copies(monkeypatch) -> list:
    """Counts the ``step()`` calls of the run's HardUpdates (each one copies)."""
    make, copies = build.target_updates, []

    def counted(losses, lanes):
        updates = make(losses, lanes)
        for update in updates:

            def counted_step(*args, step=update.step):
                copies.append(1)
                step(*args)

            update.step = counted_step
        return updates

    monkeypatch.setattr(build, "target_updates", counted)
    return copies


def committed_rows(run: str, episodes: int) -> list[tuple]:
    with open(COMMITTED / run / "eval.csv", newline="") as file:
        rows = [r for r in csv.DictReader(file) if int(r["episode"]) <= episodes]
    return [(r["episode"], r["frames"], r["return"], r["return_smoothed"]) for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize(
    "algo, buffer, episodes",
    # The committed runs were made on another host: on this project's current one the
    # prioritized run's rows agree up to episode 15 and part from episode 20 on (docs/design.md,
    # "What reproduces where"); on one host a run reproduces row for row at any length.
    [("dqn", "random", 30), ("dqbs", "prioritized", 15)],
)
def test_default_schedule_reproduces_committed_runs(algo, buffer, episodes, tmp_path, returns):
    """With the schedule keys at their defaults, the paper-settings runs committed in
    results/comparison give the same rows. (Later rows of these runs differ between CPU
    models, as floating-point kernels do, before and after these keys: not claimed here.)"""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                f"algo={algo}",
                f"buffer={buffer}",
                f"episodes={episodes}",
                "progress=false",
            ],
        )
    assert cfg.frames_per_batch == 1 and cfg.updates_per_batch == 1
    assert cfg.target_update_interval is None and cfg.exploration.annealing_frames is None
    train(cfg, tmp_path)
    expected = committed_rows(f"algo={algo},buffer={buffer},env=cartpole,seed=227", episodes)
    assert len(expected) == episodes // 5
    assert returns(tmp_path) == expected


def test_default_schedule_is_an_iteration_per_step_and_a_copy_per_episode(
    monkeypatch, tmp_path, config
):
    iterations = count_calls(monkeypatch, loop, "dqbs_iteration")
    copies = count_target_copies(monkeypatch)
    progress = train(config("algo=dqbs"), tmp_path)
    # the first iteration comes at the step that fills the buffer to batch_size (12) rows
    assert len(iterations) == progress.iterations == progress.frames - 12 + 1
    assert len(copies) == progress.episode == 4


def test_batched_schedule_counts(monkeypatch, tmp_path, config, returns):
    """frames_per_batch=25, updates_per_batch=3, target_update_interval=4: 3 iterations after
    every 25 frames (each batch already holds batch_size=12 rows), a copy every 4th iteration
    and none at episode ends, and the eval rows count whole batches."""
    iterations = count_calls(monkeypatch, loop, "dqbs_iteration")
    copies = count_target_copies(monkeypatch)
    progress = train(config("algo=dqbs", "env.id=CartPole-v1", *BATCHED), tmp_path)
    batches = progress.frames // 25
    assert progress.frames == 25 * batches
    assert len(iterations) == progress.iterations == 3 * batches
    assert len(copies) == progress.iterations // 4 != progress.episode
    assert all(int(frames) % 25 == 0 for _, frames, _, _ in returns(tmp_path))


def test_target_is_the_network_after_every_nth_iteration(monkeypatch, tmp_path, config):
    """target_update_interval=4: the target equals the online network at the start of
    iterations 1 (a fresh DQNLoss's copy), 5, 9, ... (a copy after iterations 4, 8, ...) and
    at no other, episode ends included."""
    equal = []
    iterate = loop.dqbs_iteration

    def compare_then_iterate(rb, losses, *args, **kwargs):
        online = losses[0].value_network_params.data
        target = losses[0].target_value_network_params.data
        equal.append(bool((online == target).all()))
        return iterate(rb, losses, *args, **kwargs)

    monkeypatch.setattr(loop, "dqbs_iteration", compare_then_iterate)
    progress = train(config("algo=dqn", "env.id=CartPole-v1", *BATCHED), tmp_path)
    assert progress.episode == 4 and len(equal) >= 12
    assert equal == [i % 4 == 0 for i in range(len(equal))]


def test_resumed_mid_batch_equals_uninterrupted(
    tmp_path,
    checkpoint_state,
    config,
    elapsed_steps,
    interrupt_after_checkpoint,
    returns,
):
    """A batched run's checkpoint falls mid-episode: it carries the env, and the resumed run
    continues from the observation it was at."""
    overrides = ["algo=dqbs", "buffer=prioritized", "env.id=CartPole-v1", "episodes=8", *BATCHED]
    train(config(*overrides), tmp_path / "whole")
    interrupt_after_checkpoint(rundir, 2)
    with pytest.raises(KeyboardInterrupt):
        train(config(*overrides), tmp_path / "cut")
    assert elapsed_steps(checkpoint_state(tmp_path / "cut", "run")["envs"][0]) > 0  # mid-episode
    train(config(*overrides, "resume=true"), tmp_path / "cut")
    assert returns(tmp_path / "cut") == returns(tmp_path / "whole")


def test_annealing_frames_is_egreedy_modules_linear_annealing(config):
    """exploration.annealing_frames: epsilon after n frames is TorchRL's EGreedyModule's after
    step(n) with annealing_num_steps=annealing_frames (the oracle); null keeps the decay per
    episode."""
    cfg = config("exploration.eps_init=1.0", "exploration.eps_end=0.05")
    cfg.exploration.annealing_frames = 1000
    module = EGreedyModule(OneHot(2), eps_init=1.0, eps_end=0.05, annealing_num_steps=1000)
    done = 0
    for frames in (0, 1, 250, 999, 1000, 1700):
        module.step(frames - done)
        done = frames
        assert epsilon(cfg, Progress(frames=frames, episode=3)) == pytest.approx(
            float(module.eps),
            abs=1e-5,  # its float32 epsilon steps down in place
        )
    cfg.exploration.annealing_frames = None
    assert epsilon(cfg, Progress(frames=1700, episode=3)) == pytest.approx(1.0 * 0.95**3)


def test_torchrl_recipe_preset():
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["env=cartpole_v1", "+preset=torchrl_recipe"])
        override = compose("config", overrides=["+preset=torchrl_recipe", "updates_per_batch=10"])
    expected = {
        "env.id": "CartPole-v1",
        "frames_per_batch": 1000,
        "updates_per_batch": 100,
        "batch_size": 128,
        "target_update_interval": 50,
        "lr": 2.5e-4,
        "buffer.size": 10_000,
        "network.num_cells": [120, 84],
        "exploration.eps_init": 1.0,
        "exploration.eps_end": 0.05,
        "exploration.annealing_frames": 250_000,
    }
    for key, value in expected.items():
        assert OmegaConf.select(cfg, key) == value, key
    assert override.updates_per_batch == 10  # the command line still wins


@pytest.mark.parametrize(
    "experiment", sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
)
def test_every_experiment_composes_and_validates(experiment, tmp_path):
    """Each experiment file's settings are valid with each of its swept algos and buffers."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        base = compose("config", overrides=[f"+experiment={experiment}"], return_hydra_config=True)
        params = base.hydra.sweeper.params
        for algo in str(params.get("algo", base.algo.name)).split(","):
            for buffer in str(params.get("buffer", base.buffer.name)).split(","):
                cfg = compose(
                    "config",
                    overrides=[f"+experiment={experiment}", f"algo={algo}", f"buffer={buffer}"],
                )
                check(cfg)


def test_lunarlander_trains_as_its_experiment_sets_it(tmp_path, fast_overrides):
    overrides = ["+experiment=lunarlander", "algo=dqbs", "buffer=prioritized"]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[*overrides, *fast_overrides])
    assert cfg.env.id == "LunarLander-v3" and cfg.eval.gamma == 1.0
    progress = train(cfg, tmp_path)
    assert progress.episode == 4 and progress.iterations > 0


def test_frame_budget_ends_a_run_with_an_evaluation(tmp_path, config, returns):
    """frames=110 with frames_per_batch=25: the run ends after the batch that reaches 125
    frames, with an evaluation of that batch's network, whatever episode it is in; a lanes job
    and the report count such a run as complete."""
    overrides = ["env.id=CartPole-v1", "episodes=1000", "frames=110", *BATCHED]
    progress = train(config(*overrides), tmp_path / "single")
    assert progress.frames == 125 and progress.episode < 1000
    rows = returns(tmp_path / "single")
    assert rows[-1][1] == "125" and int(rows[-1][0]) == progress.episode
    cfg = config(*overrides, "seed=[227,5]")
    loop.train_lanes(cfg, tmp_path / "lanes")
    for seed in (227, 5):
        lane = returns(tmp_path / "lanes" / f"seed={seed}")
        assert lane[-1][1] == "125" and int(lane[-1][0]) < 1000
    assert all(loop._complete(cfg, tmp_path / "lanes" / f"seed={s}") for s in (227, 5))
    from torchrl_dqbs.train import report

    runs = report.run_table(report.load_runs(tmp_path / "lanes"))
    assert list(runs["status"]) == ["complete", "complete"]
    assert list(runs["frame_budget"]) == [110, 110]
