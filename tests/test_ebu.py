"""Episodic Backward Update: EBULoss's targets against hand computations, EpisodeBackwardSampler's
stream of whole episodes (write seam, ring wrap-around, overwrites, lanes, resume), and
``python train.py algo=ebu``."""

from __future__ import annotations

import copy
import doctest
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer
from torchrl.modules import MLP, QValueActor
from torchrl.objectives import DQNLoss

from torchrl_dqbs.objectives import EBULoss, ebu
from torchrl_dqbs.samplers import EpisodeBackwardSampler, episode
from torchrl_dqbs.train import rundir
from torchrl_dqbs.train.loop import train
from torchrl_dqbs.train.schema import ConfigError, check
from torchrl_dqbs.train.steps import gradient_step

ROOT = Path(__file__).resolve().parents[1]

GAMMA = 0.9
# The target network's Q(s, .) of a tabular Q (Q(s, a) = W[a, s]), states 0..3:
TABLE = torch.tensor([[0.0, 0.0], [0.2, 0.6], [0.4, 0.1], [0.5, 0.3]])


# --- the loss -------------------------------------------------------------------------


def tabular_loss(beta: float) -> tuple[EBULoss, nn.Linear]:
    """EBULoss on Q(s, a) = W[a, s], its target network TABLE and its online network zero, so
    that the squared TD error of a row is its target squared."""
    net = nn.Linear(4, 2, bias=False)
    with torch.no_grad():
        net.weight.copy_(TABLE.T)
    spec = OneHot(2)
    actor = QValueActor(TensorDictModule(net, ["observation"], ["action_value"]), spec=spec)
    loss = EBULoss(actor, beta=beta, action_space=spec, reduction="none")
    loss.make_value_estimator(gamma=GAMMA)
    with torch.no_grad():
        net.weight.zero_()  # the target network keeps TABLE
    return loss, net


def episode_rows(terminated: bool, first_stream: int = 0) -> TensorDict:
    """The episode s0 -a0=0-> s1 -a1=1-> s2 -a2=0-> s3, rewards 0, 0, 1, as its backward
    pass hands it out: t = 2, 1, 0; it terminates at s3 or is truncated there."""
    t = torch.tensor([2, 1, 0])
    actions = torch.tensor([0, 1, 0])
    eye, one_hot = torch.eye(4), nn.functional.one_hot
    end = torch.tensor([[True], [False], [False]])
    return TensorDict(
        {
            "observation": eye[t],
            "action": one_hot(actions[t], 2),
            ("next", "observation"): eye[t + 1],
            ("next", "action"): one_hot(actions[(t + 1).clamp(max=2)], 2),  # t = 2: its own
            ("next", "reward"): (t == 2).float().unsqueeze(-1),
            ("next", "done"): end,
            ("next", "terminated"): end & terminated,
            "backward_start": t == 2,
            "stream_index": torch.arange(first_stream, first_stream + 3),
        },
        [3],
    )


# By hand, gamma 0.9, Q~(s1) = [0.2, 0.6], Q~(s2) = [0.4, 0.1], Q~(s3) = [0.5, 0.3], rows t = 2, 1, 0.
# beta = 0.5, terminated: y2 = 1; Q~(s2)[a2=0] <- 0.5 * 1 + 0.5 * 0.4 = 0.7, y1 = 0.9 * 0.7 = 0.63;
# Q~(s1)[a1=1] <- 0.5 * 0.63 + 0.5 * 0.6 = 0.615, y0 = 0.9 * 0.615 = 0.5535.
# beta = 0.5, truncated: y2 = 1 + 0.9 * 0.5 = 1.45; Q~(s2)[0] <- 0.725 + 0.2 = 0.925, y1 = 0.8325;
# Q~(s1)[1] <- 0.41625 + 0.3 = 0.71625, y0 = 0.644625.
# beta = 0 (DQN): y2 = 1, y1 = 0.9 * 0.4 = 0.36, y0 = 0.9 * 0.6 = 0.54.
# beta = 1: Q~[a_{t+1}] <- y_{t+1}, so y_t = r_t + gamma * max(y_{t+1}, max_{a != a_{t+1}} Q~[a]):
# y2 = 1, y1 = 0.9 * max(1, Q~(s2)[1] = 0.1) = 0.9, y0 = 0.9 * max(0.9, Q~(s1)[0] = 0.2) = 0.81.
HAND = {
    (0.5, True): [1.0, 0.63, 0.5535],
    (0.5, False): [1.45, 0.8325, 0.644625],
    (0.0, True): [1.0, 0.36, 0.54],
    (1.0, True): [1.0, 0.9, 0.81],
}


