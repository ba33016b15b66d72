"""Tests for torchrl_dqbs.objectives.SARSALoss against hand computations."""

from __future__ import annotations

import doctest
import re
import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical, OneHot
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.objectives.utils import ValueEstimators

import torchrl_dqbs.objectives.sarsa
from torchrl_dqbs.objectives import SARSALoss

torch.set_num_threads(1)

GAMMA = 0.9
N_OBS, N_ACT = 2, 3

W0 = torch.tensor([[1.0, -2.0], [0.5, 3.0], [-1.0, 1.0]])
B0 = torch.tensor([0.1, -0.2, 0.3])
W1 = torch.tensor([[-0.5, 1.0], [2.0, -1.0], [1.5, 0.5]])
B1 = torch.tensor([0.0, 0.4, -0.1])

OBS = torch.tensor([[1.0, 0.0], [0.5, -1.0], [2.0, 1.0]])
NEXT_OBS = torch.tensor([[0.0, 1.0], [1.0, 1.0], [-1.0, 2.0]])
ACTION = torch.tensor([0, 2, 1])
# Row 0: a' = 0 is not greedy at s' (Q(s') = [-1.9, 2.8, 1.3]), so SARSA and
# Q-learning targets differ.
NEXT_ACTION = torch.tensor([0, 1, 2])
REWARD = torch.tensor([[1.0], [-0.5], [2.0]])
# Row 1 terminated; row 2 truncated (done but not terminated): must bootstrap.
DONE = torch.tensor([[False], [True], [True]])
TERMINATED = torch.tensor([[False], [True], [False]])


def make_linear(weight=W0, bias=B0) -> nn.Linear:
    lin = nn.Linear(N_OBS, N_ACT)
    with torch.no_grad():
        lin.weight.copy_(weight)
        lin.bias.copy_(bias)
    return lin


def make_loss(lin=None, space="one-hot", gamma=GAMMA, **kwargs) -> SARSALoss:
    lin = make_linear() if lin is None else lin
    spec = OneHot(N_ACT) if space == "one-hot" else Categorical(N_ACT)
    actor = QValueActor(lin, in_keys=["observation"], spec=spec)
    loss = SARSALoss(actor, **kwargs)
    loss.make_value_estimator(gamma=gamma)
    return loss


def make_data(space="one-hot", action=ACTION, next_action=NEXT_ACTION, **extra):
    if space == "one-hot":
        act = nn.functional.one_hot(action, N_ACT).bool()
        next_act = nn.functional.one_hot(next_action, N_ACT).bool()
    elif space == "categorical":
        act, next_act = action.clone(), next_action.clone()
    else:  # categorical with a trailing singleton dimension
        act, next_act = action.unsqueeze(-1), next_action.unsqueeze(-1)
    td = TensorDict(
        {
            "observation": OBS.clone(),
            "action": act,
            ("next", "observation"): NEXT_OBS.clone(),
            ("next", "action"): next_act,
            ("next", "reward"): REWARD.clone(),
            ("next", "done"): DONE.clone(),
            ("next", "terminated"): TERMINATED.clone(),
        },
        batch_size=[3],
    )
    for key, value in extra.items():
        td.set(key, value)
    return td


def hand_terms(w=W0, b=B0, w_target=None, b_target=None, gamma=GAMMA):
    """Q(s, a) (with grad wrt returned leaves) and the detached SARSA target."""
    w = w.clone().requires_grad_(True)
    b = b.clone().requires_grad_(True)
    w_t = w if w_target is None else w_target
    b_t = b if b_target is None else b_target
    rows = torch.arange(3)
    q_sa = (OBS @ w.T + b)[rows, ACTION]
    next_q = (NEXT_OBS @ w_t.T + b_t)[rows, NEXT_ACTION]
    not_term = (~TERMINATED).squeeze(-1).float()
    target = (REWARD.squeeze(-1) + gamma * not_term * next_q).detach()
    return q_sa, target, (w, b)


