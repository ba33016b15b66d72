"""The trainer end to end, the DQBS schedule on a chain MDP, determinism, resume, bad input."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss

from torchrl_dqbs import BackwardSampler, SARSALoss
from torchrl_dqbs.schedule import dqbs_iteration, iteration_batches
from torchrl_dqbs.train.build import build, seeded_env, wrap_env
from torchrl_dqbs.train.loop import evaluate, train
from torchrl_dqbs.train.schema import ConfigError, check
from torchrl_dqbs.train.steps import gradient_step

ROOT = Path(__file__).resolve().parents[1]
ALGOS = sorted(p.stem for p in (ROOT / "conf" / "algo").glob("*.yaml"))


# --- end to end ---------------------------------------------------------------


# an algorithm with a sampler of its own draws without the buffer's priorities (algo=ebu): the
# schema refuses it with a prioritized buffer (tests/test_ebu.py)
OWN_SAMPLER = {a for a in ALGOS if OmegaConf.load(ROOT / "conf" / "algo" / f"{a}.yaml").sampler}


@pytest.mark.parametrize(
    ("algo", "buffer"),
    [
        # -m "not slow" trains each algorithm with random replay
        pytest.param(algo, buffer, marks=() if buffer == "random" else pytest.mark.slow)
        for algo in ALGOS
        for buffer in ("random", "prioritized", "paper_prioritized")
        if buffer == "random" or algo not in OWN_SAMPLER
    ],
)
def test_every_algo_and_buffer_trains(algo, buffer, tmp_path, checkpoint_state, config, eval_rows):
    progress = train(config(f"algo={algo}", f"buffer={buffer}"), tmp_path)
    rows = eval_rows(tmp_path)
    assert [int(r["episode"]) for r in rows] == [2, 4]
    assert progress.episode == 4 and progress.iterations > 0
    assert int(rows[-1]["frames"]) == progress.frames
    first, second = (float(r["return"]) for r in rows)
    assert float(rows[1]["return_smoothed"]) == pytest.approx(0.3 * second + 0.7 * first)
    assert checkpoint_state(tmp_path, "run")["progress"][0]["episode"] == 4
    assert (tmp_path / "train").is_dir()  # the TorchRL logger's output


@pytest.mark.slow
def test_paper_prioritized_evicts_and_is_deterministic(tmp_path, config, eval_rows, returns):
    """The paper code's buffer rule, with a buffer small enough to evict from."""
    cfg = config("buffer=paper_prioritized", "buffer.size=40", "episodes=6")
    train(cfg, tmp_path / "a")
    train(cfg, tmp_path / "b")
    assert returns(tmp_path / "a") == returns(tmp_path / "b")
    assert int(eval_rows(tmp_path / "a")[-1]["frames"]) > 40  # the buffer filled and evicted


@pytest.mark.slow
def test_same_seed_same_eval_csv(tmp_path, config, returns):
    cfg = config("buffer=prioritized", "episodes=6")
    train(cfg, tmp_path / "a")
    train(cfg, tmp_path / "b")
    assert returns(tmp_path / "a") == returns(tmp_path / "b")
    train(config("buffer=prioritized", "episodes=6", "seed=1"), tmp_path / "c")
    assert returns(tmp_path / "c") != returns(tmp_path / "a")


