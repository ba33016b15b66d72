"""Config -> env, collector, buffer, losses, evaluation; the training loop.

Read :func:`train` next to the paper's Algorithm 1: one env step through the
collector, store it, one DQBS iteration (:func:`~torchrl_dqbs.schedule.dqbs_iteration`),
and at every episode end the target copy, the epsilon decay, and every
``eval.interval`` episodes an evaluation, a row of ``eval.csv`` and a checkpoint.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the library never imports it.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.scheduler import LambdaScheduler
from torchrl.envs import GymWrapper
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, LossModule
from torchrl.record.loggers import get_logger

from torchrl_dqbs.objectives import SARSALoss
from torchrl_dqbs.samplers import BackwardSampler, PrioritizedBackwardSampler
from torchrl_dqbs.schedule import ALGOS, CHAIN_ALGOS, dqbs_iteration
from torchrl_dqbs.train.fused import (
    FusedEGreedyPolicy,
    FusedSteps,
    uses_written_out,
    written_out_refusal,
)
from torchrl_dqbs.train.paper_buffer import (
    LowestPriorityWriter,
    PaperPrioritizedSampler,
    PaperWeightedSampler,
)
from torchrl_dqbs.train.steps import (
    greedy_one_hot,
    lane_loss_steps,
    loss_steps,
    module_free_forward,
)

EVAL_COLUMNS = ["episode", "frames", "return", "return_smoothed", "wall_s"]
CHECKPOINT = "checkpoint"


# Buffers with priorities (alpha, beta, eps; an annealed beta). paper_prioritized reproduces
# the paper code's buffer rule (lowest-priority eviction), not a recommendation.
PRIORITIZED_BUFFERS = ("prioritized", "paper_prioritized")


class ConfigError(ValueError):
    """A user's configuration mistake: reported as one line, before any work."""


class Diverged(RuntimeError):
    """The value estimates became NaN or inf: reported as one line, nothing logged for it."""


# -- validation --------------------------------------------------------------