def targets(loss: EBULoss, batch: TensorDict) -> torch.Tensor:
    loss(batch)
    return batch["td_error"].squeeze(-1).sqrt()  # the online Q is zero and the targets >= 0


@pytest.mark.parametrize(("beta", "terminated"), list(HAND))
def test_the_targets_are_the_hand_computed_recursion(beta, terminated):
    loss, _ = tabular_loss(beta)
    got = targets(loss, episode_rows(terminated))
    torch.testing.assert_close(got, torch.tensor(HAND[beta, terminated]))
    assert float(loss.last_target) == pytest.approx(HAND[beta, terminated][-1])


def test_beta_0_is_torchrls_dqn_target():
    """beta=0 mixes nothing in: the targets are DQNLoss's r + gamma * max_a Q~(s', a), on a
    random net and random rows whose episode boundaries the loss restarts at."""
    torch.manual_seed(0)
    spec = OneHot(3)
    net = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 3))
    actor = QValueActor(TensorDictModule(net, ["observation"], ["action_value"]), spec=spec)
    ebu_loss = EBULoss(actor, beta=0.0, action_space=spec, reduction="none")
    dqn = DQNLoss(actor, delay_value=True, action_space=spec, reduction="none")
    for loss in (ebu_loss, dqn):
        loss.make_value_estimator(gamma=GAMMA)
    rows = 12
    end = torch.rand(rows, 1) < 0.3
    batch = TensorDict(
        {
            "observation": torch.randn(rows, 4),
            "action": spec.rand([rows]),
            ("next", "observation"): torch.randn(rows, 4),
            ("next", "action"): spec.rand([rows]),
            ("next", "reward"): torch.randn(rows, 1),
            ("next", "done"): end,
            ("next", "terminated"): end,
            "backward_start": torch.arange(rows) % 5 == 0,
            "stream_index": torch.arange(rows),
        },
        [rows],
    )
    ebu_loss(batch)
    expected = batch["td_error"].clone()
    dqn(batch)
    torch.testing.assert_close(expected, batch["td_error"])


def test_an_episode_split_over_minibatches_continues_its_recursion():
    """Rows t = 2, 1 in one call and t = 0 in the next give the targets of one call."""
    loss, _ = tabular_loss(0.5)
    batch = episode_rows(True)
    first, second = batch[:2].clone(), batch[2:].clone()
    got = torch.cat([targets(loss, first), targets(loss, second)])
    torch.testing.assert_close(got, torch.tensor(HAND[0.5, True]))


def test_lanes_carry_their_own_recursion_and_state_dict_carries_it():
    """A [lanes, rows] batch: each lane's targets are its own episode's, its boundary value its
    own, and a fresh loss loaded with the state_dict continues every lane as the original."""
    loss, _ = tabular_loss(0.5)
    lanes = torch.stack([episode_rows(True), episode_rows(False)])
    torch.testing.assert_close(targets(loss, lanes[:, :1].clone()), torch.tensor([[1.0], [1.45]]))
    fresh, _ = tabular_loss(0.5)
    fresh.load_state_dict(loss.state_dict())
    assert fresh.last_target.shape == (2,)
    for module in (loss, fresh):
        got = targets(module, lanes[:, 1:].clone())
        torch.testing.assert_close(got, torch.tensor([HAND[0.5, True][1:], HAND[0.5, False][1:]]))