@pytest.mark.parametrize(
    "env",
    [
        "cartpole",
        pytest.param("acrobot", marks=pytest.mark.slow),
        pytest.param("mountaincar", marks=pytest.mark.slow),
    ],
)
def test_evaluate_equals_torchrl_greedy_rollout(env, config):
    """An evaluation's return is the mean over its episodes of TorchRL's greedy rollout of the
    actor, each episode seeded as the evaluation's (evaluation n, episode i: n * episodes + i)."""
    cfg = check(config(f"env={env}", "network.num_cells=[8]", "eval.episodes=2"))
    for net_seed in range(3):
        parts = build(cfg, [net_seed])
        seeded = seeded_env(cfg.env, net_seed + cfg.eval.seed_offset)
        oracle_env = wrap_env(seeded, "cpu")
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            seeded.episode = 4  # evaluation 2 of 2 episodes each
            oracle = []
            for _ in range(2):
                rollout = oracle_env.rollout(100_000, parts.actor, break_when_any_done=True)
                reward = rollout["next", "reward"].reshape(-1).double()
                oracle.append(
                    float(
                        (reward * 0.999 ** torch.arange(reward.numel(), dtype=torch.float64)).sum()
                    )
                )
        rng = torch.get_rng_state()
        assert evaluate(parts, [0], [2], 0.999) == [pytest.approx(sum(oracle) / 2, rel=1e-12)]
        assert torch.equal(torch.get_rng_state(), rng)  # evaluation leaves training's RNG alone
        parts.collector.shutdown()


def test_backward_steps_1_is_dqn(tmp_path, config, returns):
    for buffer in ("random", "prioritized"):
        train(config("algo=dqn", f"buffer={buffer}"), tmp_path / f"dqn-{buffer}")
        train(
            config("algo=dqbs", "backward_steps=1", f"buffer={buffer}"), tmp_path / f"dqbs-{buffer}"
        )
        assert returns(tmp_path / f"dqn-{buffer}") == returns(tmp_path / f"dqbs-{buffer}")


@pytest.mark.slow
def test_killed_at_random_points_and_resumed_equals_uninterrupted(
    tmp_path, config, eval_rows, fast_overrides, returns
):
    """SIGKILL at several random instants, resume=true each time: nothing torn, nothing lost."""
    args = ["algo=dqbs", "buffer=prioritized", "episodes=15", "eval.interval=3"]
    train(config(*args), tmp_path / "whole")
    run_dir = tmp_path / "killed"
    command = [
        sys.executable,
        str(ROOT / "train.py"),
        *fast_overrides,
        *args,
        f"hydra.run.dir={run_dir}",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    rng = random.Random(0)
    kills, deadline = 0, time.monotonic() + 150
    while kills < 4 and time.monotonic() < deadline:
        resume = ["resume=auto"] if kills else []
        process = subprocess.Popen(
            [*command, *resume], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            process.wait(timeout=rng.uniform(1.0, 4.0))  # imports take about a second
            break  # finished before the kill
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGKILL)
            process.wait()
            kills += 1
    assert kills >= 1, "at least one kill must land mid-run"
    final = subprocess.run([*command, "resume=auto"], env=env, capture_output=True, text=True)
    assert final.returncode == 0, final.stderr[-2000:]
    lines = (run_dir / "eval.csv").read_text().splitlines()
    assert lines[0] == "episode,frames,return,return_smoothed,wall_s"
    assert all(len(line.split(",")) == 5 for line in lines)  # no torn row
    episodes = [int(r["episode"]) for r in eval_rows(run_dir)]
    assert episodes == sorted(set(episodes))  # no duplicated row
    assert returns(run_dir) == returns(tmp_path / "whole")


# --- the schedule on a chain MDP ----------------------------------------------

N_STATES = 4  # 0 -> 1 -> 2 -> 3 (terminal); reward 1 on the last transition


def chain_mdp_buffer(sampler, episodes=1):
    """A deterministic chain: transition t goes s_t = t -> t + 1, action t % 2."""
    t = torch.arange(N_STATES - 1).repeat(episodes)
    eye = torch.eye(N_STATES)
    last = t == N_STATES - 2
    data = TensorDict(
        {
            "observation": eye[t],
            "action": nn.functional.one_hot(t % 2, 2),
            ("next", "observation"): eye[t + 1],
            ("next", "reward"): last.float().unsqueeze(-1),
            ("next", "done"): last.unsqueeze(-1),
            ("next", "terminated"): last.unsqueeze(-1),
        },
        batch_size=[t.numel()],
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), sampler=sampler, generator=torch.Generator().manual_seed(0)
    )
    rb.extend(data)
    return rb


