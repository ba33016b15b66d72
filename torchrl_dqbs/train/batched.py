"""Batched lanes (``lanes=batched``; ``lanes=auto``, the default, wherever they cover the job): a
lane is its single run in distribution, not in bits.

Exact lanes (``lanes=exact``, :mod:`~torchrl_dqbs.train.build`) keep every lane bitwise its single
run by doing per lane what a single run does: one policy forward and one set of random draws
per lane and step, per-lane optimizer tensors, per-lane sampler draws, one evaluation after
another. Batched lanes do each of these once for all lanes of a job:

- the network is a stack: per layer one ``[lanes, out, in]`` weight and ``[lanes, out]`` bias
  (:class:`StackedLinear`, a ``baddbmm``), each lane initialised as its single run's network
  from ``torch.manual_seed(seed)``, trained with ``Adam(fused=True)`` over the stacked tensors
  by :class:`~torchrl_dqbs.train.fused.FusedSteps`' written-out steps (``fused=auto``) or by the
  loss modules and :func:`~torchrl_dqbs.train.steps.lane_loss_steps` (``fused=false``), the same
  bits (``tests/test_batched.py``); a lane's target copy is a slice copy (:class:`StackedHardUpdate`);
- the exploration policy (:class:`BatchedEGreedyPolicy`): one forward on ``[lanes, obs]``, the
  epsilon coins and random actions one draw each from one generator for the job;
- replay: :class:`~torchrl_dqbs.samplers.batched.BatchedLaneSampler`, one draw for all lanes
  and the chains walked and restarted for all at once; with prioritized replay all lanes'
  priorities in one sum tree, each lane drawn from its own segment of it, and every priority
  update one pass over all lanes;
- evaluation (:class:`QueuedEvaluations`): an evaluation is of the lane's network at its
  evaluation point (its parameters are copied then); queued ones run together, one forward
  per step for all their greedy episodes, when every running lane has one queued, before a
  checkpoint, and at the end.

The envs' steps are one gymnasium ``SyncVectorEnv`` through TorchRL's ``GymWrapper`` in both
modes. Batched lanes refuse what they cannot do (:func:`refuse`).

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the
library never imports it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.objectives import HardUpdate

from torchrl_dqbs.train.steps import StackedLinear, greedy_one_hot, linear_relu_layers

# A greedy episode longer than this is cut (an env without a step limit).
MAX_EVAL_STEPS = 100_000


def job_generators(seeds: list[int], n: int) -> list[torch.Generator]:
    """``n`` generators for a job of ``seeds``, seeded from all of them (``numpy.random.SeedSequence``):
    another set or order of seeds draws otherwise."""
    states = np.random.SeedSequence(list(seeds)).generate_state(n, dtype=np.uint64)
    return [torch.Generator().manual_seed(int(s) >> 1) for s in states]


# -- the stacked network -----------------------------------------------------------


def stacked_network(nets: list[nn.Module]) -> nn.Sequential:
    """Plain ``Linear``/``ReLU`` stacks of one architecture as one stacked network (copies of
    their parameters, by ``torch.func.stack_module_state``): ``[lanes, rows, in]`` ->
    ``[lanes, rows, out]``."""
    layers = linear_relu_layers(nets[0])
    if layers is None or any(
        linear_relu_layers(net) is None or len(linear_relu_layers(net)) != len(layers)
        for net in nets
    ):
        raise ValueError(
            "batched lanes need nets of nn.Linear and nn.ReLU layers, one architecture."
        )
    params, _ = torch.func.stack_module_state(nets)
    return nn.Sequential(
        *(
            StackedLinear(params[f"{i}.weight"].detach(), params[f"{i}.bias"].detach())
            if type(layer) is nn.Linear
            else nn.ReLU()
            for i, layer in enumerate(layers)
        )
    )


def stacked_forward(layers: list[tuple[torch.Tensor, torch.Tensor] | None], x: torch.Tensor):
    """A stacked network's forward on its parameters ``layers`` (``(weight, bias)``, or None for
    a ReLU): ``[lanes, rows, in]`` -> ``[lanes, rows, out]``, the kernels of :class:`StackedLinear`."""
    for layer in layers:
        if layer is None:
            x = torch.relu(x)
        else:
            weight, bias = layer
            x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
    return x


def _parameters(net: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
    return [(m.weight, m.bias) if type(m) is StackedLinear else None for m in net]


class StackedHardUpdate(HardUpdate):
    """TorchRL's ``HardUpdate`` one lane at a time on a stacked network: ``step(lane)`` copies
    that lane's slice of every parameter to its target, as the lane's single run copies its
    network at each of its episode ends."""

    def __init__(self, loss_module):
        super().__init__(loss_module, value_network_update_interval=0)
        self._pairs = []  # (source, target) stacked parameters
        for key, source in self._sources.items(True, True):
            if key[-1] in ("weight", "bias"):
                self._pairs.append((source, self._targets.get(("target_" + key[0], *key[1:]))))

    def step(self, lane: int) -> None:
        for source, target in self._pairs:
            target.data[lane].copy_(source.data[lane])


class BatchedEGreedyPolicy(nn.Module):
    """Observations ``[lanes, obs]`` -> one-hot actions: every lane's epsilon-greedy action at once.

    One forward of the stacked network, the greedy rule of TorchRL's ``QValueModule``
    (:func:`~torchrl_dqbs.train.steps.greedy_one_hot`), then, exploring (``ExplorationType.RANDOM``
    or none set, as ``EGreedyModule``), one draw of every lane's epsilon coin and one of every
    lane's random action from ``generator``, with ``eps[i]`` for lane ``i`` (set it in place).
    """

    def __init__(self, net: nn.Sequential, eps: torch.Tensor, generator: torch.Generator, spec):
        super().__init__()
        self.net, self.eps, self.generator = net, eps, generator
        self.actions, self.dtype = spec.shape[-1], spec.dtype

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action = greedy_one_hot(self.net(observation.unsqueeze(-2)).squeeze(-2))
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return action
        lanes = observation.shape[:-1]
        coin = torch.rand(lanes, generator=self.generator) < self.eps
        random = F.one_hot(
            torch.randint(self.actions, lanes, generator=self.generator), self.actions
        ).to(self.dtype)
        return torch.where(coin.unsqueeze(-1), random, action)


# -- evaluation -----------------------------------------------------------------------


@dataclass
class EvalPoint:
    """An evaluation asked for by lane ``lane``: what its ``eval.csv`` row and scalars record of
    that moment. ``number``: the lane's evaluations before it (its episodes' seeds follow)."""

    lane: int
    episode: int
    frames: int
    number: int
    eps: float
    loss: float


def discounted_return(rewards: torch.Tensor, gamma: float) -> float:
    """``sum_t gamma^t r_t`` of one episode's rewards, in float64."""
    reward = rewards.reshape(-1).double()
    return float((reward * gamma ** torch.arange(reward.numel(), dtype=torch.float64)).sum())