def test_a_minibatch_that_does_not_follow_the_last_one_is_refused():
    loss, _ = tabular_loss(0.5)
    batch = episode_rows(True)
    with pytest.raises(ValueError, match="holds no target of the row before it"):
        loss(batch[1:].clone())  # continues an episode the loss has not seen
    loss(batch[:2].clone())
    with pytest.raises(ValueError, match="the last row the loss saw was 1"):
        loss(episode_rows(True, first_stream=5)[2:].clone())
    gap = batch.clone()
    gap["stream_index"] = torch.tensor([0, 1, 3])
    with pytest.raises(ValueError, match="do not follow one another"):
        loss(gap)
    with pytest.raises(KeyError, match="'backward_start'"):
        loss(batch.exclude("backward_start"))
    with pytest.raises(KeyError, match="'terminated'"):
        loss(batch.exclude(("next", "terminated")))


@pytest.mark.parametrize("beta", [-0.1, 1.5, float("nan"), True, "0.5"])
def test_a_bad_beta_is_refused_in_one_line(beta):
    net = nn.Linear(4, 2)
    actor = QValueActor(TensorDictModule(net, ["observation"], ["action_value"]), spec=OneHot(2))
    with pytest.raises(ValueError, match=r"^EBULoss: beta must be a number in \[0, 1\]") as err:
        EBULoss(actor, beta=beta, action_space=OneHot(2))
    assert len(str(err.value).splitlines()) == 1


# --- the sampler ------------------------------------------------------------------------


def transitions(lengths: list[int], first_id: int = 0, running: int = 0) -> TensorDict:
    """Episodes of ``lengths`` and then ``running`` steps of one not finished; transition i
    has action ``first_id + i``."""
    total = sum(lengths) + running
    done = torch.zeros(total, 1, dtype=torch.bool)
    done[torch.tensor(lengths, dtype=torch.long).cumsum(0) - 1] = True
    return TensorDict(
        {"action": torch.arange(first_id, first_id + total), ("next", "done"): done}, [total]
    )


def buffer(capacity: int, seed: int = 0, ndim: int = 1) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity, ndim=ndim),
        sampler=EpisodeBackwardSampler(),
        generator=torch.Generator().manual_seed(seed),
        dim_extend=0,
    )


def passes(rb: TensorDictReplayBuffer, calls: int, rows: int) -> list[list[int]]:
    """The stream of ``calls`` samples cut into its backward passes (as action lists),
    checking that every row follows the one before in its episode."""
    stream = [rb.sample(rows) for _ in range(calls)]
    found = []
    for batch in stream:
        for action, following, start in zip(
            batch["action"].tolist(), batch["next", "action"].tolist(), batch["backward_start"]
        ):
            if start:
                found.append([action])
                assert following == action  # a pass start has no successor to read
            else:
                assert following == found[-1][-1]  # the successor is the row before
                found[-1].append(action)
    return found


def test_whole_episodes_last_first_each_drawn_uniformly():
    rb = buffer(100)
    rb.extend(transitions([3, 5, 2], running=4))  # ids 10..13: an episode still running
    found = passes(rb, 200, 7)
    episodes = [[2, 1, 0], [7, 6, 5, 4, 3], [9, 8]]
    assert all(p in episodes for p in found[:-1])  # never the running one (ids 10..13)
    assert any(e[: len(found[-1])] == found[-1] for e in episodes)  # the last, cut short
    counts = [found[:-1].count(e) for e in episodes]
    assert min(counts) > 0.25 * len(found)  # uniform over episodes (1/3 each), not over rows


def test_across_the_ring_s_wrap_around_and_never_a_partly_overwritten_episode():
    """Capacity 10, episodes of 4, 3 and 5 written: the last one wraps to slots 0-1 and
    overwrote the first one's first half, whose remaining steps 2, 3 are never handed out."""
    rb = buffer(10)
    rb.extend(transitions([4, 3, 5]))
    found = passes(rb, 100, 4)
    assert {tuple(p) for p in found[:-1]} == {(6, 5, 4), (11, 10, 9, 8, 7)}
    assert not {2, 3} & {a for p in found for a in p}


