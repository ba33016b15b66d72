"""FusedSteps runs exactly the loss modules' arithmetic: bitwise-equal losses, td_error, weights;
FusedEGreedyPolicy picks exactly the actions of QValueActor + EGreedyModule; the default
(fused=auto) runs them where they cover the run, and its runs are the public path's, bit for bit."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss

from tests.test_trainer import checkpoint_state, config, interrupt_after_checkpoint, returns
from torchrl_dqbs import SARSALoss
from torchrl_dqbs.train import build, rundir
from torchrl_dqbs.train.build import make_target_update
from torchrl_dqbs.train.fused import (
    FusedEGreedyPolicy,
    FusedSteps,
    uses_written_out,
    written_out_refusal,
)
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import ConfigError, check
from torchrl_dqbs.train.steps import lane_network, loss_steps


def learner(
    seed=0,
    activation=nn.ReLU,
    loss_function="l2",
    adam="foreach",
    num_cells=(16, 16),
    reduction="mean",
):
    torch.manual_seed(seed)
    spec = OneHot(3)
    net = MLP(in_features=4, out_features=3, num_cells=list(num_cells), activation_class=activation)
    actor = QValueActor(net, in_keys=["observation"], spec=spec)
    losses = {"action_space": spec, "loss_function": loss_function, "reduction": reduction}
    bellman = DQNLoss(actor, delay_value=True, **losses)
    sarsa = SARSALoss(actor, **losses)
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2, **{adam: True})
    return net, bellman, sarsa, optimizer, make_target_update(bellman)


def batch(b, seed, weights):
    g = torch.Generator().manual_seed(seed)
    action = nn.functional.one_hot(torch.randint(3, (b,), generator=g), 3)
    next_action = nn.functional.one_hot(torch.randint(3, (b,), generator=g), 3)
    terminated = torch.rand(b, 1, generator=g) < 0.3
    data = TensorDict(
        {
            "observation": torch.randn(b, 4, generator=g),
            "action": action,
            ("next", "observation"): torch.randn(b, 4, generator=g),
            ("next", "action"): next_action,
            ("next", "reward"): torch.randn(b, 1, generator=g),
            ("next", "terminated"): terminated,
            ("next", "done"): terminated | (torch.rand(b, 1, generator=g) < 0.2),
        },
        batch_size=[b],
    )
    if weights:
        data["priority_weight"] = torch.rand(b, generator=g)
    return data


# ReLU with l2 or smooth_l1 (and a net of one Linear layer): the written-out backward pass
# (with fused Adam: the direct kernel call); Tanh: autograd's. Each against the loss modules'
# forward + backward + optimizer.step().
@pytest.mark.parametrize(
    "activation,loss_function,num_cells",
    [
        (nn.ReLU, "l2", (16, 16)),
        (nn.ReLU, "smooth_l1", (16, 16)),
        (nn.ReLU, "l2", ()),
        (nn.Tanh, "l2", (16, 16)),
    ],
)
@pytest.mark.parametrize("adam", ["foreach", "fused"])
@pytest.mark.parametrize("weights", [False, True])
def test_fused_steps_equal_loss_module_steps_bitwise(
    weights, adam, activation, loss_function, num_cells
):
    net_a, bellman_a, sarsa_a, opt_a, update_a = learner(
        0, activation, loss_function, adam, num_cells
    )
    net_b, bellman_b, sarsa_b, opt_b, update_b = learner(
        0, activation, loss_function, adam, num_cells
    )
    reference, fused = loss_steps(opt_a), FusedSteps(bellman_b, sarsa_b, net_b, opt_b)
    assert (fused.layers is not None) == (activation is nn.ReLU)
    optimizer_steps = []
    step = opt_b.step
    opt_b.step = lambda: optimizer_steps.append(1) or step()
    for i in range(12):
        kind = i % 3  # Bellman, SARSA, SARSA: one DQBS iteration
        data_a = batch(21, i, weights)
        data_b = data_a.clone()
        loss_a = reference(sarsa_a if kind else bellman_a, data_a)
        loss_b = fused(sarsa_b if kind else bellman_b, data_b)
        assert torch.equal(loss_a, loss_b), i
        assert torch.equal(data_a["td_error"], data_b["td_error"]), i
        for p_a, p_b in zip(net_a.parameters(), net_b.parameters()):
            assert torch.equal(p_a.grad, p_b.grad), i
            assert torch.equal(p_a, p_b), i
        if kind == 2:  # an episode end: the target copy reaches the fused target net
            update_a.step()
            update_b.step()
    # fused Adam on the written-out path: optimizer.step() only makes the state, at step 1
    direct = adam == "fused" and activation is nn.ReLU
    assert len(optimizer_steps) == (1 if direct else 12)
    for name, p in fused.target_net.named_parameters():
        assert torch.equal(p, dict(net_b.named_parameters())[name])


@pytest.mark.parametrize("loss_function", ["l2", "smooth_l1"])
@pytest.mark.parametrize("weights", [False, True])
def test_lanes_step_as_their_single_runs_bitwise(weights, loss_function):
    """A network of lanes trained on [lanes, rows] batches: every lane's loss, td_error and
    parameters are bitwise those of its own network trained on its rows alone."""
    seeds = [0, 1, 2]
    singles = [learner(seed, loss_function=loss_function, adam="fused") for seed in seeds]
    steps = [FusedSteps(b, s, net, opt) for net, b, s, opt, _ in singles]
    lane_nets = [copy.deepcopy(net) for net, *_ in singles]
    lanes = lane_network(lane_nets)
    spec = OneHot(3)
    actor = QValueActor(lanes, in_keys=["observation"], spec=spec)
    bellman = DQNLoss(actor, delay_value=True, action_space=spec, loss_function=loss_function)
    sarsa = SARSALoss(actor, action_space=spec, loss_function=loss_function)
    for loss in (bellman, sarsa):
        loss.make_value_estimator(gamma=0.9)
    lane_steps = FusedSteps(
        bellman, sarsa, lanes, torch.optim.Adam(lanes.parameters(), lr=1e-2, fused=True)
    )
    assert lane_steps.lanes and lane_steps.layers is not None
    # the lanes' networks are the lane network's parameters, not copies
    assert {id(p) for n in lane_nets for p in n.parameters()} == {id(p) for p in lanes.parameters()}
    for i in range(12):
        kind = i % 3
        data = [batch(21, 100 * i + lane, weights) for lane in range(len(seeds))]
        stacked = torch.stack([d.clone() for d in data])  # [lanes, rows]
        lane_loss = lane_steps(sarsa if kind else bellman, stacked)
        for lane, ((net, b, s, *_), step) in enumerate(zip(singles, steps)):
            assert torch.equal(step(s if kind else b, data[lane]), lane_loss[lane]), (i, lane)
            assert torch.equal(data[lane]["td_error"], stacked[lane]["td_error"]), (i, lane)
            for p_single, p_lane in zip(
                net.parameters(), lane_nets[lane].parameters(), strict=True
            ):
                assert torch.equal(p_single, p_lane), (i, lane)


def test_fused_adam_kernel_call_leaves_hooked_optimizers_to_their_step():
    _, bellman, sarsa, optimizer, _ = learner(adam="fused")
    fused = FusedSteps(bellman, sarsa, bellman.value_network[0].module, optimizer)
    hook_calls = []
    optimizer.register_step_pre_hook(lambda *_: hook_calls.append(1))
    for i in range(4):
        fused(bellman, batch(21, i, weights=False))
    assert len(hook_calls) == 4  # every step went through optimizer.step(), hooks and all


def test_fused_refuses_what_it_does_not_cover():
    net, bellman, sarsa, optimizer, _ = learner()
    double = DQNLoss(
        bellman.value_network, delay_value=True, double_dqn=True, action_space="one-hot"
    )
    with pytest.raises(ValueError, match="FusedSteps covers"):
        FusedSteps(double, sarsa, net, optimizer)


@pytest.mark.parametrize(
    "overrides, written_out",
    [
        ((), True),  # fused=auto: the written-out steps and policy where they cover the run
        (("algo=dqn", "buffer=prioritized", "env=acrobot"), True),
        (("fused=false",), False),  # the public path, the oracle
        (("buffer=paper_prioritized",), False),  # a weighted sum: the public path
        (("buffer=paper_prioritized", "fused=false"), False),
    ],
)
def test_the_default_picks_the_written_out_steps_where_they_cover_the_run(
    overrides, written_out, tmp_path
):
    cfg = config(*overrides)
    cfg = check(cfg)
    assert uses_written_out(cfg) is written_out
    env, _ = build.make_env(cfg.env, 0, cfg.device)
    actor = build.make_actor(env, cfg.network.num_cells)
    *_, step = build.make_learner(cfg, actor, env.action_spec)
    policy, _ = build.make_policy(actor, 0.5, uses_written_out(cfg))
    assert isinstance(step, FusedSteps) is written_out
    assert isinstance(policy.module, FusedEGreedyPolicy) is written_out
    if written_out:  # the written-out backward pass, eagerly
        assert step.layers is not None and step.compiled is None


def test_the_written_out_steps_are_for_cpu_only():
    assert written_out_refusal(config()) is None
    for device in ("cuda", "cuda:1"):
        cfg = config(f"device={device}")
        assert written_out_refusal(cfg) == f"device={device!r}: their bits are tested on CPU only"
        assert not uses_written_out(cfg)  # fused=auto runs the public path there


@pytest.mark.parametrize(
    "overrides",
    [
        ("fused=true", "buffer=paper_prioritized"),
        ("fused=true", "buffer=paper_prioritized", "seed=[1,2]"),  # lanes, alike
    ],
)
def test_fused_true_is_refused_where_the_written_out_steps_do_not_cover_the_run(
    overrides, tmp_path
):
    message = (
        "fused=true is invalid with buffer=paper_prioritized: the paper code's loss is a "
        "weighted sum, and the written-out steps cover mean-reduced losses; use fused=auto or "
        "fused=false."
    )
    run = train_lanes if any(o.startswith("seed=[") for o in overrides) else train
    with pytest.raises(ConfigError) as err:
        run(config(*overrides), tmp_path)
    assert str(err.value) == message
    assert not any(tmp_path.rglob("eval.csv"))


@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
@pytest.mark.parametrize("buffer", ["random", "prioritized"])
@pytest.mark.parametrize("algo", ["dqn", "dqbs"])
def test_the_default_run_is_the_public_paths_bitwise(algo, buffer, env, tmp_path):
    """The default (written-out steps and policy) against the public path (the loss modules,
    loss.backward(), optimizer.step(), QValueActor + EGreedyModule): the same eval.csv and the
    same final parameters, Adam's state and target network, bit for bit."""
    args = [f"algo={algo}", f"buffer={buffer}", f"env={env}", "episodes=6"]
    if env == "acrobot":  # two 500-step episodes, one evaluation
        args += ["frames=1000"]
    train(config(*args, "fused=false"), tmp_path / "public")
    train(config(*args), tmp_path / "default")
    assert returns(tmp_path / "public") == returns(tmp_path / "default")
    public, default = (checkpoint_state(tmp_path / run) for run in ("public", "default"))
    assert checkpoint_state(tmp_path / "public", "run")["iterations"] > 50  # it trained
    for a, b in (
        (public["nets"][0], default["nets"][0]),
        (public["target_params"], default["target_params"]),
    ):
        assert a.keys() == b.keys() and all(torch.equal(a[name], b[name]) for name in a)
    for a, b in zip(
        public["optimizer"]["state"].values(), default["optimizer"]["state"].values(), strict=True
    ):
        assert all(torch.equal(a[k], b[k]) for k in a), a.keys()


