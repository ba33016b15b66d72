"""Lanes (``seed=[...]``): each lane is the single run of its seed, eval.csv for eval.csv."""

from __future__ import annotations

import copy
import re
import subprocess
import sys

import gymnasium as gym
import pytest
import torch
from omegaconf import OmegaConf
from torchrl.data import OneHot
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss

from tests.test_fused import batch, learner
from tests.test_sweeps import ENV, ROOT, TINY, job_dirs
from tests.test_trainer import (
    checkpoint_state,
    config,
    elapsed_steps,
    interrupt_after_checkpoint,
    returns,
)
from torchrl_dqbs import SARSALoss
from torchrl_dqbs.train import build, loop, report, rundir
from torchrl_dqbs.train.build import LaneHardUpdate
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import ConfigError, check
from torchrl_dqbs.train.steps import lane_loss_steps, lane_network, loss_steps

SEEDS = [227, 5, 11]
LONGER = ["episodes=20", "eval.interval=5"]  # a few hundred iterations, a dozen target copies


@pytest.mark.parametrize(
    "overrides",
    [
        ("algo=dqbs", "buffer=random"),
        ("algo=dqbs", "buffer=prioritized", "buffer.size=150"),  # the ring wraps
        ("algo=dqn", "buffer=random", "buffer.size=150"),
        ("algo=multibatch_dqn", "buffer=prioritized"),
        ("algo=backward_dqn", "buffer=random", "backward_steps=4"),
        # without the writer: exact while the buffer cannot fill (20 x 200 <= 4000)
        ("algo=dqbs", "buffer=paper_prioritized", "buffer.size=4000"),
        ("algo=dqn", "buffer=paper_prioritized", "buffer.size=4000"),
    ],
)
def test_each_lane_is_its_single_run(overrides, tmp_path):
    lanes = train_lanes(
        config(f"seed={SEEDS}".replace(" ", ""), *LONGER, *overrides), tmp_path / "lanes"
    )
    for seed, progress in zip(SEEDS, lanes):
        single = train(config(f"seed={seed}", *LONGER, *overrides), tmp_path / f"single-{seed}")
        assert returns(tmp_path / "lanes" / f"seed={seed}") == returns(
            tmp_path / f"single-{seed}"
        ), seed
        assert (progress.episode, progress.frames, progress.iterations) == (
            single.episode,
            single.frames,
            single.iterations,
        )
    # episodes end at different frames: the lanes really ran apart
    assert len({p.frames for p in lanes}) > 1


@pytest.mark.parametrize("buffer", ["random", "prioritized"])
def test_lanes_on_the_written_out_path_equal_the_public_path(buffer, tmp_path):
    """The default (fused=auto: train/fused.py's written-out steps) and fused=false (the loss
    modules, loss.backward(), optimizer.step()) train the same lanes, bit for bit."""
    args = [f"seed={SEEDS}".replace(" ", ""), *LONGER, "algo=dqbs", f"buffer={buffer}"]
    train_lanes(config(*args, "fused=false"), tmp_path / "public")
    train_lanes(config(*args), tmp_path / "default")
    for seed in SEEDS:
        assert returns(tmp_path / "public" / f"seed={seed}") == returns(
            tmp_path / "default" / f"seed={seed}"
        )