def params_grad(loss: SARSALoss):
    p = loss.value_network_params["module", "0", "module"]
    return p["weight"].grad, p["bias"].grad


def test_loss_and_gradient_match_hand_computation():
    loss_mod = make_loss()
    data = make_data()
    out = loss_mod(data)
    out["loss"].backward()

    q_sa, target, (w, b) = hand_terms()
    expected = ((q_sa - target) ** 2).mean()
    expected.backward()
    torch.testing.assert_close(out["loss"], expected.detach())
    grad_w, grad_b = params_grad(loss_mod)
    torch.testing.assert_close(grad_w, w.grad)
    torch.testing.assert_close(grad_b, b.grad)

    # The test is sensitive: letting the gradient flow through the target
    # would give a different gradient.
    w2 = W0.clone().requires_grad_(True)
    rows = torch.arange(3)
    q2 = (OBS @ w2.T + B0)[rows, ACTION]
    nq2 = (NEXT_OBS @ w2.T + B0)[rows, NEXT_ACTION]
    y2 = REWARD.squeeze(-1) + GAMMA * (~TERMINATED).squeeze(-1) * nq2
    ((q2 - y2) ** 2).mean().backward()
    assert not torch.allclose(w2.grad, grad_w)


def test_target_is_sarsa_not_q_learning_and_only_terminated_stops_bootstrap():
    q_sa, target, _ = hand_terms()
    # Explicit hand values of the target, row by row.
    next_q = NEXT_OBS @ W0.T + B0
    expected_target = torch.stack(
        [
            REWARD[0, 0] + GAMMA * next_q[0, 0],  # a' = 0, not the greedy 1
            REWARD[1, 0],  # terminated
            REWARD[2, 0] + GAMMA * next_q[2, 2],  # truncated: still bootstraps
        ]
    )
    torch.testing.assert_close(target, expected_target)
    assert next_q[0].argmax() != NEXT_ACTION[0]

    loss_mod = make_loss(reduction="none")
    data = make_data()
    loss_mod(data)
    torch.testing.assert_close(
        data["td_error"], ((q_sa.detach() - expected_target) ** 2).unsqueeze(-1)
    )

    # Changing s' of the terminated row leaves its loss unchanged; changing
    # s' of the truncated row changes it.
    base = loss_mod(make_data())["loss"]
    moved = make_data()
    moved["next", "observation"][1, 0] += 5.0
    moved["next", "observation"][2, 0] += 5.0
    out = loss_mod(moved)["loss"]
    torch.testing.assert_close(out[:2], base[:2])
    assert not torch.allclose(out[2], base[2])


@pytest.mark.parametrize("other", ["categorical", "categorical-1"])
def test_categorical_and_one_hot_agree(other):
    one_hot_loss = make_loss(space="one-hot")
    cat_loss = make_loss(space="categorical")
    assert one_hot_loss.action_space == "one_hot"
    assert cat_loss.action_space == "categorical"
    d_oh, d_cat = make_data("one-hot"), make_data(other)
    out_oh, out_cat = one_hot_loss(d_oh)["loss"], cat_loss(d_cat)["loss"]
    torch.testing.assert_close(out_oh, out_cat)
    torch.testing.assert_close(d_oh["td_error"], d_cat["td_error"])
    q_sa, target, _ = hand_terms()
    torch.testing.assert_close(out_cat, ((q_sa - target) ** 2).mean().detach())


def test_plain_module_with_action_space_string():
    loss_mod = SARSALoss(make_linear(), action_space="categorical")
    loss_mod.make_value_estimator(gamma=GAMMA)
    q_sa, target, _ = hand_terms()
    out = loss_mod(make_data("categorical"))["loss"]
    torch.testing.assert_close(out, ((q_sa - target) ** 2).mean().detach())


