"""Lanes (``seed=[...]``): each lane its seed's run in distribution, in ``<run_dir>/seed=<s>/``;
their run directories, settings, resume and sweeps; and the jobs lanes cannot batch, which
train their seeds one by one as single runs."""

from __future__ import annotations

import json
import re

import pytest
import torch
from omegaconf import OmegaConf

import tests.extension.envs  # noqa: F401  (registers NoisyWalk-v0)
from torchrl_dqbs.train import build, report, rundir
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import ConfigError

SEEDS = [227, 5, 11]
LANES = [f"seed={SEEDS}".replace(" ", "")]
SHORT = ["episodes=6", "eval.interval=2"]


def eval_lines(run_dir):
    path = run_dir / "eval.csv"
    return path.read_text().splitlines() if path.exists() else []


def test_lane_directories_are_runs_for_the_report(tmp_path, config):
    progress = train_lanes(config("seed=[1,2]"), tmp_path)
    assert [p.episode for p in progress] == [4, 4]
    for seed in (1, 2):
        lane = OmegaConf.load(tmp_path / f"seed={seed}" / ".hydra" / "config.yaml")
        assert lane.seed == seed
        entries = json.loads((tmp_path / f"seed={seed}" / "provenance.json").read_text())
        assert [e["mode"] for e in entries] == ["lanes"]
    runs = report.load_runs([tmp_path])
    assert sorted(runs["run_dir"].unique()) == [str(tmp_path / "seed=1"), str(tmp_path / "seed=2")]
    assert set(runs["status"]) == {"complete"}
    assert sorted(runs.drop_duplicates("run_dir")["seed"].astype(int)) == [1, 2]


@pytest.mark.slow
def test_a_lanes_job_is_deterministic(tmp_path, config, returns):
    """Lanes in distribution are still deterministic on one host: the same config, the same
    eval.csv rows; and the lanes really ran apart."""
    args = [*LANES, *SHORT, "algo=dqbs", "buffer=prioritized"]
    first = train_lanes(config(*args), tmp_path / "a")
    second = train_lanes(config(*args), tmp_path / "b")
    for seed in SEEDS:
        rows = returns(tmp_path / "a" / f"seed={seed}")
        assert [int(r[0]) for r in rows] == [2, 4, 6]
        assert returns(tmp_path / "b" / f"seed={seed}") == rows, seed
    assert [(p.frames, p.iterations) for p in first] == [(p.frames, p.iterations) for p in second]
    assert len({p.frames for p in first}) > 1  # episodes end at different frames


@pytest.mark.parametrize(
    "override,message",
    [
        ("seed=[1,1]", re.escape("seed=[1, 1] is invalid: an int, or a list of distinct ints")),
        ("seed=[]", re.escape("seed=[] is invalid")),
        ("seed=abc", re.escape("seed='abc' is invalid")),
        ("resume=true", "resume=true but .* holds no lanes checkpoint"),
        ("logger=wandb", re.escape("logger=wandb is invalid with lanes")),
        (
            "device=cuda",
            re.escape("device='cuda' is invalid with lanes (seed=[...]): lanes run on cpu"),
        ),
    ],
)
def test_bad_lane_settings_stop_before_any_work(override, message, tmp_path, monkeypatch, config):
    # a CUDA device to refuse: lanes run on cpu whether or not the host has one
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    lanes = [] if override.startswith("seed=") else ["seed=[1,2]"]
    with pytest.raises(ConfigError, match=message) as refused:
        cfg = config(*lanes, override)
        (train_lanes if override != "seed=abc" else train)(cfg, tmp_path / "run")
    assert "\n" not in str(refused.value)
    assert not (tmp_path / "run" / "seed=1").exists()


def test_single_run_entry_point_refuses_a_list_of_seeds(tmp_path, config):
    with pytest.raises(
        ConfigError, match="which trains lanes: call torchrl_dqbs.train.loop.train_lanes"
    ):
        train(config("seed=[1,2]"), tmp_path)
    assert not (tmp_path / "eval.csv").exists() and not (tmp_path / "seed=1").exists()


