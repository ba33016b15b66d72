"""The build: one path from a config to env, collector, buffer, losses and optimizer.

:func:`build` makes the :class:`Parts` of a job, for one seed or for several as lanes of one
process (``seed=[...]``, :mod:`~torchrl_dqbs.lanes`), each part from the config's groups:

- ``env``: the gymnasium env of each seed (``env.make``), through TorchRL's ``GymWrapper``;
  lanes step one gymnasium ``SyncVectorEnv`` of their envs;
- ``network``: the Q-network, ``network._target_`` (TorchRL's ``MLP`` or ``ConvNet``) built
  with ``in_features`` and ``out_features`` from the env's specs, in TorchRL's ``QValueActor``;
- ``algo``: the loss module of each gradient step of an iteration (``algo.loss``, and
  ``algo.backward_loss`` for steps 2..k), each built on the actor by its ``_target_``, and
  which batches the steps train on (``algo.steps``, ``algo.chain``);
- ``buffer``: the replay buffer's sampler (``algo.sampler`` where the algorithm names one) and
  writer, and its transform of every write (``algo.transform``: ``MultiStepTransform`` for
  n-step DQN);
- the exploration policy is TorchRL's ``QValueActor`` + ``EGreedyModule``, the target copy
  TorchRL's ``HardUpdate``, the optimizer ``torch.optim.Adam``.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the
library never imports it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.scheduler import LambdaScheduler
from torchrl.envs import GymWrapper
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import HardUpdate, LossModule

from torchrl_dqbs import _compat
from torchrl_dqbs import lanes as stacked
from torchrl_dqbs.modules import FirstGreedyAction
from torchrl_dqbs.samplers.batched import BatchedLaneSampler
from torchrl_dqbs.train.steps import GradientStep, gradient_step


def job_generators(seeds: list[int], n: int) -> list[torch.Generator]:
    """``n`` generators for a job of ``seeds``, seeded from all of them
    (``numpy.random.SeedSequence``): another set or order of seeds draws otherwise."""
    states = np.random.SeedSequence(list(seeds)).generate_state(n, dtype=np.uint64)
    return [torch.Generator().manual_seed(int(s) >> 1) for s in states]


# -- envs ----------------------------------------------------------------------


class EpisodeSeeds(gym.Wrapper):
    """Seeds episode ``i`` with ``seed + i``: episodes depend on their index only.

    That makes a resumed run meet the same initial states as an uninterrupted one, and lets a
    checkpoint carry a training env mid-episode as plain data: its episode's index and the
    actions taken since that episode's reset (:meth:`state`). :meth:`restore` replays them on a
    fresh env, which reaches the state the run was in, simulator and RNG included, for any env
    that is deterministic given its reset seed and actions (gymnasium's seeding contract). The
    next reset (the one the collector makes when it is built) then returns the observation the
    replay reached instead of starting an episode.
    """

    def __init__(self, env: gym.Env, seed: int):
        super().__init__(env)
        self.seed, self.episode = seed, 0
        self.observation, self.actions, self._resuming = None, [], False

    def step(self, action):
        step = self.env.step(action)
        self.observation = step[0]
        self.actions.append(np.asarray(action).tolist())
        return step

    def reset(self, *, seed=None, options=None):
        if self._resuming:
            self._resuming = False
            return self.observation, {}
        seed = self.seed + self.episode
        self.episode += 1
        self.observation, info = self.env.reset(seed=seed, options=options)
        self.actions = []
        return self.observation, info

    def state(self) -> dict:
        """``{"episode": the index of the episode it is in, "actions": taken since its reset}``."""
        return {"episode": self.episode - 1, "actions": list(self.actions)}

    def restore(self, state: dict) -> None:
        """Replays :meth:`state`'s ``state`` (a ``ValueError`` naming what a damaged one lacks)."""
        if not isinstance(state, dict) or set(state) != {"episode", "actions"}:
            raise ValueError(f"an env record has the keys episode and actions, not {state!r:.80}")
        episode, actions = state["episode"], state["actions"]
        if type(episode) is not int or episode < 0 or not isinstance(actions, list):
            raise ValueError("an env record's episode is a count and its actions a list")
        space = self.action_space
        self.episode = episode
        self.reset()
        for action in actions:
            action = np.asarray(action, dtype=space.dtype)
            if not space.contains(action):
                raise ValueError(f"an env record's action {action.tolist()} is not in {space}")
            if self.step(action)[2:4] != (False, False):
                raise ValueError("an env record's actions end its episode")
        self._resuming = True


def seeded_env(env: DictConfig, seed: int) -> EpisodeSeeds:
    """The env group's ``make`` (``gymnasium.make(id)`` by default) whose episode ``i`` starts
    from seed ``seed + i``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date": the paper used it
        return EpisodeSeeds(instantiate(env.make), seed)


def wrap_env(env: gym.Env, device) -> GymWrapper:
    # On CPU a device-less env: the collector then skips its per-step device casts,
    # and every tensor is on the CPU all the same.
    on_cpu = torch.device(device).type == "cpu"
    return GymWrapper(env, device=None if on_cpu else device)


def make_lane_env(env: DictConfig, seeds: list[int]) -> tuple[GymWrapper, list[EpisodeSeeds]]:
    """The lanes' envs as one ``SyncVectorEnv``, each seeding its episodes as :func:`seeded_env`
    does.

    ``AutoresetMode.DISABLED``: TorchRL resets each lane when its episode ends, as it resets a
    single env, so each lane's transitions are its single run's.
    """
    envs = gym.vector.SyncVectorEnv(
        [lambda s=s: seeded_env(env, s) for s in seeds],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    return GymWrapper(envs, device=None), envs.envs


# -- networks and losses -----------------------------------------------------------


def make_network(cfg: DictConfig, env: GymWrapper) -> nn.Module:
    """``network._target_`` with ``in_features`` (the observation's last dimension: its size,
    or an image's channels) and ``out_features`` (one value per action), its lazy layers
    initialised by one forward of a zero observation."""
    spec = env.observation_spec["observation"]
    shape = spec.shape[len(env.batch_size) :]
    net = instantiate(
        cfg.network,
        in_features=shape[-1],
        out_features=env.action_spec.shape[-1],
        device=env.device,
    )
    with torch.no_grad():
        net(torch.zeros(shape, dtype=spec.dtype, device=env.device))
    return net


def make_actor(cfg: DictConfig, env: GymWrapper, net: nn.Module | None = None) -> QValueActor:
    """TorchRL's ``QValueActor`` over ``net`` (default: :func:`make_network`'s)."""
    spec = env.action_spec[(0,) * len(env.batch_size)] if env.batch_size else env.action_spec
    net = make_network(cfg, env) if net is None else net
    return QValueActor(net, in_keys=["observation"], spec=spec)


def make_losses(cfg: DictConfig, actor: QValueActor) -> list[LossModule]:
    """The loss module of each gradient step of an iteration (``algo.steps`` of them): step 0's
    ``algo.loss``, the others ``algo.backward_loss`` (the same module where that is null), each
    built on ``actor`` with ``action_space`` and ``reduction="none"``
    (:func:`~torchrl_dqbs.train.steps.gradient_step` reduces) and TD(0) at ``gamma``."""

    def build_loss(node) -> LossModule:
        make = instantiate(node, _partial_=True)  # its arguments are objects: call it directly
        loss = make(actor, action_space=actor.spec["action"], reduction="none")
        loss.make_value_estimator(gamma=cfg.gamma)
        return loss

    first = build_loss(cfg.algo.loss)
    later = first if cfg.algo.backward_loss is None else build_loss(cfg.algo.backward_loss)
    return [first] + [later] * (cfg.algo.steps - 1)


def target_updates(losses: list[LossModule], lanes: bool) -> list[HardUpdate]:
    """A hard copy at every ``step()`` for each loss module with a target network
    (``delay_value=True``), one lane at a time for lanes.

    TorchRL 0.14's HardUpdate copies when its counter equals the interval and counts
    0..interval, so interval=1 would copy every *other* call; 0 copies every call.
    """
    unique = list({id(loss): loss for loss in losses}.values())
    with_target = [loss for loss in unique if getattr(loss, "delay_value", False)]
    if lanes:
        return [stacked.LaneHardUpdate(loss) for loss in with_target]
    return [HardUpdate(loss, value_network_update_interval=0) for loss in with_target]


def make_policy(actor: QValueActor, eps: float, lanes: int | None = None):
    """The exploration policy, TorchRL's ``TensorDictSequential(actor, EGreedyModule)`` with the
    greedy action one-hot (:class:`FirstGreedyAction`), and its ``EGreedyModule``, whose
    ``eps`` (one per lane for lanes) the loop sets in place."""
    exploration = EGreedyModule(actor.spec["action"], eps_init=eps, eps_end=eps)
    if lanes is not None:
        exploration.eps = torch.full((lanes,), eps)
    first = TensorDictModule(FirstGreedyAction(), in_keys=["action"], out_keys=["action"])
    return TensorDictSequential(actor, first, exploration), exploration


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


def stored_keys(losses: list[LossModule]) -> set:
    """What the losses and the sampler read; the sampler supplies ``("next", "action")``."""
    keys = {("next", "done")}.union(*(loss.in_keys for loss in losses))
    return keys - {("next", "action")}


# -- replay --------------------------------------------------------------------


def make_sampler(cfg: DictConfig):
    """The algorithm's sampler (``algo.sampler``; null: the buffer's ``buffer.sampler``),
    instantiated with ``backward_steps``: the iteration's steps for a chain, else 1."""
    node = cfg.algo.sampler if cfg.algo.sampler is not None else cfg.buffer.sampler
    return instantiate(node, backward_steps=cfg.algo.steps if cfg.algo.chain else 1)


