"""The build: one path from a config to env, collector, buffer, losses and optimizer.

:func:`build` makes the :class:`Parts` of a job, for one seed or for several as lanes of one
process (``seed=[...]``), each part from the functions below. A lane is the run its seed would
be, bit for bit on CPU (``tests/test_lanes.py``), but TorchRL's per-step costs are paid once for
all lanes:

- one collector steps a gymnasium ``SyncVectorEnv`` of the lanes' envs (each seeding its
  episodes as a single run's does) with :class:`LaneEGreedyPolicy`;
- one ``ndim=2`` replay storage, ``[time, lanes]``, takes a step of every lane per ``extend``;
  a :class:`~torchrl_dqbs.samplers.LaneSampler` draws each lane's rows with that lane's own
  sampler and generator, so a lane reads the rows its single run would;
- one batched gradient step over a network of :class:`~torchrl_dqbs.train.steps.LaneLinear`
  layers, which holds the lanes' own parameters.

Per lane, as in its single run: the network's initialisation (``torch.manual_seed(seed)``), a
generator for its exploration draws (the global RNG's state after that initialisation, so it
replays the single run's draws), epsilon, episodes, the target copy at its episode ends, and
evaluations.

That is exact lanes (``lanes=exact``, the test oracle). Batched lanes (``lanes=batched``, what
``lanes=auto``, the default, runs wherever it covers the job) keep the per-lane initialisation, epsilon, episodes and target copies, and batch the
rest across lanes (:mod:`~torchrl_dqbs.train.batched`): a lane is then its single run in
distribution, not in bits.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the
library never imports it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.nn import functional as F
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.scheduler import LambdaScheduler
from torchrl.envs import GymWrapper
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, LossModule

from torchrl_dqbs.objectives import SARSALoss
from torchrl_dqbs.samplers import LaneSampler
from torchrl_dqbs.samplers.batched import BatchedLaneSampler
from torchrl_dqbs.schedule import CHAIN_ALGOS
from torchrl_dqbs.train import batched as batched_lanes
from torchrl_dqbs.train.fused import (
    FusedEGreedyPolicy,
    FusedSteps,
    uses_written_out,
)
from torchrl_dqbs.train.steps import (
    greedy_one_hot,
    lane_loss_steps,
    lane_network,
    loss_steps,
    module_free_forward,
)

# -- envs ----------------------------------------------------------------------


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


def make_env(env: DictConfig, seed: int, device) -> tuple[GymWrapper, EpisodeSeeds]:
    seeded = seeded_env(env, seed)
    return wrap_env(seeded, device), seeded


class ResumableEnv(gym.Wrapper):
    """A training env that a checkpoint can carry mid-episode, with the last observation it
    returned (:func:`env_state`). After :meth:`resume` its next reset (the one the collector
    makes when it is built) returns that observation instead of starting an episode."""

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


# Attributes of a wrapper chain that hold no state of an episode: the links, spaces, specs and
# the constructor's record (``_saved_kwargs``), rebuilt by gym.make.
_INERT = (gym.Env, gym.spaces.Space, gym.envs.registration.EnvSpec)
_INERT_NAMES = ("_saved_kwargs", "metadata", "_metadata", "_cached_spec")


def _encode(value):
    """A plain-data (JSON) form of ``value``, or a ``TypeError`` for what has none."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": value.dtype.str, "shape": list(value.shape)}
    if isinstance(value, np.generic):
        return {"scalar": value.item(), "dtype": value.dtype.str}
    if isinstance(value, np.random.Generator):
        return {"generator": value.bit_generator.state}
    if isinstance(value, (tuple, list)):
        return {type(value).__name__: [_encode(v) for v in value]}
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {"dict": {k: _encode(v) for k, v in value.items()}}
    raise TypeError(type(value).__name__)


# Bit generators a restored np.random.Generator may be built on: numpy's own, named in the state.
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")


_KINDS = ("ndarray", "scalar", "generator", "tuple", "list", "dict")


def _decode(value):
    if not isinstance(value, dict):
        return value
    kind = next((k for k in _KINDS if k in value), None)
    item = value.get(kind)
    if kind == "ndarray":
        return np.array(item, dtype=np.dtype(value["dtype"])).reshape(value["shape"])
    if kind == "scalar":
        return np.dtype(value["dtype"]).type(item)
    if kind == "generator":
        if item.get("bit_generator") not in _BIT_GENERATORS:
            raise ValueError(f"unknown bit generator {item.get('bit_generator')!r}")
        bit_generator = getattr(np.random, item["bit_generator"])()
        bit_generator.state = item
        return np.random.Generator(bit_generator)
    if kind in ("tuple", "list"):
        return (tuple if kind == "tuple" else list)(_decode(v) for v in item)
    if kind == "dict":
        return {k: _decode(v) for k, v in item.items()}
    raise ValueError(f"unknown value kind {kind!r}")