def tabular_q():
    """Q(s, a) = W[a, s]: a step on one state leaves the others untouched."""
    net = nn.Linear(N_STATES, 2, bias=False)
    nn.init.zeros_(net.weight)
    spec = OneHot(2)
    actor = QValueActor(TensorDictModule(net, ["observation"], ["action_value"]), spec=spec)
    bellman = DQNLoss(actor, delay_value=True, action_space=spec, reduction="none")
    bellman.make_value_estimator(gamma=0.9)
    sarsa = SARSALoss(actor, action_space=spec, reduction="none")
    sarsa.make_value_estimator(gamma=0.9)
    return net, bellman, sarsa, torch.optim.SGD(net.parameters(), lr=0.5)


def test_chain_rows_are_the_known_transitions():
    rb = chain_mdp_buffer(BackwardSampler(backward_steps=3), episodes=2)
    batches = list(iteration_batches(rb, 3, 10, chain=True))
    assert [b.shape[0] for b in batches] == [10, 10, 10]
    for j in (1, 2):
        for c in range(10):
            row, later = batches[j][c], batches[j - 1][c]
            s = int(row["observation"].argmax())
            # (s, a, r, s', a') of the chain MDP's transition s -> s + 1
            assert int(row["action"].argmax()) == s % 2
            assert int(row["next", "observation"].argmax()) == s + 1
            assert float(row["next", "reward"]) == float(s + 1 == N_STATES - 1)
            assert int(row["next", "action"].argmax()) == (s + 1) % 2
            if not bool(row["chain_restart"]):
                assert int(later["observation"].argmax()) == s + 1


@pytest.mark.parametrize("algo", ["dqn", "backward_dqn"])
def test_dqbs_moves_start_value_further_than_dqn(algo):
    moved = {}
    for name in (algo, "dqbs"):
        sampler = (
            BackwardSampler(backward_steps=3)
            if name != "dqn"
            else BackwardSampler(backward_steps=1)
        )
        rb = chain_mdp_buffer(sampler)
        net, bellman, sarsa, optimizer = tabular_q()
        losses = (
            [bellman] if name == "dqn" else [bellman] + [sarsa if name == "dqbs" else bellman] * 2
        )
        rows = 90 // len(losses)
        dqbs_iteration(rb, losses, rows, gradient_step(optimizer), chain=name != "dqn")
        moved[name] = float(net.weight[0, 0].detach())  # Q(start, its action)
    # one DQN / BackwardDQN iteration cannot reach the start state: its target
    # max Q_target(s1) is still 0; SARSA carries the fresh Q(s2) back two steps
    assert moved[algo] == 0.0
    assert moved["dqbs"] > 0.0


# --- bad input ------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, key",
    [
        ("backward_steps=0", "backward_steps"),
        ("batch_size=2", "batch_size"),  # < backward_steps (3)
        ("episodes=0", "episodes"),
        ("buffer.size=0", "buffer.size"),
        ("lr=0", "lr"),
        ("lr=-1e-3", "lr"),
        ("gamma=0", "gamma"),
        ("gamma=1.5", "gamma"),
        ("eval.interval=0", "eval.interval"),
        ("eval.episodes=0", "eval.episodes"),
        ("eval.gamma=2", "eval.gamma"),
        ("backward_steps=2.5", "backward_steps"),
        ("exploration.eps_init=1.5", "exploration.eps_init"),
        ("exploration.eps_end=0.9", "exploration.eps_init"),  # end above init
        ("exploration.eps_decay=0", "exploration.eps_decay"),
        ("device=tpu", "device"),
        ("resume=maybe", "resume"),
        ("frames_per_batch=0", "frames_per_batch"),
        ("updates_per_batch=0", "updates_per_batch"),
        ("updates_per_batch=1.5", "updates_per_batch"),
        ("target_update_interval=0", "target_update_interval"),
        ("frames=0", "frames"),
        ("exploration.annealing_frames=0", "exploration.annealing_frames"),
        ("env.id=NoSuchEnv-v0", "env.id"),
        ("logger.backend=stdout", "logger.backend"),
        # a value of the wrong type (lr=fast, compile=maybe) is refused while Hydra composes:
        # tests/test_schema.py
    ],
)
def test_invalid_setting_names_its_key(override, key, tmp_path, config):
    with pytest.raises(ConfigError, match=rf"^{key}="):
        check(config(override))