class QueuedEvaluations:
    """Batched lanes' evaluations: queued at their evaluation points, run together.

    :meth:`add` copies the lane's parameters (its network at that point); :meth:`run` plays the
    greedy episodes of every queued evaluation at once (``episodes`` each, the episode seeds of
    the lane's evaluation env as :func:`~torchrl_dqbs.train.loop.evaluate` meets them), one
    forward of the stacked parameters per step for all unfinished episodes, and returns each
    evaluation's mean discounted return, in the order they were queued.

    Args:
        net: the job's stacked network (:func:`stacked_network`).
        eval_envs: per lane, ``(GymWrapper, EpisodeSeeds)`` of its evaluation env: its seeds,
            specs and conversions; further envs of the same seeds are made as needed.
        make_env: ``lane -> EpisodeSeeds``, another evaluation env of that lane.
    """

    def __init__(self, net: nn.Sequential, eval_envs: list[tuple], make_env, episodes: int, gamma):
        self.net, self.episodes, self.gamma, self.make_env = net, episodes, gamma, make_env
        self.wrapper = eval_envs[0][0]  # specs and conversions (every lane's env is the same id)
        self.pools = [[seeded] for _, seeded in eval_envs]  # per lane: its evaluation envs
        self.queue: list[tuple[EvalPoint, list]] = []

    def __len__(self) -> int:
        return len(self.queue)

    def waiting(self) -> set[int]:
        """The lanes with an evaluation queued."""
        return {point.lane for point, _ in self.queue}

    def add(self, point: EvalPoint) -> None:
        snapshot = [
            None if layer is None else tuple(t[point.lane].detach().clone() for t in layer)
            for layer in _parameters(self.net)
        ]
        self.queue.append((point, snapshot))

    @torch.no_grad()
    def run(self) -> list[tuple[EvalPoint, float]]:
        """Every queued evaluation's return (the queue empties)."""
        queue, self.queue = self.queue, []
        if not queue:
            return []
        m, wrapper = self.episodes, self.wrapper
        # each episode's parameters: its evaluation's snapshot, [episodes, ...]
        layers = [
            None
            if layer[0] is None
            else tuple(torch.stack(t).repeat_interleave(m, 0) for t in zip(*layer))
            for layer in zip(*(snapshot for _, snapshot in queue))  # per layer, every snapshot's
        ]
        envs, used = [], {}
        for point, _ in queue:
            pool = self.pools[point.lane]
            for i in range(m):
                n = used.get(point.lane, 0)
                used[point.lane] = n + 1
                if n == len(pool):
                    pool.append(self.make_env(point.lane))
                pool[n].episode = point.number * m + i  # evaluation j meets the same starts
                envs.append(pool[n])
        action_spec = wrapper.action_spec
        dtype = wrapper.observation_spec["observation"].dtype
        reward_dtype = wrapper.reward_spec.dtype
        observations = [env.reset()[0] for env in envs]
        rewards = [[] for _ in envs]
        active, playing = list(range(len(envs))), layers
        for _ in range(MAX_EVAL_STEPS):
            x = torch.as_tensor(np.stack([observations[i] for i in active])).to(dtype)
            q = stacked_forward(playing, x.unsqueeze(1)).squeeze(1)
            actions = action_spec.to_numpy(greedy_one_hot(q), safe=False)
            still = []
            for i, action in zip(active, actions):
                observation, reward, terminated, truncated, _ = envs[i].step(action)
                observations[i] = observation
                rewards[i].append(reward)
                if not (terminated or truncated):
                    still.append(i)
            if not still:
                break
            if len(still) < len(active):  # the unfinished episodes' parameters only
                index = torch.tensor(still)
                playing = [
                    None if lay is None else (lay[0][index], lay[1][index]) for lay in layers
                ]
            active = still
        returns = [
            discounted_return(torch.tensor(r, dtype=reward_dtype), self.gamma) for r in rewards
        ]
        return [
            (point, sum(returns[j * m : (j + 1) * m]) / m) for j, (point, _) in enumerate(queue)
        ]