def _layers(env: gym.Env) -> list[gym.Env]:
    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def env_state(env: gym.Env) -> list[dict] | None:
    """Every layer's state of the wrapper chain ``env`` as plain data (JSON), or None where some
    of it is not plain data (a Box2D world, a MuJoCo model): such an env cannot be carried
    mid-episode, and its run keeps no checkpoint."""
    state = []
    for layer in _layers(env):
        attributes = {}
        for name, value in vars(layer).items():
            if name in _INERT_NAMES or isinstance(value, _INERT):
                continue
            try:
                attributes[name] = _encode(value)
            except TypeError:
                return None
        state.append({"class": type(layer).__qualname__, "attributes": attributes})
    return state


def load_env_state(env: gym.Env, state: list[dict]) -> None:
    """Sets :func:`env_state`'s ``state`` on ``env``, a fresh env of the same chain."""
    layers = _layers(env)
    classes = [type(layer).__qualname__ for layer in layers]
    if classes != [layer["class"] for layer in state]:
        raise ValueError(f"the env's wrappers {classes} are not the checkpoint's")
    for layer, saved in zip(layers, state):
        for name, value in saved["attributes"].items():
            if name not in vars(layer) and not hasattr(type(layer), name):  # e.g. _np_random
                raise ValueError(f"{type(layer).__qualname__} has no attribute {name!r}")
            vars(layer)[name] = _decode(value)


def make_lane_env(env: DictConfig, seeds: list[int]) -> tuple[GymWrapper, list[ResumableEnv]]:
    """The lanes' envs as one ``SyncVectorEnv``, each seeding its episodes as :func:`make_env`
    does.

    ``AutoresetMode.DISABLED``: TorchRL resets each lane when its episode ends, as it resets a
    single env, so each lane's transitions are its single run's.
    """
    envs = gym.vector.SyncVectorEnv(
        [lambda s=s: ResumableEnv(seeded_env(env, s)) for s in seeds],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    return GymWrapper(envs, device=None), envs.envs


# -- networks, policies, losses ---------------------------------------------------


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
    # buffer.loss_reduction: "sum" for the paper code's buffer, whose weights carry its 1 / n
    run_reduction = cfg.buffer.get("loss_reduction", "mean")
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


class LaneEGreedyPolicy(nn.Module):
    """Observations ``[lanes, obs]`` -> one-hot actions: each lane's ``TensorDictSequential(QValueActor, EGreedyModule)``.

    Lane ``i`` acts greedily on ``nets[i]`` (through :func:`~torchrl_dqbs.train.steps.module_free_forward`,
    on one row, as its single run's policy does: the same bits), then draws the
    epsilon coin and the random action from ``generators[i]``, in ``EGreedyModule``'s order,
    with ``eps[i]`` (set it in place).
    """

    def __init__(
        self, nets: list[nn.Module], eps: torch.Tensor, generators: list[torch.Generator], spec
    ):
        super().__init__()
        self.eps, self.generators = eps, generators
        self.q = [module_free_forward(net) for net in nets]
        self.actions, self.dtype = spec.shape[-1], spec.dtype

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        explore = exploration_type() in (ExplorationType.RANDOM, None)
        actions = []
        for q, eps, generator, x in zip(self.q, self.eps, self.generators, observation):
            action = greedy_one_hot(q(x))
            if explore:
                coin = torch.rand((), generator=generator) < eps
                random = F.one_hot(
                    torch.randint(self.actions, (), generator=generator), self.actions
                ).to(self.dtype)
                action = torch.where(coin.unsqueeze(-1), random, action)
            actions.append(action)
        return torch.stack(actions)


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


class LaneHardUpdate(HardUpdate):
    """TorchRL's ``HardUpdate`` one lane at a time: ``step(lane)`` copies that lane's parameters
    of a :class:`~torchrl_dqbs.train.steps.LaneLinear` network to its target, as the lane's single run
    copies its network at each of its episode ends."""

    def __init__(self, loss_module):
        super().__init__(loss_module, value_network_update_interval=0)
        self._pairs: dict[int, list] = {}  # lane -> [(source, target)]
        for key, source in self._sources.items(True, True):
            if key[-2] in ("weights", "biases"):  # LaneLinear's ParameterLists, one entry per lane
                target = self._targets.get(("target_" + key[0], *key[1:]))
                self._pairs.setdefault(int(key[-1]), []).append((source, target))

    def step(self, lane: int) -> None:
        for source, target in self._pairs[lane]:
            target.data.copy_(source.data)


# -- replay --------------------------------------------------------------------


def make_sampler(cfg: DictConfig, lane: bool = False):
    """``buffer.sampler`` (``buffer.lane_sampler`` for a lane, where the buffer has one),
    instantiated with the algorithm's chain length: chains for the backward algorithms."""
    chain_steps = cfg.backward_steps if cfg.algo.name in CHAIN_ALGOS else 1
    node = cfg.buffer.get("lane_sampler") if lane else None
    return instantiate(node or cfg.buffer.sampler, backward_steps=chain_steps)


def make_buffer(
    cfg: DictConfig, seeds: list[int], generator: torch.Generator | None = None
) -> TensorDictReplayBuffer:
    """A FIFO storage of ``buffer.size`` transitions with :func:`make_sampler`'s sampler (and
    ``buffer.writer``, built with it, where the buffer has one).

    Lanes: one ``[time, lanes]`` storage, each lane sampled by the sampler its single run would
    use, with the generator its single run's buffer has. ``generator`` (batched lanes): every
    lane drawn at once from it, priorities included
    (:class:`~torchrl_dqbs.samplers.batched.BatchedLaneSampler`)."""
    # "auto": the device of the collected data. On CPU that is the device-less env's
    # None; a storage on "cpu" would cast every written row (a third of an extend).
    if len(seeds) > 1:
        samplers = [make_sampler(cfg, lane=True) for _ in seeds]
        if generator is not None:
            sampler = BatchedLaneSampler(samplers, generator)
        else:
            sampler = LaneSampler(samplers, [torch.Generator().manual_seed(s) for s in seeds])
        return TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer.size * len(seeds), ndim=2, device="auto"),
            sampler=sampler,
            dim_extend=0,
        )
    sampler = make_sampler(cfg)
    writer = cfg.buffer.get("writer")
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.buffer.size, device="auto"),
        sampler=sampler,
        writer=instantiate(writer, sampler) if writer else None,
        generator=torch.Generator().manual_seed(seeds[0]),
    )