def validate(cfg: DictConfig, run_dir: Path) -> None:
    """Raises :class:`ConfigError` naming the first invalid key and what is allowed."""

    def need(ok: bool, key: str, allowed: str) -> None:
        if not ok:
            value = OmegaConf.select(cfg, key, default=None)
            raise ConfigError(f"{key}={value!r} is invalid: {allowed}.")

    def number(key: str):
        value = OmegaConf.select(cfg, key, default=None)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}={value!r} is invalid: it must be a number.")
        return value

    def integer(key: str) -> int:
        value = number(key)
        need(float(value).is_integer(), key, "it must be an integer")
        return int(value)

    def optional_count(key: str, null_means: str, n_means: str) -> None:
        if OmegaConf.select(cfg, key) is not None:
            need(integer(key) >= 1, key, f"null ({null_means}) or an int >= 1 ({n_means})")

    if isinstance(cfg.seed, ListConfig):
        raise ConfigError(
            f"seed={list(cfg.seed)} is a list, which trains lanes: call "
            "torchrl_dqbs.train.lanes.train_lanes (python train.py does)."
        )
    need(
        isinstance(cfg.seed, int) and not isinstance(cfg.seed, bool),
        "seed",
        "an int, or a list of ints to train as lanes of one process",
    )
    need(isinstance(cfg.fused, bool) or cfg.fused == "auto", "fused", "auto, true or false")
    need(isinstance(cfg.compile, bool), "compile", "true or false")
    if cfg.compile and cfg.device != "cpu":
        raise ConfigError(
            f"compile=true is invalid with device={cfg.device!r}: the compiled "
            "step is built and tested for CPU only; use device=cpu or compile=false."
        )
    need(cfg.algo.name in ALGOS, "algo.name", f"one of {', '.join(ALGOS)}")
    need(
        cfg.buffer.name in ("random", *PRIORITIZED_BUFFERS),
        "buffer.name",
        "random, prioritized or paper_prioritized",
    )
    k = integer("backward_steps")
    need(k >= 1, "backward_steps", "it must be >= 1 (1 is DQN)")
    need(integer("batch_size") >= k, "batch_size", f"it must be >= backward_steps ({k})")
    need(integer("episodes") >= 1, "episodes", "it must be >= 1")
    optional_count("frames", "a run is `episodes` long", "a run ends once it has that many")
    need(integer("frames_per_batch") >= 1, "frames_per_batch", "it must be >= 1 (1: the paper's)")
    need(integer("updates_per_batch") >= 1, "updates_per_batch", "it must be >= 1")
    optional_count(
        "target_update_interval", "a copy at every episode end", "a copy every N iterations"
    )
    need(integer("buffer.size") >= 1, "buffer.size", "it must be >= 1")
    need(number("lr") > 0, "lr", "it must be > 0")
    need(0 < number("gamma") <= 1, "gamma", "it must be in (0, 1]")
    need(integer("eval.interval") >= 1, "eval.interval", "it must be >= 1")
    need(integer("eval.episodes") >= 1, "eval.episodes", "it must be >= 1")
    need(0 < number("eval.gamma") <= 1, "eval.gamma", "it must be in (0, 1]")
    need(
        0 <= number("exploration.eps_end") <= number("exploration.eps_init") <= 1,
        "exploration.eps_init",
        "need 0 <= exploration.eps_end <= exploration.eps_init <= 1",
    )
    need(0 < number("exploration.eps_decay") <= 1, "exploration.eps_decay", "it must be in (0, 1]")
    optional_count(
        "exploration.annealing_frames", "epsilon decays per episode", "linear over that many frames"
    )
    if cfg.buffer.name in PRIORITIZED_BUFFERS:
        need(number("buffer.alpha") >= 0, "buffer.alpha", "it must be >= 0")
        need(
            cfg.buffer.name != "paper_prioritized" or number("buffer.alpha") > 0,
            "buffer.alpha",
            "it must be > 0 with buffer=paper_prioritized (its eviction reads p ** alpha)",
        )
        need(number("buffer.beta") >= 0, "buffer.beta", "it must be >= 0")
        need(number("buffer.eps") > 0, "buffer.eps", "it must be > 0")
    if cfg.compile and cfg.buffer.name == "paper_prioritized":
        raise ConfigError(
            "compile=true is invalid with buffer=paper_prioritized: the compiled step covers "
            "mean-reduced losses, and that buffer's loss is a weighted sum; use compile=false."
        )
    need(cfg.device == "cpu" or str(cfg.device).startswith("cuda"), "device", "cpu or cuda[:N]")
    if cfg.fused is True and (why := written_out_refusal(cfg)) is not None:
        raise ConfigError(f"fused=true is invalid with {why}; use fused=auto or fused=false.")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={cfg.device!r} is invalid: no CUDA device is available here.")
    if cfg.env.id not in gym.registry:
        raise ConfigError(f"env.id={cfg.env.id!r} is invalid: not a registered gymnasium env.")
    need(
        cfg.logger.backend in ("csv", "tensorboard", "wandb"),
        "logger.backend",
        "csv, tensorboard or wandb",
    )
    need(
        cfg.resume in (True, False, "auto"),
        "resume",
        "true (continue this run), false (start one) or auto (continue if there is a checkpoint)",
    )
    try:  # an unwritable directory fails now, not at the first checkpoint
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"cannot write to the run directory {run_dir}: {err.strerror}.") from None
    has_checkpoint = checkpoint_dir(run_dir) is not None
    if cfg.resume is True and not has_checkpoint:
        raise ConfigError(
            f"resume=true but {run_dir} holds no checkpoint: run without resume=true "
            "first, or point hydra.run.dir at the run to continue."
        )
    if cfg.resume is False and (has_checkpoint or (run_dir / "eval.csv").exists()):
        raise ConfigError(
            f"{run_dir} already holds a run: pass resume=true to continue it, or choose "
            "another directory with hydra.run.dir=... (nothing was overwritten)."
        )


# -- parts -------------------------------------------------------------------


class EpisodeSeeds(gym.Wrapper):
    """Seeds episode ``i`` with ``seed + i``: episodes depend on their index only.

    That makes a resumed run meet the same initial states as an uninterrupted
    one without saving the simulator's RNG mid-episode.
    """

    def __init__(self, env: gym.Env, seed: int):
        super().__init__(env)
        self.seed = seed
        self.episode = 0

    def reset(self, *, seed=None, options=None):
        seed = self.seed + self.episode
        self.episode += 1
        return self.env.reset(seed=seed, options=options)


def seeded_env(env_id: str, seed: int) -> EpisodeSeeds:
    """``gym.make(env_id)`` whose episode ``i`` starts from seed ``seed + i``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date": the paper used it
        return EpisodeSeeds(gym.make(env_id), seed)


def wrap_env(env: gym.Env, device) -> GymWrapper:
    # On CPU a device-less env: the collector then skips its per-step device casts,
    # and every tensor is on the CPU all the same.
    on_cpu = torch.device(device).type == "cpu"
    return GymWrapper(env, device=None if on_cpu else device)


def make_env(env_id: str, seed: int, device) -> tuple[GymWrapper, EpisodeSeeds]:
    seeded = seeded_env(env_id, seed)
    return wrap_env(seeded, device), seeded


class ResumableEnv(gym.Wrapper):
    """A training env as a checkpoint carries it mid-episode: pickled whole, with the last
    observation it returned. After :meth:`resume` its next reset (the one the collector makes
    when it is built) returns that observation instead of starting an episode."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation, self._resuming = None, False

    def step(self, action):
        step = self.env.step(action)
        self.observation = step[0]
        return step

    def reset(self, *, seed=None, options=None):
        if self._resuming:
            self._resuming = False
            return self.observation, {}
        self.observation, info = self.env.reset(seed=seed, options=options)
        return self.observation, info

    def resume(self) -> ResumableEnv:
        self._resuming = True
        return self