def make_buffer(cfg: DictConfig, seeds: list[int]) -> TensorDictReplayBuffer:
    """A FIFO storage of ``buffer.size`` transitions with :func:`make_sampler`'s sampler (and
    ``buffer.writer``, built with it, where the buffer has one), and ``algo.transform`` (where
    the algorithm names one) as the buffer's transform, applied to every write.

    Lanes: one ``[time, lanes]`` storage, every lane drawn at once from one generator, each
    with the sampler its single run would use, priorities included
    (:class:`~torchrl_dqbs.samplers.batched.BatchedLaneSampler`); the transform gets the
    lanes' rows as ``[lanes, time]`` (:class:`~torchrl_dqbs.train.lanes.TimeLast`)."""
    transform = instantiate(cfg.algo.transform) if cfg.algo.transform is not None else None
    # "auto": the device of the collected data. On CPU that is the device-less env's
    # None; a storage on "cpu" would cast every written row (a third of an extend).
    if len(seeds) > 1:
        _, generator = job_generators(seeds, 2)
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer.size * len(seeds), ndim=2, device="auto"),
            sampler=BatchedLaneSampler([make_sampler(cfg) for _ in seeds], generator),
            transform=stacked.TimeLast(transform) if transform is not None else None,
            dim_extend=0,
        )
    sampler = make_sampler(cfg)
    writer = cfg.buffer.get("writer")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.buffer.size, device="auto"),
        sampler=sampler,
        writer=instantiate(writer, sampler) if writer else None,
        transform=transform,
        generator=torch.Generator().manual_seed(seeds[0]),
    )


