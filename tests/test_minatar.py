"""MinAtar in the trainer (env=minatar_*, network=convnet), and the replay start
(``replay_start_frames``) that +experiment=minatar sets."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.nn import functional as F
from torchrl.objectives import DQNLoss

from torchrl_dqbs.train import minatar_env, rundir
from torchrl_dqbs.train.build import build
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import ConfigError, check

ROOT = Path(__file__).resolve().parents[1]

MINATAR = ["network=convnet", "episodes=1000000"]  # runs end by their frame budget


class CountingDQNLoss(DQNLoss):
    calls = 0

    def forward(self, tensordict):
        type(self).calls += 1
        return super().forward(tensordict)


@pytest.mark.parametrize(
    "env, channels, actions", [("minatar_breakout", 4, 3), ("minatar_space_invaders", 6, 4)]
)
def test_the_env_and_the_convnet_are_minatars(env, channels, actions, config):
    """Observations are [10, 10, channels] bools, stored as such; the network is the MinAtar
    paper's DQN: conv 16 3x3 stride 1, ReLU, flatten, 128 ReLU, linear, computed by hand from
    its own weights on channels-first floats."""
    cfg = check(config(f"env={env}", *MINATAR))
    parts = build(cfg, [3])
    spec = parts.eval_wrapper.observation_spec["observation"]
    assert spec.shape == (10, 10, channels) and spec.dtype == torch.bool
    for data in parts.collector:
        parts.store(data)
        if len(parts.rb) >= 20:
            break
    stored = parts.rb.storage[:20]["observation"]
    assert stored.dtype == torch.bool and stored.any()
    conv, hidden, out = [m for m in parts.actor.modules() if isinstance(m, torch.nn.Conv2d)] + [
        m for m in parts.actor.modules() if isinstance(m, torch.nn.Linear)
    ]
    assert (conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride) == (
        channels,
        16,
        (3, 3),
        (1, 1),
    )
    assert conv.padding == (0, 0) and hidden.in_features == 8 * 8 * 16
    assert (hidden.out_features, out.out_features) == (128, actions)
    x = stored.float().permute(0, 3, 1, 2)  # [N, C, H, W]
    h = F.relu(F.conv2d(x, conv.weight, conv.bias)).flatten(1)
    oracle = F.linear(F.relu(F.linear(h, hidden.weight, hidden.bias)), out.weight, out.bias)
    with torch.no_grad():
        q = parts.actor.module[0].module(stored)
    torch.testing.assert_close(q, oracle)
    parts.collector.shutdown()


def test_an_episode_depends_on_its_seed_only():
    """MinAtar's reset keeps the last sticky action of the episode before; the trainer's env
    starts each episode from action 0, as a fresh env does. With sticky actions always on, a
    reused env's episode then equals a fresh env's, and gymnasium.make's does not."""

    def episode(env, seed: int) -> list:
        env.unwrapped.game.sticky_action_prob = 1.0  # every action repeats the previous one
        observations = [env.reset(seed=seed)[0]]
        for _ in range(6):
            observations.append(env.step(0)[0])
        return observations

    def played(env):  # an episode that ends on the last action 'right' (paddle moves)
        env.reset(seed=0)
        env.unwrapped.game.sticky_action_prob = 0.0
        env.step(2)
        return env

    fresh = episode(minatar_env.make("MinAtar/Breakout-v1"), 7)
    reused = episode(played(minatar_env.make("MinAtar/Breakout-v1")), 7)
    assert all(np.array_equal(a, b) for a, b in zip(fresh, reused))
    carried = episode(played(gym.make("MinAtar/Breakout-v1")), 7)
    assert not all(np.array_equal(a, b) for a, b in zip(fresh, carried))


@pytest.mark.slow
def test_a_minatar_run_trains_to_its_budget_and_resumes(
    tmp_path, config, eval_rows, interrupt_after_checkpoint, returns
):
    """env=minatar_breakout network=convnet: a 150-frame run writes eval.csv up to its budget
    with an iteration per frame from the 12th; interrupted after its second checkpoint and
    resumed, it writes the uninterrupted run's rows."""
    overrides = ["env=minatar_breakout", *MINATAR, "frames=150"]
    progress = train(config(*overrides), tmp_path / "whole")
    rows = eval_rows(tmp_path / "whole")
    assert len(rows) >= 3 and rows[-1]["frames"] == "150" and progress.frames == 150
    assert progress.iterations == 150 - 12 + 1
    interrupt_after_checkpoint(rundir, 2)
    with pytest.raises(KeyboardInterrupt):
        train(config(*overrides), tmp_path / "resumed")
    assert len(eval_rows(tmp_path / "resumed")) < len(rows)
    train(config(*overrides, "resume=true"), tmp_path / "resumed")
    assert returns(tmp_path / "resumed") == returns(tmp_path / "whole")


def test_no_iteration_before_the_replay_start(tmp_path, config):
    """replay_start_frames=50: the first iteration (a DQNLoss call) comes at each seed's 50th
    frame, an iteration a frame from there; a single run and lanes alike."""
    loss = f"algo.loss._target_={__name__}.CountingDQNLoss"
    CountingDQNLoss.calls = 0
    progress = train(config("algo=dqn", loss, "replay_start_frames=50"), tmp_path / "single")
    assert CountingDQNLoss.calls == progress.iterations == progress.frames - 50 + 1
    CountingDQNLoss.calls = 0
    lanes = train_lanes(
        config("algo=dqn", loss, "replay_start_frames=50", "seed=[227,5]"), tmp_path / "lanes"
    )
    assert CountingDQNLoss.calls == max(p.frames for p in lanes) - 50 + 1


@pytest.mark.parametrize(
    "value, allowed",
    [
        ("0", "null or an integer >= 1"),
        ("2.5", "null or an integer >= 1"),
        ("11", r"null or in \[batch_size, buffer.size\] \(\[12, 100000\]\)"),
        ("100001", r"null or in \[batch_size, buffer.size\] \(\[12, 100000\]\)"),
    ],
)
def test_a_bad_replay_start_is_refused(value, allowed, config):
    with pytest.raises(
        ConfigError, match=rf"^replay_start_frames={value} is invalid: it must be {allowed}"
    ):
        check(config(f"replay_start_frames={value}"))


@pytest.mark.slow
def test_a_bad_replay_start_is_one_line_on_the_command_line(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "replay_start_frames=5",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "error: replay_start_frames=5 is invalid: it must be null or in [batch_size, "
        "buffer.size] ([64, 100000]): an iteration draws batch_size transitions, and the buffer "
        "holds at most buffer.size."
    ]


def test_an_env_module_that_cannot_be_imported_is_one_line(monkeypatch, config):
    """Without the minatar package, env=minatar_breakout is refused naming env.make and the
    extra to install; any env.make whose module is missing is refused naming it."""
    monkeypatch.setitem(sys.modules, "minatar.gym", None)  # import minatar.gym fails
    monkeypatch.delitem(sys.modules, "torchrl_dqbs.train.minatar_env")
    with pytest.raises(ConfigError) as err:
        check(config("env=minatar_breakout", *MINATAR))
    assert str(err.value).startswith(
        "env.make._target_='torchrl_dqbs.train.minatar_env.make' cannot be imported: "
    )
    assert "pip install -e '.[minatar]'" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=r"^env.make._target_='no_such_module.make' cannot"):
        check(config("env.make._target_=no_such_module.make"))
    monkeypatch.undo()
    assert importlib.import_module("torchrl_dqbs.train.minatar_env") is minatar_env