@pytest.mark.parametrize("batch_shape", [(), (5,)])
@pytest.mark.parametrize(
    "exploration_type", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC]
)
def test_fused_policy_picks_the_actions_of_qvalue_actor_and_egreedy(batch_shape, exploration_type):
    spec = OneHot(3)
    net = MLP(in_features=4, out_features=3, num_cells=[16], activation_class=nn.ReLU)
    actor = QValueActor(net, in_keys=["observation"], spec=spec)
    exploration = EGreedyModule(spec, eps_init=1.0, eps_end=1.0, annealing_num_steps=1)
    reference = TensorDictSequential(actor, exploration)
    fused = TensorDictModule(FusedEGreedyPolicy(net, exploration), ["observation"], ["action"])
    g = torch.Generator().manual_seed(0)
    explored = 0
    with set_exploration_type(exploration_type):
        for step in range(300):
            exploration.eps.fill_((0.0, 0.3, 1.0)[step % 3])  # the policy reads eps per call
            observation = torch.randn(*batch_shape, 4, generator=g)
            actions = []
            for policy in (reference, fused):
                torch.manual_seed(step)
                td = TensorDict({"observation": observation}, batch_size=batch_shape)
                actions.append(policy(td)["action"])
            assert actions[0].dtype == actions[1].dtype
            assert torch.equal(actions[0], actions[1]), step
            explored += int(
                (
                    actions[0]
                    != QValueActor(net, spec=spec)(
                        TensorDict({"observation": observation}, batch_size=batch_shape)
                    )["action"]
                ).any()
            )
    # the exploration branch was taken (or, deterministic, never)
    assert (explored > 20) == (exploration_type is ExplorationType.RANDOM)


def test_fused_policy_refuses_what_it_does_not_cover():
    net = MLP(in_features=4, out_features=3, num_cells=[16])
    with pytest.raises(ValueError, match="one-hot action spec"):
        FusedEGreedyPolicy(net, EGreedyModule(Categorical(3), eps_init=0.5, eps_end=0.5))


def test_a_written_out_checkpoint_resumes_on_the_public_path(tmp_path, monkeypatch):
    """A checkpoint written by the default (written-out) steps resumes under fused=false and
    ends as an uninterrupted default run: the same bits either way."""
    args = ["algo=dqbs", "buffer=prioritized", "episodes=6"]
    train(config(*args), tmp_path / "whole")
    interrupt_after_checkpoint(monkeypatch, rundir, 2)
    with pytest.raises(KeyboardInterrupt):
        train(config(*args), tmp_path / "resumed")
    train(config(*args, "resume=true", "fused=false"), tmp_path / "resumed")
    assert returns(tmp_path / "resumed") == returns(tmp_path / "whole")
