"""Our configs in TorchRL's ConfigStore: a TorchRL DQN trainer config, made DQBS by two defaults."""

from __future__ import annotations

import doctest
import shlex
import sys
import warnings
from pathlib import Path

import pytest

pytest.importorskip("hydra")
pytest.importorskip("gymnasium")

import hydra
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from torchrl.data import OneHot
from torchrl.modules import MLP, QValueActor
from torchrl.trainers.algorithms.dqn import DQNTrainer

from torchrl_dqbs import (
    BackwardSampler,
    DQBSLoss,
    PrioritizedBackwardSampler,
    SARSALoss,
)

K = 3
ROOT = Path(__file__).resolve().parents[1]

# A CartPole DQN trainer in TorchRL's config style; the two DQBS lines are marked.
CONFIG = """
defaults:
  - env@env: gym
  - network@network: mlp
  - model@qvalue_model: qvalue
  - collector@collector: sync
  - replay_buffer@replay_buffer: tensordict
  - storage@replay_buffer.storage: lazy_tensor
  - sampler@replay_buffer.sampler: backward        # DQBS (TorchRL: random)
  - loss@loss: dqbs                                # DQBS (TorchRL: dqn)
  - optimizer@optimizer: adam
  - target_net_updater@target_net_updater: hard
  - trainer@trainer: dqn
  - _self_

env:
  env_name: CartPole-v1
  _partial_: true

network:
  in_features: 4
  out_features: 2
  num_cells: [32]

qvalue_model:
  in_keys: [observation]
  action_space: one-hot
  network: ${network}

collector:
  create_env_fn: ${env}
  total_frames: 300
  frames_per_batch: 50
  _partial_: true

replay_buffer:
  storage:
    max_size: 1000
  sampler:
    backward_steps: 3
    stepwise: true
  batch_size: 16

loss:
  value_network: ${qvalue_model}
  delay_value: true
  action_space: one-hot
  gamma: 0.99

target_net_updater:
  value_network_update_interval: 10

optimizer:
  lr: 1e-3

trainer:
  collector: ${collector}
  optimizer: ${optimizer}
  replay_buffer: ${replay_buffer}
  target_net_updater: ${target_net_updater}
  loss_module: ${loss}
  value_network: ${qvalue_model}
  logger: null
  save_trainer_file: null
  total_frames: ${collector.total_frames}
  optim_steps_per_batch: 6    # a multiple of backward_steps: whole DQBS iterations
  progress_bar: false
  enable_logging: false
  seed: 0
"""


# The same trainer written as TorchRL's own sota-implementations/dqn_trainer config is (at
# TorchRL 0.14.1): stock defaults, and a replay_buffer node whose sampler is null, composed
# before _self_ (so a sampler@replay_buffer.sampler choice is overridden by that null).
TORCHRL_STYLE = (
    CONFIG.replace("replay_buffer@replay_buffer: tensordict", "replay_buffer@replay_buffer: base")
    .replace(
        "  - sampler@replay_buffer.sampler: backward        # DQBS (TorchRL: random)\n",
        "  - writer@replay_buffer.writer: round_robin\n  - sampler@replay_buffer.sampler: random\n",
    )
    .replace("  - loss@loss: dqbs                                # DQBS (TorchRL: dqn)", "  - loss@loss: dqn")
    .replace("  sampler:\n    backward_steps: 3\n    stepwise: true\n", "  sampler:\n  writer:\n    compilable: false\n")
)  # fmt: skip


def documented_override_line() -> list[str]:
    """docs/port.md's override line for TorchRL's dqn_trainer, as a shell would split it."""
    lines = (ROOT / "docs" / "port.md").read_text().splitlines()
    (line,) = [line for line in lines if line.startswith("python train.py ")]
    return shlex.split(line)[2:]