def test_across_the_write_seam_of_a_storage_filled_in_pieces():
    """Episodes written a few steps at a time: an episode split over writes is one, and the
    newest, unfinished one is not drawn while a finished one is stored."""
    rb = buffer(100)
    data = transitions([4, 6], running=3)
    for part in data.split([3, 5, 5]):
        rb.extend(part)
    found = passes(rb, 30, 5)
    assert {tuple(p) for p in found[:-1]} == {(3, 2, 1, 0), (9, 8, 7, 6, 5, 4)}


def test_before_any_episode_finishes_it_walks_the_one_running():
    rb = buffer(100)
    rb.extend(transitions([], running=5))
    batch = rb.sample(7)
    assert batch["action"].tolist() == [4, 3, 2, 1, 0, 4, 3]
    assert batch["backward_start"].tolist() == [True, False, False, False, False, True, False]


def test_a_write_over_the_episode_being_handed_out_ends_it():
    """Capacity 8: an episode of 2 (slots 0-1), one of 5 (slots 2-6), one step running (7). The
    finished 5 is handed out from its end; a write over slot 0 leaves it, a write over its first
    step (slot 2) ends it before that step is read."""
    rb = buffer(8)
    rb.extend(transitions([2, 5], running=1))  # slot 0 is the oldest of a full storage
    assert rb.sample(2)["action"].tolist() == [6, 5]
    rb.extend(transitions([], first_id=8, running=1))  # slot 0
    assert rb.sample(2)["action"].tolist() == [4, 3]
    rb.extend(transitions([], first_id=9, running=2))  # slots 1, 2: step 2 is gone
    batch = rb.sample(3)
    assert bool(batch["backward_start"][0]) and 2 not in batch["action"].tolist()


def test_lane_storages_hand_out_each_lanes_own_episodes():
    """An ndim=2 [time, lanes] storage: episodes run down a lane's own column."""
    rb = buffer(2 * 10, ndim=2)
    lane0, lane1 = transitions([2, 4], running=1), transitions([5], first_id=100, running=2)
    rb.extend(torch.stack([lane0, lane1], 1))
    found = passes(rb, 60, 3)
    assert {tuple(p) for p in found[:-1]} == {(1, 0), (5, 4, 3, 2), (104, 103, 102, 101, 100)}


def test_state_dict_resumes_mid_episode_as_uninterrupted():
    rb = buffer(100, seed=3)
    rb.extend(transitions([7, 9, 4, 6]))
    rb.sample(5)  # mid-episode
    state = rb.state_dict()
    assert state["_sampler"]["episode"] is not None
    whole = [rb.sample(5)["index"].tolist() for _ in range(6)]
    resumed = buffer(100, seed=99)
    resumed.load_state_dict(state)
    assert [resumed.sample(5)["index"].tolist() for _ in range(6)] == whole


def test_dumps_and_loads_resume_mid_episode(tmp_path):
    rb = buffer(100, seed=3)
    rb.extend(transitions([7, 9, 4, 6]))
    rb.sample(5)
    rb.dumps(tmp_path)
    whole = [rb.sample(5)["index"].tolist() for _ in range(6)]
    resumed = buffer(100, seed=99)
    resumed.loads(tmp_path)
    assert [resumed.sample(5)["index"].tolist() for _ in range(6)] == whole


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"backward_steps": 3}, "backward_steps must be 1, got 3"),
        ({"backward_steps": True}, "backward_steps must be 1, got True"),
        ({"end_key": None}, "end_key=None leaves no episode end"),
        ({"end_key": "done", "end_keys": ["done"]}, "end_key and end_keys are exclusive"),
    ],
)
def test_bad_sampler_arguments_are_refused_in_one_line(kwargs, message):
    with pytest.raises(ValueError, match=message) as err:
        EpisodeBackwardSampler(**kwargs)
    assert len(str(err.value).splitlines()) == 1


