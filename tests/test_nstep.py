"""n-step DQN (``algo=nstep_dqn``): TorchRL's ``MultiStepTransform`` as the buffer's
``algo.transform``, ``DQNLoss`` bootstrapping by each row's ``steps_to_next_obs``; its targets
by hand, its stored rows against the env's one-step transitions (single runs and lanes), its
carried steps across a checkpoint, and a transform the schema refuses."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import OneHot
from torchrl.modules import QValueActor

from torchrl_dqbs.train import build, loop, rundir
from torchrl_dqbs.train.build import make_buffer, make_losses
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import ConfigError, check

N = 3  # conf/algo/nstep_dqn.yaml's n_steps
NSTEP = ["algo=nstep_dqn", "episodes=6", "eval.interval=2"]

# -- the target on a hand-written stream ------------------------------------------------------

STATES, TERMINAL, CUT = 22, 20, 21  # one-hot observations; 20 and 21 end episodes A and B
# Three episodes of (observation, next observation, reward, terminated, truncated): A ends
# terminated at its 5th step (in 20), B truncated at its 4th (in 21), C runs on.
STREAM = [
    (0, 1, 1.0, False, False),
    (1, 2, 2.0, False, False),
    (2, 3, 3.0, False, False),
    (3, 4, 4.0, False, False),
    (4, TERMINAL, 5.0, True, False),
    (5, 6, 1.0, False, False),
    (6, 7, 1.0, False, False),
    (7, 8, 2.0, False, False),
    (8, CUT, 2.0, False, True),
    (9, 10, 3.0, False, False),
    (10, 11, 3.0, False, False),
    (11, 12, 3.0, False, False),
    (12, 13, 3.0, False, False),
    (13, 14, 3.0, False, False),
]
# max_a Q(s, a) of the target network (Q(s, 1) = V[s] - 2); 0 elsewhere. V[20] = 1000 would
# show in a target that bootstraps from a terminal observation.
V = {3: 8.0, 4: 16.0, 8: 24.0, 12: 48.0, 13: 56.0, TERMINAL: 1000.0, CUT: 40.0}
# By hand, gamma = 0.5, one row per step but C's last 3, which wait for their successors:
# (steps, next observation, terminated, truncated, target)
EXPECTED = [
    (3, 3, False, False, 1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 8),  # 3.75
    (3, 4, False, False, 2 + 0.5 * 3 + 0.25 * 4 + 0.125 * 16),  # 6.5
    (3, TERMINAL, True, False, 3 + 0.5 * 4 + 0.25 * 5),  # 6.25: terminal, no bootstrap
    (2, TERMINAL, True, False, 4 + 0.5 * 5),  # 6.5
    (1, TERMINAL, True, False, 5.0),
    (3, 8, False, False, 1 + 0.5 * 1 + 0.25 * 2 + 0.125 * 24),  # 5.0
    (3, CUT, False, True, 1 + 0.5 * 2 + 0.25 * 2 + 0.125 * 40),  # 7.5: truncated, bootstraps
    (2, CUT, False, True, 2 + 0.5 * 2 + 0.25 * 40),  # 13.0
    (1, CUT, False, True, 2 + 0.5 * 40),  # 22.0
    (3, 12, False, False, 3 + 0.5 * 3 + 0.25 * 3 + 0.125 * 48),  # 11.25
    (3, 13, False, False, 3 + 0.5 * 3 + 0.25 * 3 + 0.125 * 56),  # 12.25
]


def one_hot(states) -> torch.Tensor:
    return nn.functional.one_hot(torch.tensor(states), STATES).float()


def stream(actions: list[int]) -> TensorDict:
    """``STREAM`` as a collector writes it, ``[time]``, with one-hot actions."""
    obs, next_obs, reward, terminated, truncated = zip(*STREAM)
    flag = lambda x: torch.tensor(x).unsqueeze(-1)  # noqa: E731
    return TensorDict(
        {
            "observation": one_hot(obs),
            "action": nn.functional.one_hot(torch.tensor(actions), 2).float(),
            "next": {
                "observation": one_hot(next_obs),
                "reward": torch.tensor(reward).unsqueeze(-1),
                "terminated": flag(terminated),
                "truncated": flag(truncated),
                "done": flag(terminated) | flag(truncated),
            },
        },
        [len(STREAM)],
    )


@pytest.mark.parametrize("writes", [[1], [4, 1, 2], [len(STREAM)]])
def test_the_trained_on_target_is_the_hand_computed_n_step_target(writes, config):
    """The buffer and loss the trainer builds for algo=nstep_dqn, written in chunks (the
    transform carries its last steps across writes); the target a gradient step trains on
    (from the gradient of DQNLoss's squared error at each row's Q(s, a)) is the hand's."""
    cfg = check(config("algo=nstep_dqn", "gamma=0.5", "batch_size=1"))
    rb = make_buffer(cfg, [0])
    actions = [t % 2 for t in range(len(STREAM))]
    data, start, i = stream(actions), 0, 0
    while start < len(STREAM):
        size = writes[i % len(writes)]
        rb.extend(data[start : start + size])
        start, i = start + size, i + 1

    table = torch.zeros(2, STATES)
    for s, v in V.items():
        table[:, s] = torch.tensor([v, v - 2])
    net = nn.Linear(STATES, 2, bias=False)
    with torch.no_grad():
        net.weight.copy_(table)
    (loss,) = make_losses(cfg, QValueActor(net, in_keys=["observation"], spec=OneHot(2)))
    rows = rb[:]
    assert len(rows) == len(EXPECTED)
    loss(rows.clone())["loss"].sum().backward()  # rows: (Q(s, a) - y) ** 2, y detached

    states = rows["observation"].argmax(-1)
    taken = rows["action"].argmax(-1)
    q = net.weight.detach()[taken, states]
    target = q - net.weight.grad[taken, states] / 2  # d/dQ (Q - y) ** 2 = 2 (Q - y)
    assert states.tolist() == list(range(len(EXPECTED)))
    assert taken.tolist() == actions[: len(EXPECTED)]
    assert rows["steps_to_next_obs"].tolist() == [e[0] for e in EXPECTED]
    assert rows["next", "observation"].argmax(-1).tolist() == [e[1] for e in EXPECTED]
    assert rows["next", "terminated"].squeeze(-1).tolist() == [e[2] for e in EXPECTED]
    assert rows["next", "truncated"].squeeze(-1).tolist() == [e[3] for e in EXPECTED]
    assert target.tolist() == pytest.approx([e[4] for e in EXPECTED], abs=1e-5)