@pytest.mark.parametrize("reduction", ["mean", "sum"])
@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
@pytest.mark.parametrize("weights", [False, True])
def test_lane_loss_steps_are_each_lanes_single_steps_bitwise(weights, loss_function, reduction):
    """The default lanes step (the loss modules with reduction="none" on [lanes, rows], each
    lane's mean or sum, loss.backward(), Adam(fused=True).step()): every lane's loss, td_error
    and parameters are bitwise those of its own network's loss_steps on its rows alone, with
    losses of that reduction."""
    seeds = [0, 1, 2]
    singles = [
        learner(seed, loss_function=loss_function, adam="fused", reduction=reduction)
        for seed in seeds
    ]
    single_steps = [loss_steps(opt) for _, _, _, opt, _ in singles]
    lane_nets = [copy.deepcopy(net) for net, *_ in singles]
    lanes = lane_network(lane_nets)
    spec = OneHot(3)
    actor = QValueActor(lanes, in_keys=["observation"], spec=spec)
    bellman = DQNLoss(
        actor, delay_value=True, action_space=spec, loss_function=loss_function, reduction="none"
    )
    sarsa = SARSALoss(actor, action_space=spec, loss_function=loss_function, reduction="none")
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    lane_update = LaneHardUpdate(bellman)
    lane_step = lane_loss_steps(
        torch.optim.Adam(lanes.parameters(), lr=1e-2, fused=True), reduction
    )
    for i in range(12):
        kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
        data = [batch(21, 100 * i + lane, weights) for lane in range(len(seeds))]
        stacked = torch.stack([d.clone() for d in data])  # [lanes, rows]
        lane_loss = lane_step(sarsa if kind else bellman, stacked)
        for lane, ((net, b, s, _, update), step) in enumerate(zip(singles, single_steps)):
            assert torch.equal(step(s if kind else b, data[lane]), lane_loss[lane]), (i, lane)
            assert torch.equal(data[lane]["td_error"], stacked[lane]["td_error"]), (i, lane)
            for p_single, p_lane in zip(
                net.parameters(), lane_nets[lane].parameters(), strict=True
            ):
                assert torch.equal(p_single, p_lane), (i, lane)
            if kind == 2:  # an episode end of every lane: the target copies
                update.step()
                lane_update.step(lane)


def test_lane_directories_are_runs_for_the_report(tmp_path):
    train_lanes(config("seed=[1,2]"), tmp_path)
    for seed in (1, 2):
        lane = OmegaConf.load(tmp_path / f"seed={seed}" / ".hydra" / "config.yaml")
        assert lane.seed == seed
    runs = report.load_runs([tmp_path])
    assert sorted(runs["run_dir"].unique()) == [str(tmp_path / "seed=1"), str(tmp_path / "seed=2")]
    assert set(runs["status"]) == {"complete"}


@pytest.mark.parametrize(
    "override,message",
    [
        ("seed=[1,1]", "seed=[1, 1] is invalid: an int, or a list of distinct ints"),
        ("seed=[]", "seed=[] is invalid"),
        ("seed=abc", "seed='abc' is invalid"),
        ("compile=true", "compile=true is invalid with lanes"),
        ("resume=true", "resume=true but .* holds no lanes checkpoint"),
        ("logger=wandb", "logger=wandb is invalid with lanes"),
        ("algo.name=sarsa", "algo.name='sarsa' is invalid"),
    ],
)
def test_bad_lane_settings_stop_before_any_work(override, message, tmp_path):
    lanes = [] if override.startswith("seed=") else ["seed=[1,2]"]
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        cfg = config(*lanes, override)
        (train_lanes if override != "seed=abc" else train)(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "seed=1" / "eval.csv").exists()


@pytest.mark.parametrize(
    "overrides,message",
    [
        # 4 episodes of CartPole-v0 store up to 4 x 200 transitions
        (
            ["buffer.size=799"],
            "buffer.size=799 is invalid with buffer=paper_prioritized and "
            "lanes (seed=[...]): lanes do not reproduce the paper code's eviction, so a run must "
            "not fill the buffer, and a run may store 800 transitions",
        ),
        (["buffer.size=1999", "frames=1999", "frames_per_batch=2"], "a run may store 2000"),
    ],
)
def test_lanes_refuse_a_paper_buffer_that_could_fill(overrides, message, tmp_path):
    with pytest.raises(ConfigError, match=re.escape(message)):
        train_lanes(config("seed=[1,2]", "buffer=paper_prioritized", *overrides), tmp_path)
    assert not (tmp_path / "seed=1" / "eval.csv").exists()
    # one transition more room: the same lanes are valid
    if overrides[0].startswith("buffer.size="):
        size = int(overrides[0].split("=")[1]) + 1
        check(
            config("seed=[1,2]", "buffer=paper_prioritized", f"buffer.size={size}", *overrides[1:])
        )


def test_single_run_entry_point_refuses_a_list_of_seeds(tmp_path):
    with pytest.raises(
        ConfigError, match="which trains lanes: call torchrl_dqbs.train.loop.train_lanes"
    ):
        train(config("seed=[1,2]"), tmp_path)