def prioritized(rb: TensorDictReplayBuffer) -> bool:
    """Whether ``rb`` draws by priority (every lane's sampler, for lanes)."""
    sampler = rb.sampler
    return (
        sampler.prioritized
        if isinstance(sampler, LaneSampler)
        else (isinstance(sampler, PrioritizedSampler))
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
    train_envs: list[ResumableEnv]  # per lane: its training env (inside the batched one)
    eval_envs: list[tuple]  # per lane: (GymWrapper, EpisodeSeeds) of make_env
    nets: list[nn.Module]  # per lane: its Q-network (its parameters train in place); batched
    # lanes: one, the stacked network of all lanes
    eps: torch.Tensor  # per lane: its epsilon (the policy reads it at every step)
    generators: list[torch.Generator] | None  # lanes: each lane's exploration draws; batched
    # lanes: one, the job's
    bellman_loss: DQNLoss
    sarsa_loss: SARSALoss
    optimizer: torch.optim.Adam  # over every lane's parameters
    gradient_step: Callable
    copy_target: Callable[[int], None]  # the target copy at an episode end of lane i
    rb: TensorDictReplayBuffer
    beta: LambdaScheduler | None  # prioritized replay's importance-sampling exponent
    keys: set
    collector: Collector
    evaluations: batched_lanes.QueuedEvaluations | None = None  # batched lanes' queue

    @property
    def lanes(self) -> bool:
        return self.generators is not None

    def store(self, data) -> None:
        """One collected batch of every lane into the buffer."""
        data = data.select(*self.keys)
        if self.lanes:  # [lanes, frames_per_batch] -> [time, lanes], the storage's layout
            data = data.reshape(len(self.seeds), -1).transpose(0, 1)
        self.rb.extend(data)

    def state_dict(self) -> dict:
        """The learning state as state_dicts and tensors (``torch.load(weights_only=True)``);
        the buffer and the envs are saved apart."""
        target = self.bellman_loss.target_value_network_params.data
        return {
            "nets": [net.state_dict() for net in self.nets],
            "target_params": dict(target.flatten_keys("/").items()),
            "optimizer": self.optimizer.state_dict(),
            "beta_steps": self.beta._step_cnt if self.beta is not None else None,
            "generators": [g.get_state() for g in self.generators or ()],
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        for net, net_state in zip(self.nets, state["nets"], strict=True):
            net.load_state_dict(net_state)
        # in place: loading the loss's state dict would unshare its parameters from the network
        target = TensorDict(state["target_params"], []).unflatten_keys("/")
        self.bellman_loss.target_value_network_params.data.update_(target)
        self.optimizer.load_state_dict(state["optimizer"])
        if self.beta is not None:
            # LambdaScheduler's state is its step count; its state_dict also holds its lambda
            self.beta.load_state_dict({"_step_cnt": state["beta_steps"]})
        for generator, generator_state in zip(
            self.generators or (), state["generators"], strict=True
        ):
            generator.set_state(generator_state)
        torch.set_rng_state(state["torch_rng"])


def build(
    cfg: DictConfig, seeds: list[int], env_states: list | None = None, episode: int = 0
) -> Parts:
    """The parts of a job of ``seeds`` (one: a single run), ready to collect: every random draw
    so far each lane's single run's. ``env_states``: the training envs' states of a checkpoint
    (:func:`env_state`), which the collector built here starts from; else each training env
    starts at episode ``episode``. The caller then loads the rest of the checkpoint."""
    lanes, offset, eps_init = len(seeds) > 1, cfg.eval.seed_offset, cfg.exploration.eps_init
    batched = lanes and cfg.lanes == "batched"
    evaluations, sampler_generator = None, None
    if lanes:
        # per lane, as its single run: the network from torch.manual_seed(seed), then (exact
        # lanes) a generator that continues the global RNG from there (its exploration draws)
        eval_envs, nets, generators = [], [], []
        for seed in seeds:
            eval_envs.append(make_env(cfg.env, seed + offset, cfg.device))
            torch.manual_seed(seed)
            nets.append(make_actor(eval_envs[-1][0], cfg.network.num_cells)[0].module)
            if not batched:
                generators.append(torch.Generator())
                generators[-1].set_state(torch.get_rng_state())
        env, train_envs = make_lane_env(cfg.env, seeds)
        spec = eval_envs[0][0].action_spec
        eps = torch.full((len(seeds),), eps_init, dtype=torch.float32)
        if batched:  # one stacked network, one generator for the policy and one for the sampler
            net = batched_lanes.stacked_network(nets)
            policy_generator, sampler_generator = batched_lanes.job_generators(seeds, 2)
            nets, generators = [net], [policy_generator]
            lane_policy = batched_lanes.BatchedEGreedyPolicy(
                net, eps, policy_generator, env.action_spec
            )
            evaluations = batched_lanes.QueuedEvaluations(
                net,
                eval_envs,
                lambda lane: seeded_env(cfg.env, seeds[lane] + offset),
                cfg.eval.episodes,
                cfg.eval.gamma,
            )
        else:
            net = lane_network(nets)
            lane_policy = LaneEGreedyPolicy(nets, eps, generators, env.action_spec)
        actor = QValueActor(net, in_keys=["observation"], spec=spec)
        policy = TensorDictModule(lane_policy, in_keys=["observation"], out_keys=["action"])
    else:  # the global RNG draws the network and then the exploration
        torch.manual_seed(seeds[0])
        train_envs = [ResumableEnv(seeded_env(cfg.env, seeds[0]))]
        env = wrap_env(train_envs[0], cfg.device)
        eval_envs = [make_env(cfg.env, seeds[0] + offset, cfg.device)]
        actor, generators, spec = make_actor(env, cfg.network.num_cells), None, env.action_spec
        nets = [actor[0].module]
        policy, exploration = make_policy(actor, eps_init, uses_written_out(cfg))
        eps = exploration.eps.view(1)
    bellman_loss, sarsa_loss, optimizer, gradient_step = make_learner(cfg, actor, spec, lanes=lanes)
    if batched:
        copy_target = batched_lanes.StackedHardUpdate(bellman_loss).step
    elif lanes:
        copy_target = LaneHardUpdate(bellman_loss).step
    else:
        target_update = make_target_update(bellman_loss)
        copy_target = lambda lane: target_update.step()  # noqa: E731
    rb = make_buffer(cfg, seeds, sampler_generator)
    for train_env, state in zip(train_envs, env_states or ()):
        load_env_state(train_env, state)
        train_env.resume()  # the collector's first reset returns the observation it was at
    if env_states is None:
        for train_env in train_envs:
            train_env.env.episode = episode  # the collector's first reset starts this episode
    return Parts(
        seeds=list(seeds),
        train_envs=train_envs,
        eval_envs=eval_envs,
        nets=nets,
        eps=eps,
        generators=generators,
        bellman_loss=bellman_loss,
        sarsa_loss=sarsa_loss,
        optimizer=optimizer,
        gradient_step=gradient_step,
        copy_target=copy_target,
        rb=rb,
        beta=(make_beta_scheduler(rb, cfg.buffer.beta) if prioritized(rb) else None),
        keys=stored_keys(bellman_loss, sarsa_loss),
        evaluations=evaluations,
        # last: building the collector resets the envs (a restored env resumes where it was) and
        # calls the policy once (each lane's first draws, as in its run)
        collector=make_collector(env, policy, cfg.frames_per_batch),
    )
