"""compile=true: FusedSteps' written-out step and Adam's update as one torch.compile'd graph.

Not the same bits as the eager steps (inductor reorders arithmetic), so the oracle is the loss
modules' own forward, autograd's backward and ``Adam.step()``, to rounding; a compiled run is
deterministic and resumes as it would have gone on.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from torch._dynamo.utils import counters

from tests.test_fused import batch, learner
from tests.test_trainer import (
    FAST,
    ROOT,
    checkpoint_state,
    config,
    interrupt_after_checkpoint,
    returns,
)
from torchrl_dqbs.train import build, rundir
from torchrl_dqbs.train.fused import FusedSteps
from torchrl_dqbs.train.loop import train
from torchrl_dqbs.train.schema import ConfigError, check
from torchrl_dqbs.train.steps import loss_steps


@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
@pytest.mark.parametrize("weights", [False, True])
def test_compiled_steps_follow_the_loss_modules(weights, loss_function):
    torch._dynamo.reset()
    counters.clear()
    for seed in (0, 1):  # the second instance reuses the first one's graphs, on its own tensors
        net_a, bellman_a, sarsa_a, opt_a, update_a = learner(
            seed, loss_function=loss_function, adam="fused"
        )
        net_b, bellman_b, sarsa_b, opt_b, update_b = learner(
            seed, loss_function=loss_function, adam="fused"
        )
        reference = loss_steps(opt_a)
        compiled = FusedSteps(bellman_b, sarsa_b, net_b, opt_b, compile=True)
        for i in range(12):
            kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
            data_a = batch(21, 100 * seed + i, weights)
            data_b = data_a.clone()
            loss_a = reference(sarsa_a if kind else bellman_a, data_a)
            loss_b = compiled(sarsa_b if kind else bellman_b, data_b)
            torch.testing.assert_close(loss_b, loss_a, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(data_b["td_error"], data_a["td_error"], rtol=1e-5, atol=1e-6)
            for p_a, p_b in zip(net_a.parameters(), net_b.parameters(), strict=True):
                torch.testing.assert_close(p_b, p_a, rtol=1e-5, atol=1e-6)
                for key, value in opt_a.state[p_a].items():
                    torch.testing.assert_close(opt_b.state[p_b][key], value, rtol=1e-5, atol=1e-7)
                    opt_b.state[p_b][key].copy_(value)  # each step from the same state: rounding
                p_b.data.copy_(p_a)  # differences do not compound through Adam
            if kind == 2:
                update_a.step()
                update_b.step()
            if i == 5:  # as a scheduler would: the new rate is an input of the same graph
                for opt in (opt_a, opt_b):
                    opt.param_groups[0]["lr"] = 3e-3
        # the optimizer's own state was stepped in place: its checkpoints hold the compiled run
        assert all(float(opt_b.state[p]["step"]) == 12 for p in net_b.parameters())
        # one graph per loss, compiled by the first instance only
        assert counters["stats"]["unique_graphs"] == 2, (seed, dict(counters["stats"]))


def test_compile_refuses_what_it_does_not_cover():
    net, bellman, sarsa, _, _ = learner()
    sgd = torch.optim.SGD(net.parameters(), lr=1e-2)
    with pytest.raises(ValueError, match=r"compile=True\) covers"):
        FusedSteps(bellman, sarsa, net, sgd, compile=True)
    tanh_net, tanh_bellman, tanh_sarsa, tanh_opt, _ = learner(activation=torch.nn.Tanh)
    with pytest.raises(ValueError, match=r"compile=True\) covers"):
        FusedSteps(tanh_bellman, tanh_sarsa, tanh_net, tanh_opt, compile=True)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ["compile=true", "device=cuda"],
            "compile=true is invalid with device='cuda'|device='cuda' is invalid",
        ),
    ],
)
def test_compile_bad_config(overrides, message, tmp_path):
    with pytest.raises(ConfigError, match=message):
        check(config(*overrides))


def test_compile_alone_selects_the_compiled_fused_step(tmp_path):
    """compile=true works whatever fused says: it compiles train/fused.py's written-out step."""
    cfg = check(config("compile=true", "fused=false"))
    env, _ = build.make_env(cfg.env, 0, "cpu")
    actor = build.make_actor(env, [8])
    *_, step = build.make_learner(cfg, actor, env.action_spec)
    assert isinstance(step, FusedSteps) and step.compiled is not None


def actor_state(run_dir):
    return checkpoint_state(run_dir)["nets"][0]


def test_compiled_run_is_deterministic_and_resumes(tmp_path, monkeypatch):
    args = ["compile=true", "algo=dqbs", "buffer=prioritized", "episodes=6"]
    train(config(*args), tmp_path / "a")
    # another process: its own compilation (or inductor's cache) gives the same run
    subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *FAST, *args, f"hydra.run.dir={tmp_path / 'b'}"],
        check=True,
        capture_output=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert returns(tmp_path / "a") == returns(tmp_path / "b")
    assert all(
        torch.equal(a, b) for a, b in zip(*(actor_state(tmp_path / r).values() for r in "ab"))
    )
    train(config(*args[1:]), tmp_path / "eager")
    # the compiled steps did run: the same run to rounding, not bit for bit
    compiled, eager = (actor_state(tmp_path / run) for run in ("a", "eager"))
    assert any(not torch.equal(compiled[key], eager[key]) for key in eager)
    torch.testing.assert_close(compiled, eager, rtol=1e-3, atol=1e-4)

    interrupt_after_checkpoint(monkeypatch, rundir, 2)
    with pytest.raises(KeyboardInterrupt):
        train(config(*args), tmp_path / "resumed")
    assert len(returns(tmp_path / "resumed")) == 1  # the second row is in its checkpoint
    train(config(*args, "resume=true"), tmp_path / "resumed")
    assert returns(tmp_path / "resumed") == returns(tmp_path / "a")
    resumed, whole = actor_state(tmp_path / "resumed"), actor_state(tmp_path / "a")
    assert all(torch.equal(resumed[key], whole[key]) for key in whole)
    with pytest.raises(ConfigError, match="compile"):  # the steps' arithmetic is part of the run
        train(config(*args[1:], "resume=true"), tmp_path / "resumed")


def test_compile_is_part_of_a_checkpoints_config():
    """The compiled steps round differently: a checkpoint does not resume across them."""
    assert rundir.fingerprint(config("compile=true")) != rundir.fingerprint(config())