def checkpointable(env: gym.Env) -> bool:
    """Whether pickling ``env`` keeps its state: an ``EzPickle`` env (MuJoCo's, for one) is
    rebuilt from its constructor's arguments instead."""
    return not isinstance(env.unwrapped, gym.utils.EzPickle)


def make_actor(env: GymWrapper, num_cells) -> QValueActor:
    net = MLP(
        in_features=env.observation_spec["observation"].shape[-1],
        out_features=env.action_spec.shape[-1],
        num_cells=list(num_cells),
        activation_class=nn.ReLU,
        device=env.device,
    )
    return QValueActor(net, in_keys=["observation"], spec=env.action_spec)


def make_learner(cfg: DictConfig, actor: QValueActor, action_spec, lanes: bool = False):
    """The Bellman and SARSA losses on one actor, Adam over it, and the gradient step.

    Where :func:`~torchrl_dqbs.train.fused.uses_written_out` (``fused=auto``, the default, where
    they cover the run; ``fused=true``) or with ``compile=true``: the written-out steps of
    :mod:`~torchrl_dqbs.train.fused` (eagerly the public path's bits; compiled, to rounding).
    Otherwise the public path: the loss modules, ``loss.backward()`` and ``optimizer.step()``
    (:mod:`~torchrl_dqbs.train.steps`; for ``lanes``, an actor over a
    :func:`~torchrl_dqbs.train.steps.lane_network`, the losses reduce nothing and each lane's
    mean is taken there).
    """
    written_out = uses_written_out(cfg) or cfg.compile
    # paper_prioritized: its sampler's weights carry the paper loss's 1 / n, so that
    # mean((w * delta) ** 2) is a sum
    run_reduction = "sum" if cfg.buffer.name == "paper_prioritized" else "mean"
    reduction = "none" if lanes and not written_out else run_reduction
    bellman_loss = DQNLoss(actor, delay_value=True, action_space=action_spec, reduction=reduction)
    bellman_loss.make_value_estimator(gamma=cfg.gamma)
    sarsa_loss = SARSALoss(actor, delay_value=False, action_space=action_spec, reduction=reduction)
    sarsa_loss.make_value_estimator(gamma=cfg.gamma)
    # fused Adam: one kernel for all parameters, ~2.5x cheaper than foreach for tiny nets on CPU
    optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.lr, fused=True)
    if written_out:
        gradient_step = FusedSteps(
            bellman_loss, sarsa_loss, actor[0].module, optimizer, cfg.compile
        )
    else:
        gradient_step = (
            lane_loss_steps(optimizer, run_reduction) if lanes else loss_steps(optimizer)
        )
    return bellman_loss, sarsa_loss, optimizer, gradient_step


def make_policy(actor: QValueActor, eps: float, fused: bool = False):
    """The exploration policy, TorchRL's ``TensorDictSequential(actor, EGreedyModule)``, and its
    ``EGreedyModule`` (``exploration.eps.fill_`` sets epsilon).

    ``fused``: the same actions from the same draws without its TensorDict writes
    (:class:`~torchrl_dqbs.train.fused.FusedEGreedyPolicy`).
    """
    exploration = EGreedyModule(
        actor.spec["action"], eps_init=eps, eps_end=eps, annealing_num_steps=1
    )
    if not fused:
        return TensorDictSequential(actor, exploration), exploration
    policy = FusedEGreedyPolicy(actor[0].module, exploration)
    return TensorDictModule(policy, in_keys=actor.in_keys, out_keys=["action"]), exploration


def make_collector(env: GymWrapper, policy, frames_per_batch: int = 1) -> Collector:
    """``frames_per_batch`` env steps per batch (of every lane of a batched env; ``[lanes,
    frames_per_batch]``). The paper's schedule, the default, trains after every step.

    One env written in order: done flags mark every episode boundary, so the
    collector's trajectory ids (a quarter of its per-step cost) are not needed.
    ``return_same_td``: each step's TensorDict is copied into the buffer before
    the next one overwrites it, so the collector's per-step clone is not needed either.
    """
    return Collector(
        env,
        policy,
        frames_per_batch=max(1, env.batch_size.numel()) * frames_per_batch,
        total_frames=-1,
        track_traj_ids=False,
        trust_policy=True,
        auto_register_policy_transforms=False,
        return_same_td=True,
    )