@pytest.fixture(scope="module", autouse=True)
def configs():
    """Registers TorchRL's configs and ours for this module only: TorchRL's groups (env,
    logger, ...) would clash with the trainer's own conf/ in the other tests' compositions."""

    def leaves(tree, path=()):
        for name, node in tree.items():
            yield from leaves(node, (*path, name)) if isinstance(node, dict) else [(*path, name)]

    repo = ConfigStore.instance().repo
    before = set(leaves(repo))
    import torchrl_dqbs.configs

    added = set(leaves(repo)) - before
    yield torchrl_dqbs.configs
    for *groups, name in added:
        tree = repo
        for group in groups:
            tree = tree[group]
        del tree[name]
    for group in {path[0] for path in added if len(path) > 1}:
        if not repo[group]:
            del repo[group]


@pytest.fixture
def config_dir(tmp_path):
    (tmp_path / "dqbs.yaml").write_text(CONFIG)
    return str(tmp_path)


def compose_config(config_dir, overrides=(), name="dqbs"):
    with initialize_config_dir(config_dir=config_dir, version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


def make_trainer(cfg) -> DQNTrainer:
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # DQNTrainer's "experimental" notice
        return hydra.utils.instantiate(cfg.trainer)


def test_torchrl_style_config_composes_a_null_sampler(config_dir):
    """Why docs/port.md gives value overrides: a group choice loses to the null under _self_."""
    (Path(config_dir) / "torchrl.yaml").write_text(TORCHRL_STYLE)
    cfg = compose_config(config_dir, ["sampler@replay_buffer.sampler=backward"], name="torchrl")
    assert cfg.replay_buffer.sampler is None


def test_dqbs_loss_without_a_chain_sampler_is_refused_in_torchrls_trainer(config_dir):
    (Path(config_dir) / "torchrl.yaml").write_text(TORCHRL_STYLE)
    overrides = ["loss._target_=torchrl_dqbs.configs.make_dqbs_loss", "replay_buffer=tensordict"]
    trainer = make_trainer(compose_config(config_dir, overrides, name="torchrl"))
    assert type(trainer.loss_module) is DQBSLoss
    with pytest.raises(ValueError, match="no 'backward_step' entry.*plain DQN"):
        trainer.train()


def test_documented_override_line_trains_dqbs_with_a_torchrl_style_config(config_dir):
    (Path(config_dir) / "torchrl.yaml").write_text(TORCHRL_STYLE)
    overrides = [*documented_override_line(), "collector.total_frames=100"]  # 2 batches
    trainer = make_trainer(compose_config(config_dir, overrides, name="torchrl"))
    sampler = trainer.replay_buffer.sampler
    assert type(trainer.loss_module) is DQBSLoss and type(sampler) is BackwardSampler
    assert sampler.stepwise and sampler.backward_steps == K
    steps = []
    trainer.register_op(
        "process_optim_batch", lambda batch: steps.append(batch["backward_step"].unique().tolist())
    )
    trainer.train()
    per_batch = trainer.optim_steps_per_batch
    assert per_batch % K == 0  # whole DQBS iterations between collections
    assert steps == [[j % K] for j in range(2 * per_batch)]


def test_registered_in_torchrl_groups(configs):
    repo = ConfigStore.instance().repo
    for group, name, node in [
        ("sampler", "backward", configs.BackwardSamplerConfig),
        ("sampler", "prioritized_backward", configs.PrioritizedBackwardSamplerConfig),
        ("loss", "dqbs", configs.DQBSLossConfig),
        ("loss", "sarsa", configs.SARSALossConfig),
    ]:
        assert f"{name}.yaml" in repo[group]
        assert repo[group][f"{name}.yaml"].node._metadata.object_type is node
    # next to TorchRL's own
    assert "random.yaml" in repo["sampler"] and "dqn.yaml" in repo["loss"]


@pytest.mark.slow
def test_importing_the_library_does_not_import_the_configs():
    import subprocess

    code = (
        "import sys, torchrl_dqbs; torchrl_dqbs.DQBSLoss; "
        "assert 'torchrl_dqbs.configs' not in sys.modules and 'hydra' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_sampler_and_loss_configs_instantiate(configs):
    sampler = hydra.utils.instantiate(
        configs.BackwardSamplerConfig(backward_steps=4, stepwise=True)
    )
    assert isinstance(sampler, BackwardSampler) and sampler.backward_steps == 4 and sampler.stepwise
    assert sampler.end_key == ("next", "done") and sampler.traj_key == ("collector", "traj_ids")
    prioritized = hydra.utils.instantiate(
        configs.PrioritizedBackwardSamplerConfig(
            max_capacity=100, alpha=0.6, beta=0.4, backward_steps=2, stepwise=True
        )
    )
    assert isinstance(prioritized, PrioritizedBackwardSampler) and prioritized.squared_td_error

    spec = OneHot(2)
    actor = QValueActor(
        MLP(in_features=4, out_features=2, num_cells=[8]), in_keys=["observation"], spec=spec
    )
    dqbs = hydra.utils.instantiate(
        configs.DQBSLossConfig(
            value_network=actor, action_space="one-hot", gamma=0.5, backward_step_key="step"
        )
    )
    assert isinstance(dqbs, DQBSLoss) and dqbs.delay_value
    assert dqbs.tensor_keys.backward_step == "step" and dqbs.value_estimator.gamma == 0.5
    sarsa = hydra.utils.instantiate(
        configs.SARSALossConfig(
            value_network=actor, action_space="one-hot", gamma=0.5, reward_key=["next_r"]
        )
    )
    assert isinstance(sarsa, SARSALoss) and not sarsa.delay_value
    assert sarsa.tensor_keys.reward == "next_r"


def test_prioritized_backward_sampler_needs_its_capacity(config_dir):
    cfg = compose_config(config_dir, ["sampler@replay_buffer.sampler=prioritized_backward"])
    with pytest.raises(Exception, match="max_capacity"):
        hydra.utils.instantiate(cfg.replay_buffer.sampler)


@pytest.mark.parametrize("sampler", ["backward", "prioritized_backward"])
def test_torchrl_dqn_trainer_trains_dqbs(config_dir, sampler, monkeypatch):
    overrides = []
    if sampler == "prioritized_backward":
        overrides = [
            "sampler@replay_buffer.sampler=prioritized_backward",
            "+replay_buffer.sampler.max_capacity=${replay_buffer.storage.max_size}",
            "+replay_buffer.sampler.alpha=0.6",
            "+replay_buffer.sampler.beta=0.4",
        ]
    cfg = compose_config(config_dir, overrides)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # DQNTrainer's "experimental" notice
        trainer = hydra.utils.instantiate(cfg.trainer)
    assert isinstance(trainer, DQNTrainer)
    assert type(trainer.loss_module) is DQBSLoss
    assert type(trainer.replay_buffer.sampler) is (
        PrioritizedBackwardSampler if sampler == "prioritized_backward" else BackwardSampler
    )

    # What each update trained on, and which branch of our loss it took.
    steps, sarsa_calls = [], []
    trainer.register_op(
        "process_optim_batch", lambda batch: steps.append(batch["backward_step"].unique().tolist())
    )
    sarsa_forward = DQBSLoss._sarsa_forward
    monkeypatch.setattr(
        DQBSLoss,
        "_sarsa_forward",
        lambda self, td: sarsa_calls.append(1) or sarsa_forward(self, td),
    )
    updates = []
    if sampler == "prioritized_backward":
        update_priority = trainer.replay_buffer.sampler.update_priority
        monkeypatch.setattr(
            trainer.replay_buffer.sampler,
            "update_priority",
            lambda *a, **kw: updates.append(1) or update_priority(*a, **kw),
        )
    params = [
        p.detach().clone() for p in trainer.loss_module.value_network_params.values(True, True)
    ]
    trainer.train()

    n_updates = 300 // 50 * 6
    assert steps == [[j % K] for j in range(n_updates)]  # 0, 1, 2, 0, 1, 2, ...
    assert len(sarsa_calls) == n_updates * (K - 1) // K
    assert not torch.equal(
        params[0], next(iter(trainer.loss_module.value_network_params.values(True, True)))
    )
    if sampler == "prioritized_backward":
        assert len(updates) == n_updates  # the trainer's post_loss priority update reached it


def test_docstring_examples_run(configs):
    result = doctest.testmod(configs)
    assert result.attempted > 0 and result.failed == 0