def test_delay_value_false_uses_online_params():
    lin = make_linear()
    loss_mod = make_loss(lin, reduction="none")
    with torch.no_grad():
        lin.weight.copy_(W1)
        lin.bias.copy_(B1)
    data = make_data()
    loss_mod(data)
    q_sa, target, _ = hand_terms(W1, B1)  # target from the new online weights
    torch.testing.assert_close(data["td_error"], ((q_sa - target) ** 2).detach().unsqueeze(-1))


def test_delay_value_true_uses_target_params_and_hard_update():
    lin = make_linear()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loss_mod = make_loss(lin, delay_value=True, reduction="none")
        with torch.no_grad():
            lin.weight.copy_(W1)
            lin.bias.copy_(B1)
        data = make_data()
        loss_mod(data)
    # Prediction from the new online weights, target from the cloned old ones.
    q_sa, target, _ = hand_terms(W1, B1, w_target=W0, b_target=B0)
    torch.testing.assert_close(data["td_error"], ((q_sa - target) ** 2).detach().unsqueeze(-1))
    _, online_target, _ = hand_terms(W1, B1)
    assert not torch.allclose(target, online_target)

    HardUpdate(loss_mod, value_network_update_interval=1).step()
    data = make_data()
    loss_mod(data)
    torch.testing.assert_close(
        data["td_error"], ((q_sa - online_target) ** 2).detach().unsqueeze(-1)
    )


def test_delay_value_true_target_gets_no_gradient():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loss_mod = make_loss(delay_value=True)
        loss_mod(make_data())["loss"].backward()
        for p in loss_mod.target_value_network_params.values(True, True):
            assert p.grad is None
    q_sa, target, (w, b) = hand_terms()
    ((q_sa - target) ** 2).mean().backward()
    torch.testing.assert_close(params_grad(loss_mod)[0], w.grad)


@pytest.mark.parametrize("loss_function", ["l2", "l1", "smooth_l1"])
def test_td_error_is_squared_td_error_per_row(loss_function):
    loss_mod = make_loss(loss_function=loss_function)
    data = make_data()
    loss_mod(data)
    q_sa, target, _ = hand_terms()
    assert data["td_error"].shape == (3, 1)
    assert not data["td_error"].requires_grad
    torch.testing.assert_close(data["td_error"], ((q_sa - target) ** 2).detach().unsqueeze(-1))


def _smooth_l1(x):
    return torch.where(x.abs() < 1, 0.5 * x**2, x.abs() - 0.5)


@pytest.mark.parametrize(
    "loss_function, per_row",
    [
        ("l2", lambda d: d**2),
        ("l1", lambda d: d.abs()),
        ("smooth_l1", _smooth_l1),
    ],
)
@pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
def test_loss_functions_and_reductions_match_hand_values(loss_function, per_row, reduction):
    loss_mod = make_loss(loss_function=loss_function, reduction=reduction)
    q_sa, target, _ = hand_terms()
    delta = (q_sa - target).detach()
    # Needed for smooth_l1 to exercise both of its branches.
    assert (delta.abs() < 1).any() and (delta.abs() >= 1).any()
    rows = per_row(delta)
    expected = {"none": rows, "mean": rows.mean(), "sum": rows.sum()}[reduction]
    out = loss_mod(make_data())["loss"]
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected)


@pytest.mark.parametrize("weight_shape", [(3,), (3, 1)])
def test_priority_weight_weighting(weight_shape):
    w = torch.tensor([0.5, 1.0, 0.25])
    q_sa, target, _ = hand_terms()
    rows = ((q_sa - target) ** 2).detach()
    data = make_data(priority_weight=w.reshape(weight_shape))

    # TorchRL's weighted mean (LossModule._reduce_loss, as in DQNLoss).
    out = make_loss()(data.clone())["loss"]
    torch.testing.assert_close(out, (w * rows).sum() / w.sum())
    # Weights normalised to mean one: that is mean(w * per-row loss).
    w_n = w / w.mean()
    out_n = make_loss()(make_data(priority_weight=w_n.reshape(weight_shape)))["loss"]
    torch.testing.assert_close(out_n, (w_n * rows).mean())
    out_sum = make_loss(reduction="sum")(data.clone())["loss"]
    torch.testing.assert_close(out_sum, (w * rows).sum())
    out_none = make_loss(reduction="none")(data.clone())["loss"]
    torch.testing.assert_close(out_none, w * rows)
    # Opting out ignores them.
    out_off = make_loss(use_prioritized_weights=False)(data.clone())["loss"]
    torch.testing.assert_close(out_off, rows.mean())