# -- the trainer's stored rows against the env's transitions --------------------------------


def n_step_rows(steps: TensorDict, gamma: float) -> TensorDict:
    """By hand: each of ``steps`` (one lane's one-step transitions in time order) as its
    n-step row, but the last ``N``, which the transform still holds."""
    reward = steps["next", "reward"].squeeze(-1).tolist()
    done = steps["next", "done"].squeeze(-1).tolist()
    rows = []
    for t in range(len(steps) - N):
        k = next((j + 1 for j in range(N) if done[t + j]), N)  # up to the episode's end
        last = steps[t + k - 1]
        rows.append(
            {
                "observation": steps[t]["observation"],
                "action": steps[t]["action"],
                "reward": sum(gamma**j * reward[t + j] for j in range(k)),
                "steps": k,
                "next_observation": last["next", "observation"],
                "terminated": bool(last["next", "terminated"]),
            }
        )
    return rows


def assert_rows(stored: TensorDict, steps: TensorDict, gamma: float) -> None:
    expected = n_step_rows(steps, gamma)
    assert len(stored) == len(expected) > 0
    for row, e in zip(stored, expected):
        assert torch.equal(row["observation"], e["observation"])
        assert torch.equal(row["action"], e["action"])
        assert row["next", "reward"].item() == pytest.approx(e["reward"], rel=1e-6)
        assert row["steps_to_next_obs"].item() == e["steps"]
        assert torch.equal(row["next", "observation"], e["next_observation"])
        assert bool(row["next", "terminated"]) == e["terminated"]