@pytest.mark.slow
def test_rerun_skips_complete_lanes_and_restarts_the_others(tmp_path, capsys, config, returns):
    cfg = config("seed=[1,2,3]", "resume=auto")
    train_lanes(cfg, tmp_path)
    rows = {s: (tmp_path / f"seed={s}" / "eval.csv").read_text() for s in (1, 2, 3)}
    assert train_lanes(cfg, tmp_path) == []  # complete: skipped, nothing rewritten
    assert {s: (tmp_path / f"seed={s}" / "eval.csv").read_text() for s in (1, 2, 3)} == rows
    cut = tmp_path / "seed=2" / "eval.csv"  # rows, but no checkpoint to continue them from
    cut.write_text("".join(rows[2].splitlines(keepends=True)[:2]))
    with pytest.raises(ConfigError, match="seed=2 holds eval.csv rows but no checkpoint"):
        train_lanes(cfg, tmp_path)
    cut.unlink()  # what the message says to do; seed 3 as if killed before its first row
    (tmp_path / "seed=3" / "eval.csv").unlink()
    capsys.readouterr()
    progress = train_lanes(cfg, tmp_path)  # seeds 2 and 3 again from their start, as lanes
    assert "resume: seeds [1] are complete; training [2, 3]" in capsys.readouterr().err
    assert [p.episode for p in progress] == [4, 4]
    assert (tmp_path / "seed=1" / "eval.csv").read_text() == rows[1]  # not rewritten: wall_s too
    # from their start: the job of their seeds, whose rows are complete
    train_lanes(config("seed=[2,3]"), tmp_path / "fresh")
    for seed in (2, 3):
        again = returns(tmp_path / f"seed={seed}")
        assert [int(r[0]) for r in again] == [2, 4]
        assert again == returns(tmp_path / "fresh" / f"seed={seed}"), seed


# an env whose state is an object, not plain data (as a Box2D world): carried by replaying
NOISY_WALK = "env.id=NoisyWalk-v0"  # registered by tests.extension.envs


@pytest.mark.slow
@pytest.mark.parametrize("env", [[], [NOISY_WALK]], ids=["cartpole", "noisy_walk"])
def test_interrupted_job_resumes_mid_episode_from_its_checkpoint(
    env,
    tmp_path,
    checkpoint_state,
    config,
    elapsed_steps,
    interrupt_after_checkpoint,
    returns,
):
    args = [*LANES, *SHORT, "algo=dqbs", "buffer=prioritized", *env]
    whole = train_lanes(config(*args), tmp_path / "whole")
    assert not (tmp_path / "whole" / "checkpoint").exists()  # complete: nothing to resume
    interrupt_after_checkpoint(rundir, 3)  # checkpoints at every evaluation
    job = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train_lanes(config(*args), job)
    state = checkpoint_state(job, "run")
    # taken at a lane's evaluation: the others were inside an episode
    assert any(elapsed_steps(env) > 0 for env in state["envs"])
    assert 0 < sum(p["episode"] for p in state["progress"]) < 6 * len(SEEDS)
    kept = {
        s: eval_lines(job / f"seed={s}")[: 1 + p["evaluations"]]
        for s, p in zip(SEEDS, state["progress"])
    }
    assert sum(len(lines) for lines in kept.values()) > 0
    checkpointed = {s: p["episode"] for s, p in zip(SEEDS, state["progress"])}
    resumed = train_lanes(config(*args, "resume=true"), job)
    for seed, p, w in zip(SEEDS, resumed, whole):
        assert returns(job / f"seed={seed}") == returns(tmp_path / "whole" / f"seed={seed}"), seed
        assert (p.episode, p.frames, p.iterations) == (w.episode, w.frames, w.iterations)
        # continued, not restarted: the rows up to the checkpoint are the interrupted job's,
        # wall_s too
        assert eval_lines(job / f"seed={seed}")[: len(kept[seed])] == kept[seed]
        entries = json.loads((job / f"seed={seed}" / "provenance.json").read_text())
        assert [e["from_episode"] for e in entries] == [0, checkpointed[seed]]
    assert not (job / "checkpoint").exists()


def test_an_env_record_replays_the_env_to_where_it_was(config):
    """EpisodeSeeds.state() taken mid-episode, restored into a fresh env: the fresh env's next
    steps are the original's (the simulator's object state and its RNG included)."""
    cfg = config(NOISY_WALK)
    original = build.seeded_env(cfg.env, 7)
    original.reset()
    original.reset()  # episode 1
    for action in (1, 0, 1, 1):
        original.step(action)
    record = json.loads(json.dumps(original.state()))  # as a checkpoint stores it
    assert record == {"episode": 1, "actions": [1, 0, 1, 1]}
    fresh = build.seeded_env(cfg.env, 7)
    fresh.restore(record)
    assert (fresh.reset()[0] == original.observation).all()  # the collector's first reset
    for action in (0, 1, 1):
        a, b = original.step(action), fresh.step(action)
        assert (a[0] == b[0]).all() and a[1:4] == b[1:4]