def test_matches_dqn_loss_when_next_action_is_greedy():
    """With a' = argmax Q(s', .) the SARSA target is the DQN target."""
    greedy = (NEXT_OBS @ W0.T + B0).argmax(-1)
    w = torch.tensor([0.5, 1.0, 0.25])
    data = make_data(next_action=greedy, priority_weight=w)
    sarsa_data, dqn_data = data.clone(), data.clone()
    sarsa = make_loss()
    dqn = DQNLoss(
        QValueActor(make_linear(), in_keys=["observation"], spec=OneHot(N_ACT)),
        delay_value=False,
    )
    dqn.make_value_estimator(gamma=GAMMA)
    out_s, out_d = sarsa(sarsa_data)["loss"], dqn(dqn_data)["loss"]
    torch.testing.assert_close(out_s, out_d)
    torch.testing.assert_close(sarsa_data["td_error"], dqn_data["td_error"])
    out_s.backward()
    out_d.backward()
    for a, b in zip(sarsa.parameters(), dqn.parameters()):
        torch.testing.assert_close(a.grad, b.grad)


def test_gamma_from_value_estimator():
    loss_mod = make_loss(gamma=0.5, reduction="none")
    data = make_data()
    loss_mod(data)
    q_sa, target, _ = hand_terms(gamma=0.5)
    torch.testing.assert_close(data["td_error"], ((q_sa - target) ** 2).detach().unsqueeze(-1))
    default = SARSALoss(QValueActor(make_linear(), in_keys=["observation"], spec=OneHot(N_ACT)))
    assert default.value_estimator.__class__.__name__ == "TD0Estimator"
    with pytest.raises(TypeError, match="make_value_estimator"):
        SARSALoss(make_linear(), action_space="one-hot", gamma=0.9)
    with pytest.raises(NotImplementedError):
        default.make_value_estimator(ValueEstimators.TDLambda, gamma=0.9)


def test_keys_and_set_keys():
    loss_mod = make_loss()
    assert loss_mod.out_keys == ["loss"]
    assert loss_mod.tensor_keys.priority == "td_error"
    for key in [
        "action",
        ("next", "action"),
        "observation",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "done"),
        ("next", "terminated"),
    ]:
        assert key in loss_mod.in_keys
    assert len(loss_mod.in_keys) == len(set(loss_mod.in_keys))

    loss_mod.set_keys(action="act", priority="prio")
    assert ("next", "act") in loss_mod.in_keys
    data = make_data()
    data.rename_key_("action", "act")
    data.rename_key_(("next", "action"), ("next", "act"))
    out = loss_mod(data)["loss"]
    q_sa, target, _ = hand_terms()
    torch.testing.assert_close(out, ((q_sa - target) ** 2).mean().detach())
    assert "prio" in data.keys() and "td_error" not in data.keys()


def test_set_keys_after_the_estimator_reaches_it():
    # The estimator is built first: the new reward and terminated keys must reach it.
    loss_mod = make_loss()
    loss_mod.set_keys(reward="r", terminated="term")
    data = make_data()
    data.rename_key_(("next", "reward"), ("next", "r"))
    data.rename_key_(("next", "terminated"), ("next", "term"))
    out = loss_mod(data)["loss"]
    q_sa, target, _ = hand_terms()
    torch.testing.assert_close(out, ((q_sa - target) ** 2).mean().detach())
    assert ("next", "r") in loss_mod.in_keys and ("next", "reward") not in loss_mod.in_keys