def stored_keys(*losses: LossModule) -> set:
    """What the losses and the sampler read; the sampler supplies ``("next", "action")``."""
    keys = {("next", "done")}.union(*(loss.in_keys for loss in losses))
    return keys - {("next", "action")}


def make_target_update(bellman_loss: DQNLoss) -> HardUpdate:
    """A hard copy at every ``step()`` (called at every episode end, or every
    ``target_update_interval`` iterations).

    TorchRL 0.14's HardUpdate copies when its counter equals the interval and
    counts 0..interval, so interval=1 would copy every *other* call; 0 copies every call.
    """
    return HardUpdate(bellman_loss, value_network_update_interval=0)


def make_sampler(cfg: DictConfig, lane: bool = False):
    """Uniform or prioritized; chains for the backward algorithms. ``lane``: a lane's sampler,
    which for paper_prioritized has no writer's pointers to walk (its buffer never fills,
    which lanes check, so they are the ring's order)."""
    chain_steps = cfg.backward_steps if cfg.algo.name in CHAIN_ALGOS else 1
    if cfg.buffer.name == "paper_prioritized":
        # The paper code's buffer rule, reproduced to measure it (paper_buffer.py); chains walk
        # its predecessor pointers. Not a recommendation: "prioritized" is standard PER.
        sampler = PaperWeightedSampler if lane else PaperPrioritizedSampler
        return sampler(
            cfg.buffer.size, cfg.buffer.alpha, 1.0, cfg.buffer.eps, backward_steps=chain_steps
        )
    if cfg.buffer.name == "prioritized":
        # Priorities are |delta|; with chain_steps=1 Algorithm 4 is plain PER.
        # beta starts at 1 so that the scheduler's factor is the exponent itself.
        return PrioritizedBackwardSampler(
            cfg.buffer.size, cfg.buffer.alpha, 1.0, cfg.buffer.eps, backward_steps=chain_steps
        )
    return BackwardSampler(chain_steps) if chain_steps > 1 else RandomSampler()


def make_buffer(cfg: DictConfig, generator: torch.Generator) -> TensorDictReplayBuffer:
    """A FIFO storage of ``buffer.size`` transitions with :func:`make_sampler`'s sampler
    (``buffer=paper_prioritized``: once full, the lowest-priority transition is overwritten)."""
    sampler = make_sampler(cfg)
    writer = LowestPriorityWriter(sampler) if cfg.buffer.name == "paper_prioritized" else None
    # "auto": the device of the collected data. On CPU that is the device-less env's
    # None; a storage on "cpu" would cast every written row (a third of an extend).
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.buffer.size, device="auto"),
        sampler=sampler,
        writer=writer,
        generator=generator,
    )


def make_beta_scheduler(rb: TensorDictReplayBuffer, rate: float) -> LambdaScheduler:
    """The paper's annealed importance-sampling exponent: 1 - exp(-rate * iterations)."""
    scheduler = LambdaScheduler(rb, "beta", lambda n: 1.0 - math.exp(-rate * n))
    rb.sampler.beta = 0.0  # iteration 0
    return scheduler


def finished(cfg: DictConfig, episodes: int, frames: int) -> bool:
    """Whether a run that has completed ``episodes`` episodes and collected ``frames`` frames is
    done: ``episodes`` reached, or the frame budget ``frames`` where one is set."""
    return episodes >= cfg.episodes or (cfg.frames is not None and frames >= cfg.frames)


def epsilon(cfg: DictConfig, progress: Progress) -> float:
    """The exploration rate after ``progress``: the paper's decay per episode, or with
    ``exploration.annealing_frames`` linear in frames, as TorchRL's ``EGreedyModule`` anneals."""
    e = cfg.exploration
    if e.annealing_frames is None:
        return max(e.eps_end, e.eps_init * e.eps_decay**progress.episode)
    return e.eps_init + (e.eps_end - e.eps_init) * min(1.0, progress.frames / e.annealing_frames)