def record(monkeypatch) -> tuple[list, list]:
    """Records every batch the trainer stores (as the collector gave it) and the job's parts."""
    batches, jobs = [], []
    store, train_loop = build.Parts.store, loop.train_loop

    def recorded_store(parts, data):
        batches.append(data.clone())
        store(parts, data)

    def recorded_loop(job):
        jobs.append(job.parts)
        train_loop(job)

    monkeypatch.setattr(build.Parts, "store", recorded_store)
    monkeypatch.setattr(loop, "train_loop", recorded_loop)
    return batches, jobs


def test_stored_rows_are_the_n_step_sums_of_the_env_rewards(tmp_path, monkeypatch, config):
    batches, jobs = record(monkeypatch)
    progress = train(config("algo=nstep_dqn", "episodes=4"), tmp_path)
    steps = torch.cat(batches)
    assert len(steps) == progress.frames and int(steps["next", "done"].sum()) == 4
    assert_rows(jobs[0].rb[:], steps, 0.99)


@pytest.mark.parametrize("buffer", ["random", "prioritized"])
def test_each_lane_stores_its_own_n_step_rows(buffer, tmp_path, monkeypatch, config):
    """Lanes (seed=[1,2]): each lane's rows of the [time, lanes] storage are its own stream's
    n-step rows, nothing mixed across lanes; with prioritized replay too."""
    batches, jobs = record(monkeypatch)
    progress = train_lanes(config("algo=nstep_dqn", "seed=[1,2]", f"buffer={buffer}"), tmp_path)
    assert all(p.iterations > 0 for p in progress)
    steps = torch.cat([b.reshape(2, -1) for b in batches], 1)  # [lanes, time]
    stored = jobs[0].rb.storage[:]  # [time, lanes]
    for lane in range(2):
        assert_rows(stored[:, lane], steps[lane], 0.99)
    # the lanes ran apart: their episodes end at other steps
    assert not torch.equal(steps[0]["next", "done"], steps[1]["next", "done"])


# -- resume --------------------------------------------------------------------------------------


def test_resumed_run_equals_uninterrupted(
    tmp_path, monkeypatch, config, interrupt_after_checkpoint, returns
):
    """Killed after its first checkpoint and resumed: the same stored rows (the transform's held
    steps came back with the checkpoint) and the same eval.csv."""
    _, jobs = record(monkeypatch)
    train(config(*NSTEP), tmp_path / "whole")
    interrupt_after_checkpoint(rundir, 1)
    with pytest.raises(KeyboardInterrupt):
        train(config(*NSTEP), tmp_path / "resumed")
    train(config(*NSTEP, "resume=true"), tmp_path / "resumed")
    whole, _, resumed = (parts.rb[:] for parts in jobs)
    assert len(whole) == len(resumed) > 0
    assert (whole == resumed).all()
    assert returns(tmp_path / "resumed") == returns(tmp_path / "whole")


@pytest.mark.slow
def test_resumed_lanes_equal_uninterrupted(
    tmp_path, monkeypatch, config, interrupt_after_checkpoint, returns
):
    _, jobs = record(monkeypatch)
    args = [*NSTEP, "seed=[1,2]"]
    train_lanes(config(*args), tmp_path / "whole")
    interrupt_after_checkpoint(rundir, 2)
    with pytest.raises(KeyboardInterrupt):
        train_lanes(config(*args), tmp_path / "resumed")
    train_lanes(config(*args, "resume=true"), tmp_path / "resumed")
    whole, _, resumed = (parts.rb.storage[:] for parts in jobs)
    assert whole.shape == resumed.shape and len(whole) > 0
    assert (whole == resumed).all()
    for seed in (1, 2):
        assert returns(tmp_path / "resumed" / f"seed={seed}") == returns(
            tmp_path / "whole" / f"seed={seed}"
        )


# -- the schema ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "target", ["torchrl.objectives.DQNLoss", "torchrl.envs.transforms.NoSuchTransform"]
)
def test_a_transform_that_is_not_a_transform_is_refused_in_one_line(target, config):
    with pytest.raises(ConfigError) as error:
        check(config("algo=nstep_dqn", f"algo.transform._target_={target}"))
    assert str(error.value) == (
        f"algo.transform._target_='{target}' is invalid: the import path of a Transform class "
        "(e.g. torchrl.envs.transforms.MultiStepTransform)."
    )