def make_beta_scheduler(rb: TensorDictReplayBuffer, rate: float) -> LambdaScheduler:
    """The paper's annealed importance-sampling exponent: 1 - exp(-rate * iterations)."""
    scheduler = LambdaScheduler(rb, "beta", lambda n: 1.0 - math.exp(-rate * n))
    rb.sampler.beta = 0.0  # iteration 0
    return scheduler


# -- the job's parts -------------------------------------------------------------


@dataclass
class Parts:
    """What a job trains with, built by :func:`build` for one seed or for lanes."""

    seeds: list[int]
    train_envs: list[EpisodeSeeds]  # per lane: its training env (inside the batched one)
    eval_envs: list[list[EpisodeSeeds]]  # per lane: one env per greedy episode of an evaluation
    eval_wrapper: GymWrapper  # the evaluation env's specs and conversions
    actor: QValueActor  # the Q-network (lanes: stacked); its parameters train in place
    eps: torch.Tensor  # per lane: its epsilon (the policy reads it at every step)
    losses: list[LossModule]  # per gradient step of an iteration
    optimizer: torch.optim.Optimizer
    gradient_step: GradientStep
    target_updates: list[HardUpdate]
    rb: TensorDictReplayBuffer
    beta: LambdaScheduler | None  # prioritized replay's importance-sampling exponent
    keys: set
    collector: Collector

    @property
    def lanes(self) -> bool:
        return len(self.seeds) > 1

    @property
    def unique_losses(self) -> list[LossModule]:
        """The loss modules of an iteration, each once."""
        return list({id(loss): loss for loss in self.losses}.values())

    def copy_target(self, lanes: list[int] | None = None) -> None:
        """The target copy: of every lane, or of ``lanes`` only."""
        for update in self.target_updates:
            update.step(lanes) if self.lanes else update.step()

    def store(self, data) -> None:
        """One collected batch of every lane into the buffer."""
        data = data.select(*self.keys)
        if len(self.rb.transform):
            # a transform may keep rows across writes (MultiStepTransform its last n), and the
            # collector overwrites data in place at its next step (return_same_td)
            data = data.clone()
        if self.lanes:  # [lanes, frames_per_batch] -> [time, lanes], the storage's layout
            data = data.reshape(len(self.seeds), -1).transpose(0, 1)
        self.rb.extend(data)

    def state_dict(self) -> dict:
        """The learning state as state_dicts and tensors (``torch.load(weights_only=True)``);
        the buffer and the envs are saved apart."""
        targets = [u.loss_module.target_value_network_params.data for u in self.target_updates]
        return {
            "net": self.actor.state_dict(),
            "targets": [dict(t.flatten_keys("/").items()) for t in targets],
            "optimizer": self.optimizer.state_dict(),
            "beta_steps": _compat.scheduler_steps(self.beta) if self.beta is not None else None,
            "torch_rng": torch.get_rng_state(),
            # what a loss module carries from one gradient step to the next (EBULoss's target)
            "losses": [dict(loss.named_buffers(recurse=False)) for loss in self.unique_losses],
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["net"])
        # in place: loading the loss's state dict would unshare its parameters from the network
        for update, saved in zip(self.target_updates, state["targets"], strict=True):
            target = TensorDict(saved, []).unflatten_keys("/")
            update.loss_module.target_value_network_params.data.update_(target)
        self.optimizer.load_state_dict(state["optimizer"])
        if self.beta is not None:
            _compat.set_scheduler_steps(self.beta, state["beta_steps"])
        torch.set_rng_state(state["torch_rng"])
        for loss, buffers in zip(self.unique_losses, state.get("losses") or (), strict=False):
            loss.load_state_dict(buffers, strict=False)