@torch.no_grad()
def evaluate(
    env: GymWrapper,
    seeded: EpisodeSeeds,
    net: nn.Module,
    episodes: int,
    gamma: float,
    first_episode: int,
) -> float:
    """Mean discounted return of ``episodes`` greedy episodes.

    Steps the gym env under ``env`` directly: ``env.rollout`` spends about three
    times as long per step in TensorDict bookkeeping (``benchmarks/bench_train.py``),
    and greedy episodes need none of it. Observations, rewards and actions still go through
    ``env``'s own conversions and ``QValueModule``'s greedy rule, and ``net`` through the functions
    its modules call (:func:`~torchrl_dqbs.train.steps.module_free_forward`), so the returns
    are those of ``env.rollout(..., QValueActor(net), break_when_any_done=True)``
    under ``ExplorationType.DETERMINISTIC`` (``tests/test_trainer.py`` checks it).
    """
    seeded.episode = first_episode  # evaluation i meets the same starts, resumed or not
    q_values, action_spec = module_free_forward(net), env.action_spec  # a spec lookup costs ~20 us
    returns = []
    for _ in range(episodes):
        observation, _ = seeded.reset()
        rewards = []
        for _ in range(100_000):
            q = q_values(env.read_obs(observation)["observation"])
            action = action_spec.to_numpy(greedy_one_hot(q), safe=False)
            observation, reward, terminated, truncated, _ = seeded.step(action)
            rewards.append(env.read_reward(reward))
            if terminated or truncated:
                break
        reward = torch.stack(rewards).reshape(-1).double()
        discount = gamma ** torch.arange(reward.numel(), dtype=torch.float64)
        returns.append(float((reward * discount).sum()))
    return sum(returns) / len(returns)


# -- run directory -------------------------------------------------------------


@dataclass
class Progress:
    """Counters a checkpoint carries; everything else is derived from them."""

    episode: int = 0
    frames: int = 0
    iterations: int = 0
    evaluations: int = 0
    return_smoothed: float | None = None
    wall_s: float = 0.0


def checkpoint_dir(run_dir: Path) -> Path | None:
    for name in (CHECKPOINT, CHECKPOINT + ".old"):  # .old: a crash between two renames
        if (run_dir / name / "state.pt").exists():
            return run_dir / name
    return None


# Settings that do not change what a run computes: a checkpoint may resume under others.
_RUN_ONLY_KEYS = ("resume", "progress", "logger", "fused")
# Keys added after checkpoints were written, with the value that computes what they computed.
_ADDED_KEYS = {
    "compile": False,
    "frames": None,
    "frames_per_batch": 1,
    "updates_per_batch": 1,
    "target_update_interval": None,
    "exploration.annealing_frames": None,
}


def _fingerprint(cfg: DictConfig) -> dict:
    config = OmegaConf.to_container(cfg, resolve=True)
    for key in _RUN_ONLY_KEYS:
        config.pop(key, None)
    for key, before in _ADDED_KEYS.items():  # at that value, as before the key: older ones resume
        *parents, name = key.split(".")
        tree = config
        for parent in parents:
            tree = tree.get(parent, {})
        if name in tree and tree[name] == before:
            tree.pop(name)
    return config


def load_checkpoint(cfg: DictConfig, run_dir: Path) -> tuple[Path, dict] | tuple[None, None]:
    """The checkpoint to resume from, checked against ``cfg``; (None, None) to start afresh."""
    checkpoint = checkpoint_dir(run_dir) if cfg.resume else None
    if checkpoint is None:
        return None, None
    try:
        state = torch.load(checkpoint / "state.pt", weights_only=False)
    except Exception as err:  # any unpickling failure means the same thing here
        raise ConfigError(
            f"the checkpoint {checkpoint} is unreadable ({type(err).__name__}: {err}); "
            "delete it to start the run afresh."
        ) from None
    saved, now = state.get("config", {}), _fingerprint(cfg)
    if saved != now:
        changed = sorted(
            k
            for k in set(_flat(saved)) | set(_flat(now))
            if _flat(saved).get(k) != _flat(now).get(k)
        )
        raise ConfigError(
            f"the checkpoint in {run_dir} was written by a different config "
            f"({', '.join(changed[:5])} differ); resume with the same settings, or use "
            "another hydra.run.dir."
        )
    return checkpoint, state


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def save_checkpoint(
    run_dir: Path, cfg: DictConfig, state: dict, rb: TensorDictReplayBuffer
) -> None:
    """Writes a complete checkpoint of ``cfg``'s run beside the old one, then swaps them."""
    tmp, final, old = (run_dir / f"{CHECKPOINT}{s}" for s in (".tmp", "", ".old"))
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    rb.dumps(tmp / "buffer")
    torch.save({**state, "config": _fingerprint(cfg)}, tmp / "state.pt")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def learner_state(bellman_loss: DQNLoss, optimizer, beta: LambdaScheduler | None) -> dict:
    """The learning state a checkpoint carries besides the networks and the buffer."""
    return {
        "target_params": bellman_loss.target_value_network_params.data.clone(),
        "optimizer": optimizer.state_dict(),
        "beta": {"_step_cnt": beta._step_cnt} if beta is not None else None,
    }