def test_a_storage_without_end_flags_is_refused():
    rb = buffer(10)
    rb.extend(TensorDict({"action": torch.arange(4)}, [4]))
    with pytest.raises(ValueError, match="holds none of the end keys"):
        rb.sample(2)


def test_the_examples_run():
    for module in (ebu, episode):
        result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0


@pytest.mark.slow
def test_a_compiled_gradient_step_follows_the_eager_one():
    """compile=true: successive minibatches' losses and TD errors (the recursion carried from
    one to the next) are the eager step's to float rounding."""
    torch.manual_seed(0)
    net = MLP(in_features=4, out_features=2, num_cells=[16], activation_class=nn.ReLU)
    steps = []
    for module in (net, copy.deepcopy(net)):
        spec = OneHot(2)
        actor = QValueActor(module, in_keys=["observation"], spec=spec)
        loss = EBULoss(actor, action_space=spec, reduction="none")
        loss.make_value_estimator(gamma=GAMMA)
        steps.append((loss, torch.optim.Adam(actor.parameters(), lr=1e-2)))
    eager = gradient_step(steps[0][1])
    compiled = gradient_step(steps[1][1], compile=True)
    data = transitions([5, 9, 4])
    rows = data.numel()
    data["action"] = nn.functional.one_hot(data["action"] % 2, 2)
    data["observation"] = torch.randn(rows, 4)
    data["next", "observation"] = torch.randn(rows, 4)
    data["next", "reward"] = torch.randn(rows, 1)
    data["next", "terminated"] = data["next", "done"].clone()
    rb = buffer(100)
    rb.extend(data)
    for _ in range(6):
        batch = rb.sample(4)
        e, c = batch.clone(), batch.clone()
        torch.testing.assert_close(compiled(steps[1][0], c), eager(steps[0][0], e))
        torch.testing.assert_close(c["td_error"], e["td_error"])


# --- the trainer --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("seed", ["1", "[1,2]"])
def test_train_py_algo_ebu_runs(seed, tmp_path, eval_rows):
    """One seed, and a seed list (EpisodeBackwardSampler lanes do not batch: one run a seed)."""
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "train.py"),
            "algo=ebu",
            "env=cartpole",
            "episodes=2",
            "eval.interval=1",
            f"seed={seed}",
            "progress=false",
            f"hydra.run.dir={tmp_path}",
        ],
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    dirs = [tmp_path] if seed == "1" else [tmp_path / "seed=1", tmp_path / "seed=2"]
    for run_dir in dirs:
        assert [int(r["episode"]) for r in eval_rows(run_dir)] == [1, 2]


@pytest.mark.slow
def test_a_resumed_ebu_run_equals_the_uninterrupted_one(
    tmp_path, checkpoint_state, config, interrupt_after_checkpoint, returns
):
    """The checkpoint carries the sampler's episode in progress and the loss's boundary target."""
    overrides = ["algo=ebu", "episodes=8"]
    progress = train(config(*overrides), tmp_path / "whole")
    assert progress.iterations > 0
    interrupt_after_checkpoint(rundir, 2)
    with pytest.raises(KeyboardInterrupt):
        train(config(*overrides), tmp_path / "cut")
    (carried,) = checkpoint_state(tmp_path / "cut")["losses"]
    assert int(carried["last_stream_index"]) >= 0
    train(config(*overrides, "resume=true"), tmp_path / "cut")
    assert returns(tmp_path / "cut") == returns(tmp_path / "whole")


@pytest.mark.parametrize("buffer_name", ["prioritized", "paper_prioritized"])
def test_algo_ebu_with_a_prioritized_buffer_is_refused_in_one_line(buffer_name, config):
    with pytest.raises(ConfigError) as err:
        check(config("algo=ebu", f"buffer={buffer_name}"))
    assert str(err.value).startswith(f"buffer.alpha=0.5 is invalid with buffer={buffer_name}")
    assert "EpisodeBackwardSampler, which has no priorities" in str(err.value)
    assert len(str(err.value).splitlines()) == 1