@pytest.mark.parametrize(
    "override, key",
    [
        ("buffer.alpha=-0.1", "buffer.alpha"),
        ("buffer.beta=-1", "buffer.beta"),
        ("buffer.eps=0", "buffer.eps"),
    ],
)
def test_invalid_prioritized_setting(override, key, tmp_path, config):
    with pytest.raises(ConfigError, match=rf"^{key}="):
        check(config("buffer=prioritized", override))


def test_resume_without_checkpoint(tmp_path, config):
    with pytest.raises(ConfigError, match="holds no checkpoint"):
        train(config("resume=true"), tmp_path)


def test_existing_run_is_not_overwritten(tmp_path, config):
    train(config("episodes=2"), tmp_path)
    before = (tmp_path / "eval.csv").read_text()
    with pytest.raises(ConfigError, match="already holds a run"):
        train(config("episodes=2"), tmp_path)
    assert (tmp_path / "eval.csv").read_text() == before


@pytest.mark.slow
@pytest.mark.parametrize(
    "override, message",
    [
        ("backward_steps=0", "error: backward_steps=0 is invalid"),
        ("buffer=nonsense", "Could not find 'buffer/nonsense'"),
    ],
)
def test_cli_bad_input_is_one_line_without_traceback(override, message, tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), override, f"hydra.run.dir={tmp_path}"],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode != 0
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "eval.csv").exists()


def test_tensorboard_logger_writes_events(tmp_path, config):
    train(config("logger=tensorboard", "episodes=2"), tmp_path)
    assert list((tmp_path / "train").rglob("events.out.tfevents.*"))


def test_wandb_logger_runs_offline(tmp_path, config):
    train(config("logger=wandb", "episodes=2"), tmp_path)
    assert list((tmp_path / "wandb").glob("offline-run-*"))


@pytest.mark.parametrize(
    "env, buffer, expected",
    [
        ("cartpole", "random", {"lr": 5e-3, "backward_steps": 3, "buffer.size": 100_000}),
        (
            "cartpole",
            "prioritized",
            {"lr": 5e-3, "backward_steps": 5, "buffer.alpha": 0.4, "buffer.beta": 1e-4},
        ),
        ("acrobot", "random", {"lr": 5e-4, "buffer.size": 1000}),
        (
            "acrobot",
            "prioritized",
            {"lr": 1e-4, "buffer.size": 1000, "buffer.alpha": 0.4, "buffer.beta": 1e-4},
        ),
        ("mountaincar", "random", {"lr": 5e-4, "buffer.size": 10_000, "episodes": 400}),
        (
            "mountaincar",
            "prioritized",
            {"lr": 1e-4, "buffer.size": 10_000, "buffer.alpha": 0.2, "buffer.beta": 1e-2},
        ),
    ],
)
def test_paper_best_preset(env, buffer, expected):
    """DESIGN section 6: the paper's best settings per environment (its scripts/)."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"env={env}", f"buffer={buffer}", "+preset=paper_best"])
        override = compose("config", overrides=[f"env={env}", "+preset=paper_best", "lr=1e-2"])
    for key, value in expected.items():
        assert OmegaConf.select(cfg, key) == pytest.approx(value), key
    assert override.lr == 1e-2  # the command line still wins