def test_kwargs_call_without_tensordict():
    loss_mod = make_loss(space="categorical")
    out = loss_mod(
        observation=OBS,
        action=ACTION,
        next_observation=NEXT_OBS,
        next_action=NEXT_ACTION,
        next_reward=REWARD,
        next_done=DONE,
        next_terminated=TERMINATED,
    )
    q_sa, target, _ = hand_terms()
    torch.testing.assert_close(out, ((q_sa - target) ** 2).mean().detach())


def test_missing_next_action_raises_key_error():
    data = make_data()
    del data["next", "action"]
    with pytest.raises(KeyError, match=r"\('next', 'action'\).*BackwardSampler"):
        make_loss()(data)


def test_missing_action_raises_key_error():
    data = make_data()
    del data["action"]
    with pytest.raises(KeyError, match="'action'"):
        make_loss()(data)


def test_next_action_shape_mismatch_raises_value_error():
    data = make_data("categorical")
    data["next", "action"] = NEXT_ACTION.unsqueeze(-1)  # [3, 1] vs [3]
    with pytest.raises(ValueError, match=r"\('next', 'action'\)"):
        make_loss(space="categorical")(data)


def test_wrong_space_raises_value_error_naming_key():
    # Categorical actions fed to a one-hot loss.
    with pytest.raises(ValueError, match="'action'"):
        make_loss(space="one-hot")(make_data("categorical"))
    # One-hot actions fed to a categorical loss.
    with pytest.raises(ValueError, match="'action'"):
        make_loss(space="categorical")(make_data("one-hot"))


def test_reward_shape_mismatch_raises_value_error():
    data = make_data()
    data["next", "reward"] = REWARD.squeeze(-1)
    with pytest.raises(ValueError, match=r"\('next', 'reward'\)"):
        make_loss()(data)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match=r"'l2'.*'l1'.*'smooth_l1'"):
        make_loss(loss_function="huber")
    with pytest.raises(ValueError, match="reduction"):
        make_loss(reduction="max")
    with pytest.raises(ValueError, match="one-hot"):
        SARSALoss(make_linear(), action_space="binary")


@pytest.mark.parametrize("key", ["action", ("next", "action")])
@pytest.mark.parametrize("row", [[1, 1, 1], [0, 0, 0], [0.5, 0.5, 0.0], [2.0, 0.0, 0.0]])
def test_one_hot_action_that_is_not_one_hot_is_refused(key, row):
    # Each would weigh several (or no) action values into Q(s, a) without a word.
    data = make_data()
    data[key] = data[key].float()
    data[key][1] = torch.tensor(row, dtype=torch.float32)
    message = rf"{re.escape(repr(key))} has a row that is not one-hot"
    with pytest.raises(ValueError, match=message) as refused:
        make_loss()(data)
    assert "\n" not in str(refused.value)


def test_empty_batch_is_refused():
    data = make_data()[:0]
    with pytest.raises(ValueError, match="empty batch") as refused:
        make_loss()(data)
    assert "\n" not in str(refused.value)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_priority_weights_summing_to_zero_are_refused(reduction):
    data = make_data(priority_weight=torch.zeros(3))
    with pytest.raises(ValueError, match="'priority_weight' sums to 0") as refused:
        make_loss(reduction=reduction)(data)
    assert "\n" not in str(refused.value)
    # one positive weight is a weighted mean of that row alone
    w = torch.tensor([0.0, 2.0, 0.0])
    out = make_loss()(make_data(priority_weight=w))["loss"]
    q_sa, target, _ = hand_terms()
    torch.testing.assert_close(out, ((q_sa - target)[1] ** 2).detach())


def test_docstring_examples_run():
    result = doctest.testmod(
        torchrl_dqbs.objectives.sarsa,
        optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
        verbose=False,
    )
    assert result.attempted > 0
    assert result.failed == 0
