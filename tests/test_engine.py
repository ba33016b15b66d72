"""The one engine: every gradient step is the loss module the algorithm names, autograd and a
torch.optim optimizer; algorithms and networks are data in conf/ (a new algorithm is a yaml
and a loss class, an image env trains through network=convnet)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.modules import ConvNet
from torchrl.objectives import DQNLoss

from torchrl_dqbs import SARSALoss
from torchrl_dqbs.train import build as build_module
from torchrl_dqbs.train.build import build
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import check

ROOT = Path(__file__).resolve().parents[1]


class CountingDQNLoss(DQNLoss):
    calls = 0

    def forward(self, tensordict):
        type(self).calls += 1
        return super().forward(tensordict)


class CountingSARSALoss(SARSALoss):
    calls = 0

    def forward(self, tensordict):
        type(self).calls += 1
        return super().forward(tensordict)


class CountingAdam(torch.optim.Adam):
    steps = 0

    def step(self, closure=None):
        type(self).steps += 1
        return super().step(closure)


def test_the_default_run_trains_with_the_loss_modules_and_torch_optim(
    monkeypatch, tmp_path, config
):
    """The default algorithm (DQBS, k=3) calls its Bellman loss once and its SARSA loss twice per
    iteration, and the optimizer steps once per loss call: no other path computes a step."""
    monkeypatch.setattr(build_module.torch.optim, "Adam", CountingAdam)
    CountingDQNLoss.calls = CountingSARSALoss.calls = CountingAdam.steps = 0
    cfg = config(
        f"algo.loss._target_={__name__}.CountingDQNLoss",
        f"algo.backward_loss._target_={__name__}.CountingSARSALoss",
    )
    progress = train(cfg, tmp_path)
    assert progress.iterations > 0
    assert CountingDQNLoss.calls == progress.iterations
    assert CountingSARSALoss.calls == 2 * progress.iterations
    assert CountingAdam.steps == 3 * progress.iterations


def test_the_losses_train_the_network(tmp_path, config):
    """An iteration moves the actor's parameters, and each loss module's parameters are the
    actor's (shared): the target network alone stays where the last copy left it."""
    cfg = check(config())
    parts = build(cfg, [3])
    for data in parts.collector:
        parts.store(data)
        if len(parts.rb) >= 40:
            break
    before = [p.detach().clone() for p in parts.actor.parameters()]
    from torchrl_dqbs.schedule import dqbs_iteration

    dqbs_iteration(parts.rb, parts.losses, 4, parts.gradient_step, chain=True)
    after = list(parts.actor.parameters())
    assert all(not torch.equal(b, a) for b, a in zip(before, after))
    bellman = parts.losses[0]
    target = bellman.target_value_network_params.flatten_keys()
    assert all(torch.equal(t, b) for t, b in zip(target.values(), before))
    parts.collector.shutdown()


@pytest.mark.slow
def test_an_algorithm_is_a_yaml_and_a_loss_class(tmp_path, eval_rows, fast_overrides):
    """tests/extension: algo/recorded_backward.yaml names a loss class of the tests' own; found
    through Hydra's search path, it trains with no edit under torchrl_dqbs/, its loss getting
    exactly the chain's backward steps (1 and 2) and DQNLoss step 0."""
    record = tmp_path / "calls.jsonl"
    search = f"hydra.searchpath=[file://{ROOT / 'tests' / 'extension'}]"
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            *fast_overrides,
            search,
            "algo=recorded_backward",
            f"hydra.run.dir={tmp_path / 'run'}",
        ],
        env={**os.environ, "RECORD_LOSS_CALLS": str(record), "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    calls = [json.loads(line) for line in record.read_text().splitlines()]
    assert calls and all(steps in ([1], [2]) for steps in calls)
    assert calls[::2] == [[1]] * len(calls[::2]) and calls[1::2] == [[2]] * len(calls[1::2])
    assert [int(r["episode"]) for r in eval_rows(tmp_path / "run")] == [2, 4]


class TinyGrid(gym.Env):
    """Image observations ``[5, 5, 2]`` (channels last, as MinAtar's): a dot to walk right."""

    observation_space = gym.spaces.Box(0, 1, (5, 5, 2), dtype=np.float32)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = int(self.np_random.integers(0, 4)), 0
        return self._observe(), {}

    def _observe(self):
        grid = np.zeros((5, 5, 2), dtype=np.float32)
        grid[2, self.x, 0], grid[:, 4, 1] = 1.0, 1.0
        return grid

    def step(self, action):
        self.x = int(np.clip(self.x + int(action) - 1, 0, 4))
        self.t += 1
        done = self.x == 4
        return self._observe(), float(done), done, self.t >= 20, {}


@pytest.fixture
def tiny_grid():
    gym.register("TinyGrid-v0", entry_point=TinyGrid)
    yield "TinyGrid-v0"
    gym.registry.pop("TinyGrid-v0")


@pytest.mark.slow
def test_image_observations_train_through_network_convnet(
    tiny_grid, tmp_path, config, eval_rows, returns
):
    """network=convnet: TorchRL's ConvNet on the env's [H, W, C] observations, one value per
    action; a single run trains and a seed list trains its seeds one by one."""
    overrides = [f"env.id={tiny_grid}", "env.name=tiny_grid", "network=convnet"]
    cfg = check(config(*overrides))
    parts = build(cfg, [0])
    conv = [m for m in parts.actor.modules() if isinstance(m, ConvNet)]
    assert len(conv) == 1 and conv[0][0].in_channels == 2
    observation = torch.zeros(7, 5, 5, 2)
    assert parts.actor.module[0].module(observation).shape == (7, 3)
    parts.collector.shutdown()
    progress = train(check(config(*overrides, "seed=0")), tmp_path / "single")
    assert progress.iterations > 0 and len(eval_rows(tmp_path / "single")) == 2
    train_lanes(check(config(*overrides, "seed=[0,1]")), tmp_path / "lanes")
    assert returns(tmp_path / "lanes" / "seed=0") == returns(tmp_path / "single")


@pytest.mark.slow
@pytest.mark.parametrize("key", ["fused=true", "lanes=exact"])
def test_a_removed_key_is_refused_in_one_line(key, tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), key, f"hydra.run.dir={tmp_path}"],
        capture_output=True,
        text=True,
    )
    name = key.split("=")[0]
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        result.stderr.strip().splitlines()[0]
    ] and result.stderr.startswith(f"error: {name} is no longer a config key: ")


@pytest.mark.parametrize("seeds", [[3], [3, 4]])
def test_a_tied_greedy_action_is_stored_one_hot(seeds, config):
    """Q-values that tie (TorchRL's QValueModule then marks both actions) give the collector's
    policy the first action only, the one the env takes: every stored action is one-hot."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    parts = build(check(config()), seeds)
    last = [m for m in parts.actor.modules() if hasattr(m, "bias") and m.bias is not None][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(0.25)  # every action's value is 0.25
    policy = parts.collector.policy
    shape = (len(seeds),) if len(seeds) > 1 else ()
    td = TensorDict(observation=torch.randn(*shape, 4), batch_size=shape)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = parts.actor(td.clone())["action"]
        action = policy(td)["action"]
    assert (greedy == 1).all()  # the actor's own greedy rule marks the tie
    assert (action.sum(-1) == 1).all() and (action[..., 0] == 1).all()
    parts.collector.shutdown()