def load_learner_state(
    state: dict, bellman_loss: DQNLoss, optimizer, beta: LambdaScheduler | None
) -> None:
    """Loads :func:`learner_state`'s entries of a checkpoint's ``state``."""
    # in place: loading the loss's state dict would unshare its parameters from the network
    bellman_loss.target_value_network_params.data.update_(state["target_params"])
    optimizer.load_state_dict(state["optimizer"])
    if beta is not None:
        beta.load_state_dict(state["beta"])


def remove_checkpoint(run_dir: Path) -> None:
    for suffix in (".tmp", "", ".old"):
        shutil.rmtree(run_dir / f"{CHECKPOINT}{suffix}", ignore_errors=True)


def append_eval_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as file:
        writer = csv.DictWriter(file, EVAL_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)
        file.flush()
        os.fsync(file.fileno())


def truncate_eval_csv(path: Path, last_episode: int) -> None:
    """Drops rows written after the checkpoint a resumed run restarts from."""
    if not path.exists():
        return
    with open(path, newline="") as file:
        rows = [r for r in csv.DictReader(file) if int(r["episode"]) <= last_episode]
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as file:
        writer = csv.DictWriter(file, EVAL_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def make_logger(cfg: DictConfig, run_dir: Path):
    kwargs = {}
    if cfg.logger.backend == "wandb":
        kwargs = {"wandb_kwargs": {"offline": True, "project": cfg.logger.project}}
    try:
        return get_logger(cfg.logger.backend, str(run_dir), "train", **kwargs)
    except ImportError as err:
        raise ConfigError(
            f"logger={cfg.logger.backend} needs a package that is not installed ({err}); "
            'install it with pip install -e ".[loggers]" or use logger=csv.'
        ) from None


# -- training ------------------------------------------------------------------


@dataclass
class Run:
    """One seed's run inside a :class:`Job`: what its episode ends read and write."""

    seed: int
    run_dir: Path
    progress: Progress
    eval_env: GymWrapper
    eval_seeded: EpisodeSeeds
    net: nn.Module  # its Q-network (evaluated greedily)
    logger: Any
    running: bool = True  # False once it has finished its episodes (its results are final)


@dataclass
class Job:
    """What :func:`train_loop` steps: one run (:func:`train`) or several seeds as lanes
    (:func:`~torchrl_dqbs.train.lanes.train_lanes`). Lane ``i`` of a step is ``runs[i]``."""

    cfg: DictConfig
    runs: list[Run]
    collector: Collector
    store: Callable[[TensorDictBase], None]  # one step of every lane into the buffer
    rb: TensorDictReplayBuffer
    bellman_loss: LossModule
    sarsa_loss: LossModule
    gradient_step: Callable
    beta: LambdaScheduler | None
    eps: torch.Tensor  # [lanes], in place: the exploration policy reads it
    copy_target: Callable[[int], None]  # the target copy at an episode end of lane i
    checkpoint: Callable[[Job], None]  # after a step with an evaluation: writes one, or not
    describe: str  # the progress bar's label
    iterations: int = 0
    wall_s: float = 0.0  # training time so far, checkpoints included


def plain_config(cfg: DictConfig) -> SimpleNamespace:
    """``cfg`` resolved into nested namespaces, read as ``cfg`` is: the loop reads keys at every
    step, a ``DictConfig`` read costs microseconds, and an interpolated key (``episodes:
    ${env.episodes}``) is resolved anew at every read."""

    def plain(tree):
        return (
            SimpleNamespace(**{k: plain(v) for k, v in tree.items()})
            if isinstance(tree, dict)
            else tree
        )

    return plain(OmegaConf.to_container(cfg, resolve=True))


def train_loop(job: Job) -> None:
    """The paper's Algorithm 1 for every lane of ``job``: ``frames_per_batch`` env steps of each
    through the collector (1 by default), stored; ``updates_per_batch`` DQBS iterations
    (:func:`~torchrl_dqbs.schedule.dqbs_iteration`, every lane's batches at once; 1 by default),
    the target copied every ``target_update_interval`` of them if that is set; and then, for
    each episode end of the batch in time order, the lane's target copy (when no interval is
    set), its epsilon decay, and every ``eval.interval`` episodes its evaluation, its
    ``eval.csv`` row, its scalars and the job's checkpoint (``job.checkpoint`` decides whether
    to write one).
    """
    cfg, runs = plain_config(job.cfg), job.runs
    lanes, batch_size = len(runs), cfg.batch_size
    frames_per_batch, interval = cfg.frames_per_batch, cfg.target_update_interval
    annealing = cfg.exploration.annealing_frames is not None  # epsilon moves with frames
    bar = _progress_bar(cfg, job.describe, lanes, sum(r.progress.episode for r in runs))
    started = time.perf_counter() - job.wall_s
    frames_at_start = sum(r.progress.frames for r in runs)
    losses = None

    def record(lane: int) -> None:
        """Lane ``lane``'s evaluation: its ``eval.csv`` row and its scalars."""
        run = runs[lane]
        p = run.progress
        new = evaluate(
            run.eval_env,
            run.eval_seeded,
            run.net,
            cfg.eval.episodes,
            cfg.eval.gamma,
            p.evaluations * cfg.eval.episodes,
        )
        p.evaluations += 1
        p.return_smoothed = (
            new if p.return_smoothed is None else 0.3 * new + 0.7 * p.return_smoothed
        )
        p.wall_s = time.perf_counter() - started
        append_eval_row(
            run.run_dir / "eval.csv",
            {
                "episode": p.episode,
                "frames": p.frames,
                "return": new,
                "return_smoothed": p.return_smoothed,
                "wall_s": round(p.wall_s, 3),
            },
        )
        fps = (sum(r.progress.frames for r in runs) - frames_at_start) / max(p.wall_s, 1e-9)
        loss = (
            float(losses.reshape(len(losses), -1)[:, lane].mean())
            if losses is not None
            else math.nan
        )
        for name, value in (
            ("eval/return", new),
            ("eval/return_smoothed", p.return_smoothed),
            ("train/epsilon", float(job.eps[lane])),
            ("train/fps", fps),
            ("train/loss", loss),
        ):
            run.logger.log_scalar(name, value, step=p.frames)
        bar.set_postfix(eval=f"{new:.1f}", eps=f"{float(job.eps[lane]):.3f}", fps=f"{fps:.0f}")

    for data in job.collector if any(r.running for r in runs) else ():
        job.store(data)
        for lane, run in enumerate(runs):  # an evaluation after this batch counts all its frames
            run.progress.frames += run.running * frames_per_batch
            if annealing:
                job.eps[lane] = epsilon(cfg, run.progress)
        for _ in range(cfg.updates_per_batch):
            if len(job.rb) < batch_size * lanes:
                break
            try:
                losses = dqbs_iteration(
                    job.rb,
                    cfg.algo.name,
                    cfg.backward_steps,
                    batch_size,
                    job.bellman_loss,
                    job.sarsa_loss,
                    job.gradient_step,
                )
            except FloatingPointError as err:
                p = runs[0].progress
                where = (
                    f"episode {p.episode + 1}, frame {p.frames}"
                    if lanes == 1
                    else f"lanes {[r.seed for r in runs]}"
                )
                raise Diverged(
                    f"training diverged at iteration {job.iterations + 1} ({where}): {err}; try a "
                    f"smaller lr (lr={cfg.lr}). The last checkpoint is kept."
                ) from None
            job.iterations += 1
            if job.beta is not None:
                job.beta.step()
            if interval is not None and job.iterations % interval == 0:
                for lane in range(lanes):
                    job.copy_target(lane)
        evaluated = set()
        # (step, lane) of every episode end, in time order: data is [lanes, frames_per_batch]
        ends = data["next", "done"].reshape(lanes, -1).T.nonzero().tolist()
        for _, lane in ends:
            run = runs[lane]
            if not run.running:
                continue
            p = run.progress
            p.iterations = job.iterations
            p.episode += 1
            if interval is None:
                job.copy_target(lane)
            job.eps[lane] = epsilon(cfg, p)
            bar.update(1)
            if p.episode % cfg.eval.interval == 0 or p.episode >= cfg.episodes:
                record(lane)
                evaluated.add(lane)
            run.running = p.episode < cfg.episodes
        for lane, run in enumerate(runs):  # a frame budget ends a run at the end of a batch
            if not run.running or not finished(cfg, run.progress.episode, run.progress.frames):
                continue
            if lane not in evaluated:  # its last evaluation, of the network the batch left
                run.progress.iterations = job.iterations
                record(lane)
                evaluated.add(lane)
            run.running = False
        if evaluated:
            job.wall_s = time.perf_counter() - started
            job.checkpoint(job)
        if not any(r.running for r in runs):
            break
    job.collector.shutdown()
    bar.close()
    for run in runs:
        p = run.progress
        print(
            f"done: seed={run.seed} return_smoothed={p.return_smoothed:.2f} frames={p.frames} "
            f"wall={p.wall_s:.1f}s run_dir={run.run_dir}",
            file=sys.stderr,
        )


def train(cfg: DictConfig, run_dir: str | Path) -> Progress:
    """Trains one configuration in ``run_dir`` (:func:`train_loop` with one lane); returns the
    final counters."""
    run_dir = Path(run_dir)
    validate(cfg, run_dir)
    checkpoint, state = load_checkpoint(cfg, run_dir)
    torch.set_num_threads(1)  # tiny networks: more threads only add overhead
    torch.manual_seed(cfg.seed)

    # frames_per_batch=1: a checkpoint falls at an episode end, and the env restarts at that
    # episode's seed (any env). Larger batches end mid-episode: the checkpoint carries the env
    # whole, as a lanes job's does, where the env pickles with its state.
    mid_episode = cfg.frames_per_batch > 1
    train_env = state["env"] if state and "env" in state else None
    train_env = train_env or ResumableEnv(seeded_env(cfg.env.id, cfg.seed))
    env, seeded = wrap_env(train_env, cfg.device), train_env.env
    can_checkpoint = not mid_episode or checkpointable(train_env)
    if not can_checkpoint:
        warnings.warn(
            f"{cfg.env.id} does not pickle with its state: with frames_per_batch > 1 this run "
            "keeps no checkpoint (an interrupted run starts again).",
            stacklevel=2,
        )
    eval_env, eval_seeded = make_env(cfg.env.id, cfg.seed + 1_000_000, cfg.device)
    actor = make_actor(env, cfg.network.num_cells)
    net = actor[0].module
    policy, exploration = make_policy(actor, cfg.exploration.eps_init, uses_written_out(cfg))
    bellman_loss, sarsa_loss, optimizer, gradient_step = make_learner(cfg, actor, env.action_spec)
    target_update = make_target_update(bellman_loss)
    rb = make_buffer(cfg, torch.Generator().manual_seed(cfg.seed))
    keys = stored_keys(bellman_loss, sarsa_loss)
    beta = (
        make_beta_scheduler(rb, cfg.buffer.beta) if cfg.buffer.name in PRIORITIZED_BUFFERS else None
    )

    progress = Progress()
    eval_csv = run_dir / "eval.csv"
    if checkpoint is None:
        truncate_eval_csv(
            eval_csv, 0
        )  # resume=auto: rows of a run killed before its first checkpoint
    else:
        actor.load_state_dict(state["actor"])
        load_learner_state(state, bellman_loss, optimizer, beta)
        target_update.load_state_dict(state["target_update"])
        rb.loads(checkpoint / "buffer")
        progress = Progress(**state["progress"])
        truncate_eval_csv(eval_csv, progress.episode)
    if mid_episode and checkpoint is not None:
        train_env.resume()  # the collector's first reset returns the observation it was at
    else:
        seeded.episode = progress.episode  # the collector's first reset starts this episode
    exploration.eps.fill_(epsilon(cfg, progress))
    collector = make_collector(env, policy, cfg.frames_per_batch)
    logger = make_logger(cfg, run_dir)
    if checkpoint is not None:  # last: building the collector draws random numbers
        torch.set_rng_state(state["torch_rng"])

    def save(job: Job) -> None:  # at every evaluation
        if not can_checkpoint:
            return
        save_checkpoint(
            run_dir,
            cfg,
            {
                "actor": actor.state_dict(),
                **learner_state(bellman_loss, optimizer, beta),
                "target_update": target_update.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "progress": asdict(progress),
                **({"env": train_env} if mid_episode else {}),
            },
            rb,
        )

    run = Run(
        cfg.seed,
        run_dir,
        progress,
        eval_env,
        eval_seeded,
        net,
        logger,
        running=not finished(cfg, progress.episode, progress.frames),
    )
    train_loop(
        Job(
            cfg=cfg,
            runs=[run],
            collector=collector,
            store=lambda data: rb.extend(data.select(*keys)),
            rb=rb,
            bellman_loss=bellman_loss,
            sarsa_loss=sarsa_loss,
            gradient_step=gradient_step,
            beta=beta,
            eps=exploration.eps.view(1),
            copy_target=lambda lane: target_update.step(),
            checkpoint=save,
            describe=f"{cfg.algo.name}/{cfg.buffer.name} {cfg.env.name} seed {cfg.seed}",
            iterations=progress.iterations,
            wall_s=progress.wall_s,
        )
    )
    return progress


def _progress_bar(cfg: DictConfig, describe: str, lanes: int, done: int):
    from tqdm import tqdm

    return tqdm(
        total=cfg.episodes * lanes if cfg.frames is None else None,  # unknown with a frame budget
        initial=done,
        unit="ep",
        disable=not cfg.progress,
        desc=describe,
        dynamic_ncols=True,
    )
