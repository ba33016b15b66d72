"""FusedSteps runs exactly the loss modules' arithmetic: bitwise-equal losses, td_error, weights."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss

from torchrl_dqbs import SARSALoss
from torchrl_dqbs.fused import FusedSteps, loss_steps
from torchrl_dqbs.trainer import make_target_update
from tests.test_trainer import config, returns
from torchrl_dqbs.trainer import train


def learner(seed=0):
    torch.manual_seed(seed)
    spec = OneHot(3)
    net = MLP(in_features=4, out_features=3, num_cells=[16, 16], activation_class=nn.ReLU)
    actor = QValueActor(net, in_keys=["observation"], spec=spec)
    bellman = DQNLoss(actor, delay_value=True, action_space=spec)
    sarsa = SARSALoss(actor, action_space=spec)
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2, foreach=True)
    return net, bellman, sarsa, optimizer, make_target_update(bellman)


def batch(b, seed, weights):
    g = torch.Generator().manual_seed(seed)
    action = nn.functional.one_hot(torch.randint(3, (b,), generator=g), 3)
    next_action = nn.functional.one_hot(torch.randint(3, (b,), generator=g), 3)
    terminated = torch.rand(b, 1, generator=g) < 0.3
    data = TensorDict({
        "observation": torch.randn(b, 4, generator=g),
        "action": action,
        ("next", "observation"): torch.randn(b, 4, generator=g),
        ("next", "action"): next_action,
        ("next", "reward"): torch.randn(b, 1, generator=g),
        ("next", "terminated"): terminated,
        ("next", "done"): terminated | (torch.rand(b, 1, generator=g) < 0.2),
    }, batch_size=[b])
    if weights:
        data["priority_weight"] = torch.rand(b, generator=g)
    return data


@pytest.mark.parametrize("weights", [False, True])
def test_fused_steps_equal_loss_module_steps_bitwise(weights):
    net_a, bellman_a, sarsa_a, opt_a, update_a = learner()
    net_b, bellman_b, sarsa_b, opt_b, update_b = learner()
    reference, fused = loss_steps(opt_a), FusedSteps(bellman_b, sarsa_b, net_b, opt_b)
    for i in range(12):
        kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
        data_a = batch(21, i, weights)
        data_b = data_a.clone()
        loss_a = reference(sarsa_a if kind else bellman_a, data_a)
        loss_b = fused(sarsa_b if kind else bellman_b, data_b)
        assert torch.equal(loss_a, loss_b), i
        assert torch.equal(data_a["td_error"], data_b["td_error"]), i
        for p_a, p_b in zip(net_a.parameters(), net_b.parameters()):
            assert torch.equal(p_a, p_b), i
        if kind == 2:  # an episode end: the target copy reaches the fused target net
            update_a.step()
            update_b.step()
    target = bellman_b.target_value_network_params.data.flatten_keys()
    for (name, p), key in zip(fused.target_net.named_parameters(), sorted(target.keys())):
        assert torch.equal(p, dict(net_b.named_parameters())[name])


def test_fused_refuses_what_it_does_not_cover():
    net, bellman, sarsa, optimizer, _ = learner()
    double = DQNLoss(bellman.value_network, delay_value=True, double_dqn=True, action_space="one-hot")
    with pytest.raises(ValueError, match="FusedSteps covers"):
        FusedSteps(double, sarsa, net, optimizer)


@pytest.mark.parametrize("buffer", ["random", "prioritized"])
def test_trainer_update_fused_equals_modules(buffer, tmp_path):
    train(config("fused=false", f"buffer={buffer}", "episodes=6"), tmp_path / "modules")
    train(config("fused=true", f"buffer={buffer}", "episodes=6"), tmp_path / "fused")
    assert returns(tmp_path / "modules") == returns(tmp_path / "fused")