def build(cfg: DictConfig, seeds: list[int], env_states: list | None = None) -> Parts:
    """The parts of a job of ``seeds`` (one: a single run), ready to collect. ``env_states``:
    the training envs' records of a checkpoint (:meth:`EpisodeSeeds.state`), which the
    collector built here starts from. The caller then loads the rest of the checkpoint."""
    offset, eps_init, lanes = cfg.eval.seed_offset, cfg.exploration.eps_init, len(seeds) > 1
    eval_envs = [
        [seeded_env(cfg.env, seed + offset) for _ in range(cfg.eval.episodes)] for seed in seeds
    ]
    eval_wrapper = wrap_env(seeded_env(cfg.env, seeds[0] + offset), cfg.device)
    if lanes:
        env, train_envs = make_lane_env(cfg.env, seeds)
        nets = []
        for seed in seeds:  # each seed's network as its single run initialises it
            torch.manual_seed(seed)
            nets.append(make_network(cfg, eval_wrapper))
        net = stacked.stacked_network(nets)
        if net is None:
            raise ValueError(f"network={cfg.network._target_} cannot be stacked into lanes")
        torch.manual_seed(job_generators(seeds, 1)[0].initial_seed())  # exploration
    else:  # the global RNG draws the network and then the exploration
        torch.manual_seed(seeds[0])
        train_envs = [seeded_env(cfg.env, seeds[0])]
        env = wrap_env(train_envs[0], cfg.device)
        net = None
    actor = make_actor(cfg, env if not lanes else eval_wrapper, net)
    policy, exploration = make_policy(actor, eps_init, len(seeds) if lanes else None)
    losses = make_losses(cfg, actor)
    # eager on CPU, fused Adam: one kernel for all parameters, ~2.5x cheaper than foreach for
    # tiny nets; compiled, the default (foreach) one, which torch.compile traces into the graph
    fused = cfg.device == "cpu" and not cfg.compile
    optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.lr, fused=fused)
    rb = make_buffer(cfg, seeds)
    for train_env, state in zip(train_envs, env_states or (), strict=env_states is not None):
        train_env.restore(state)  # the collector's first reset returns the observation it was at
    return Parts(
        seeds=list(seeds),
        train_envs=train_envs,
        eval_envs=eval_envs,
        eval_wrapper=eval_wrapper,
        actor=actor,
        eps=exploration.eps.view(-1),
        losses=losses,
        optimizer=optimizer,
        gradient_step=gradient_step(optimizer, cfg.buffer.loss_reduction, cfg.compile),
        target_updates=target_updates(losses, lanes),
        rb=rb,
        # the schema gives buffer.beta where the sampler is a PrioritizedSampler, and only there
        beta=None if cfg.buffer.beta is None else make_beta_scheduler(rb, cfg.buffer.beta),
        keys=stored_keys(losses),
        # last: building the collector resets the envs (a restored env resumes where it was) and
        # calls the policy once (each lane's first draws, as in its run)
        collector=make_collector(env, policy, cfg.frames_per_batch),
    )
