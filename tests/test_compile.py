"""compile=true: the gradient step (loss module, backward, optimizer step) under torch.compile,
as TorchRL's sota-implementations/dqn compiles its update: the same algorithm to rounding."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import OneHot
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss

from torchrl_dqbs import SARSALoss
from torchrl_dqbs.train.loop import train
from torchrl_dqbs.train.schema import check
from torchrl_dqbs.train.steps import gradient_step

pytestmark = pytest.mark.slow  # each test pays for torch.compile first


def learner(net):
    spec = OneHot(2)
    actor = QValueActor(net, in_keys=["observation"], spec=spec)
    bellman = DQNLoss(actor, delay_value=True, action_space=spec, reduction="none")
    sarsa = SARSALoss(actor, action_space=spec, reduction="none")
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.99)
    return bellman, sarsa, torch.optim.Adam(actor.parameters(), lr=1e-2)


def batch(rows: int, seed: int, weights: bool) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    action = torch.nn.functional.one_hot(torch.randint(2, (rows,), generator=g), 2)
    done = torch.rand(rows, 1, generator=g) < 0.2
    data = TensorDict(
        {
            "observation": torch.randn(rows, 4, generator=g),
            "action": action,
            ("next", "observation"): torch.randn(rows, 4, generator=g),
            ("next", "action"): action.flip(-1),
            ("next", "reward"): torch.randn(rows, 1, generator=g),
            ("next", "done"): done,
            ("next", "terminated"): done,
        },
        batch_size=[rows],
    )
    if weights:
        data["priority_weight"] = torch.rand(rows, generator=g) + 0.5
    return data


@pytest.mark.parametrize("weights", [False, True])
def test_compiled_steps_follow_the_eager_steps(weights):
    """Six steps of one DQBS schedule (Bellman, SARSA, SARSA): the compiled step's losses,
    td_errors and parameters are the eager step's to float rounding."""
    torch.manual_seed(0)
    net = MLP(in_features=4, out_features=2, num_cells=[16], activation_class=torch.nn.ReLU)
    eager, compiled = learner(net), learner(copy.deepcopy(net))
    eager_step = gradient_step(eager[2])
    compiled_step = gradient_step(compiled[2], compile=True)
    for i in range(6):
        e, c = batch(21, i, weights), batch(21, i, weights)
        kind = 1 if i % 3 else 0
        torch.testing.assert_close(compiled_step(compiled[kind], c), eager_step(eager[kind], e))
        torch.testing.assert_close(c["td_error"], e["td_error"])
    for p_eager, p_compiled in zip(eager[0].parameters(), compiled[0].parameters()):
        torch.testing.assert_close(p_compiled, p_eager)


def test_a_compiled_run_trains_and_is_deterministic(tmp_path, config, eval_rows):
    cfg = check(config("compile=true", "episodes=2", "eval.interval=1"))
    train(cfg, tmp_path / "a")
    train(cfg, tmp_path / "b")
    rows = eval_rows(tmp_path / "a")
    assert [r["episode"] for r in rows] == ["1", "2"]
    assert [r["return"] for r in rows] == [r["return"] for r in eval_rows(tmp_path / "b")]