def test_rerun_skips_complete_lanes_and_restarts_the_others(tmp_path):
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
    progress = train_lanes(cfg, tmp_path)  # seeds 2 and 3 again from their start, as lanes
    assert len(progress) == 2
    assert (tmp_path / "seed=1" / "eval.csv").read_text() == rows[1]  # not rewritten: wall_s too
    for seed in (2, 3):
        assert returns(tmp_path / f"seed={seed}") == [
            tuple(line.split(",")[:4]) for line in rows[seed].splitlines()[1:]
        ]


def eval_lines(run_dir):
    path = run_dir / "eval.csv"
    return path.read_text().splitlines() if path.exists() else []


def test_interrupted_job_resumes_mid_episode_from_its_checkpoint(tmp_path, monkeypatch):
    args = [f"seed={SEEDS}".replace(" ", ""), *LONGER, "algo=dqbs", "buffer=prioritized"]
    whole = train_lanes(config(*args), tmp_path / "whole")
    assert not (tmp_path / "whole" / "checkpoint").exists()  # complete: nothing to resume
    interrupt_after_checkpoint(monkeypatch, rundir, 5)
    monkeypatch.setattr(loop, "CHECKPOINT_INTERVAL_S", 0.0)  # at every evaluation
    job = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train_lanes(config(*args), job)
    state = checkpoint_state(job, "run")
    # taken at a lane's evaluation: the others were inside an episode
    assert any(elapsed_steps(env) > 0 for env in state["envs"])
    kept = {
        s: eval_lines(job / f"seed={s}")[: 1 + p["evaluations"]]
        for s, p in zip(SEEDS, state["progress"])
    }
    resumed = train_lanes(config(*args, "resume=true"), job)
    for seed, p, w in zip(SEEDS, resumed, whole):
        assert returns(job / f"seed={seed}") == returns(tmp_path / "whole" / f"seed={seed}"), seed
        assert (p.episode, p.frames, p.iterations) == (w.episode, w.frames, w.iterations)
        # continued, not restarted: the rows up to the checkpoint are the interrupted job's, wall_s too
        assert eval_lines(job / f"seed={seed}")[: len(kept[seed])] == kept[seed]
    assert not (job / "checkpoint").exists()


class Simulated(gym.Env):
    """An env whose state lives in an object that is not plain data, as a Box2D world is."""

    def __init__(self):
        self.world = object()


def test_an_env_whose_state_is_not_plain_data_gets_no_checkpoint(tmp_path, monkeypatch):
    assert build.env_state(gym.make("CartPole-v1")) is not None
    assert build.env_state(Simulated()) is None
    monkeypatch.setattr(loop, "env_state", lambda env: None)
    monkeypatch.setattr(loop, "CHECKPOINT_INTERVAL_S", 0.0)
    saves = []
    monkeypatch.setattr(rundir, "save_checkpoint", lambda *a, **k: saves.append(1))
    cfg = config("seed=[1,2]")
    with pytest.warns(
        UserWarning, match="state is not plain data .*: these lanes keep no checkpoint"
    ):
        train_lanes(cfg, tmp_path)
    assert saves == [] and all(loop._complete(cfg, tmp_path / f"seed={s}") for s in (1, 2))


def test_lanes_sweep_through_hydra(tmp_path):
    command = [
        sys.executable,
        str(ROOT / "train.py"),
        "-m",
        "+experiment=comparison",
        "buffer=random",
        "algo=dqn,dqbs",
        "seed=[1,2]",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={tmp_path / 's'}",
        *TINY,
    ]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV)
    assert result.returncode == 0, result.stderr[-3000:]
    assert len(job_dirs(tmp_path / "s")) == 2  # one job per algo, each with both seeds
    runs = report.load_runs([tmp_path / "s"])
    assert len(runs["run_dir"].unique()) == 4 and set(runs["status"]) == {"complete"}
    assert report.main([str(tmp_path / "s"), "--out", str(tmp_path / "report")]) == 0


def test_report_lists_a_failed_lanes_job_as_failed(tmp_path):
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