@pytest.mark.parametrize(
    "record, message",
    [
        ({"episode": 1}, "has the keys episode and actions"),
        ({"episode": -1, "actions": []}, "episode is a count"),
        ({"episode": "1", "actions": []}, "episode is a count"),
        ({"episode": 0, "actions": [5]}, r"action 5 is not in Discrete\(2\)"),
        ({"episode": 0, "actions": [1] * 60}, "actions end its episode"),
    ],
)
def test_a_damaged_env_record_is_refused(record, message, config):
    env = build.seeded_env(config(NOISY_WALK).env, 7)
    with pytest.raises(ValueError, match=message):
        env.restore(record)


@pytest.mark.slow
def test_lanes_sweep_through_hydra(tmp_path, job_dirs, sweep):
    result = sweep(tmp_path / "s", "algo=dqn,dqbs", "seed=[1,2]")
    assert result.returncode == 0, result.stderr[-3000:]
    assert len(job_dirs(tmp_path / "s")) == 2  # one job per algo, each with both seeds
    runs = report.load_runs([tmp_path / "s"])
    assert len(runs["run_dir"].unique()) == 4 and set(runs["status"]) == {"complete"}
    assert report.main([str(tmp_path / "s"), "--out", str(tmp_path / "report")]) == 0


def test_report_lists_a_failed_lanes_job_as_failed(tmp_path, config):
    cfg = config("seed=[1,2]")
    train_lanes(cfg, tmp_path / "good")
    for job in (tmp_path / "good", tmp_path / "bad"):  # what Hydra writes in a job's directory
        (job / ".hydra").mkdir(parents=True)
        OmegaConf.save(cfg, job / ".hydra" / "config.yaml")
    (tmp_path / "bad" / "FAILED").write_text("Diverged: training diverged\n")
    runs = report.load_runs([tmp_path]).drop_duplicates("run_dir").set_index("run_dir")
    assert set(runs.index) == {
        str(tmp_path / "good" / "seed=1"),
        str(tmp_path / "good" / "seed=2"),
        str(tmp_path / "bad"),
    }
    assert runs.loc[str(tmp_path / "bad"), "status"] == "failed"
    assert runs.loc[str(tmp_path / "bad"), "seed"] == "[1, 2]"


# -- jobs that lanes cannot batch: their seeds one by one ---------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides,why",
    [
        # the writer acts within one run's storage; a buffer small enough that it evicts
        (
            ["buffer=paper_prioritized", "buffer.size=40", "episodes=5"],
            "buffer=paper_prioritized's writer acts within one run's storage",
        ),
        # tanh: a network that is not a stack of nn.Linear and nn.ReLU layers
        (
            ["network.activation_class.path=torch.nn.Tanh", "algo=dqn"],
            "network torchrl.modules.MLP is not a stack of nn.Linear and nn.ReLU layers",
        ),
    ],
)
def test_a_job_lanes_cannot_batch_trains_each_seed_as_its_single_run(
    overrides, why, tmp_path, capsys, config, returns
):
    """Each seed trains as its single run, one after another, in its ``seed=<s>/`` directory:
    each lane's eval.csv is its seed's single run's, and the job says it trains them one by
    one."""
    seeds = [1, 2]
    progress = train_lanes(config("seed=[1,2]", *overrides), tmp_path / "job")
    assert f"lanes: {why}; training seeds [1, 2] one by one" in capsys.readouterr().err
    assert len(progress) == 2
    for seed, p in zip(seeds, progress):
        lane = tmp_path / "job" / f"seed={seed}"
        single = train(config(*overrides, f"seed={seed}"), tmp_path / f"single-{seed}")
        assert returns(lane) == returns(tmp_path / f"single-{seed}"), seed
        assert len(returns(lane)) >= 2
        assert (p.episode, p.frames, p.iterations) == (
            single.episode,
            single.frames,
            single.iterations,
        )
        assert OmegaConf.load(lane / ".hydra" / "config.yaml").seed == seed
        entries = json.loads((lane / "provenance.json").read_text())
        assert [e["mode"] for e in entries] == ["single"]
    if "buffer.size=40" in overrides:
        assert progress[0].frames > 40  # the buffer filled: the writer evicted
    runs = report.load_runs([tmp_path / "job"])
    assert set(runs["status"]) == {"complete"} and len(runs["run_dir"].unique()) == 2
