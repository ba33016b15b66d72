"""Hydra configs of the DQBS components, in TorchRL's ConfigStore.

Importing this module (it needs hydra, which the library itself does not) imports
TorchRL's own configs and adds, with TorchRL's conventions:

=========  ========================  ======================================
group      name                      config
=========  ========================  ======================================
sampler    ``backward``              :class:`BackwardSamplerConfig`
sampler    ``prioritized_backward``  :class:`PrioritizedBackwardSamplerConfig`
loss       ``dqbs``                  :class:`DQBSLossConfig`
loss       ``sarsa``                 :class:`SARSALossConfig`
=========  ========================  ======================================

So a TorchRL DQN trainer config becomes a DQBS one with two defaults::

    - sampler@replay_buffer.sampler: backward   # with stepwise: true
    - loss@loss: dqbs

and a ``tensordict`` replay buffer (the plain one drops the keys the loss reads).

Examples:
    >>> import hydra
    >>> from hydra.core.config_store import ConfigStore
    >>> from torchrl_dqbs.configs import BackwardSamplerConfig  # registers the configs
    >>> "backward.yaml" in ConfigStore.instance().repo["sampler"]
    True
    >>> sampler = hydra.utils.instantiate(BackwardSamplerConfig(backward_steps=3, stepwise=True))
    >>> sampler
    BackwardSampler(backward_steps=3, end_key=('next', 'done'), traj_key=('collector', 'traj_ids'))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING
from torchrl.trainers.algorithms.configs.data import SamplerConfig
from torchrl.trainers.algorithms.configs.objectives import DQNLossConfig, LossConfig

from torchrl_dqbs import _compat

__all__ = [
    "BackwardSamplerConfig",
    "DQBSLossConfig",
    "PrioritizedBackwardSamplerConfig",
    "SARSALossConfig",
    "make_dqbs_loss",
]


@dataclass
class BackwardSamplerConfig(SamplerConfig):
    """Hydra configuration for :class:`~torchrl_dqbs.BackwardSampler`.

    Every kwarg accepted by ``BackwardSampler.__init__`` is exposed as a field here.
    With TorchRL's trainers (one ``rb.sample()`` per optimization step) set
    ``stepwise: true``. With ``end_keys`` set, ``end_key`` at its default is not passed on
    (the sampler refuses both).
    """

    _target_: str = "torchrl_dqbs.configs._make_backward_sampler"
    backward_steps: int = 3
    end_key: Any = ("next", "done")
    end_keys: Any = None
    traj_key: Any = ("collector", "traj_ids")
    action_key: Any = "action"
    chain_keys: bool = True
    stepwise: bool = False


@dataclass
class PrioritizedBackwardSamplerConfig(BackwardSamplerConfig):
    """Hydra configuration for :class:`~torchrl_dqbs.PrioritizedBackwardSampler`.

    Every kwarg accepted by ``PrioritizedBackwardSampler.__init__`` is exposed as a
    field here, but ``dtype`` (the priority trees' default is kept).
    """

    _target_: str = "torchrl_dqbs.configs._make_prioritized_backward_sampler"
    max_capacity: int = MISSING
    alpha: float = MISSING
    beta: float = MISSING
    eps: float = 1e-8
    squared_td_error: bool = True
    reduction: str = "max"
    max_priority_within_buffer: bool = False
    device: Any = None


def _sampler_kwargs(kwargs: dict) -> dict:
    """A config passes every field, ``end_key`` at its default too: dropped beside ``end_keys``,
    which the samplers refuse with an ``end_key``."""
    end_key = _compat.normalize_hydra_key(kwargs.get("end_key"))
    if kwargs.get("end_keys") is not None and end_key == BackwardSamplerConfig.end_key:
        kwargs.pop("end_key")
    return kwargs


def _make_backward_sampler(**kwargs):
    from torchrl_dqbs.samplers import BackwardSampler

    return BackwardSampler(**_sampler_kwargs(kwargs))


def _make_prioritized_backward_sampler(**kwargs):
    from torchrl_dqbs.samplers import PrioritizedBackwardSampler

    return PrioritizedBackwardSampler(**_sampler_kwargs(kwargs))


# The tensordict keys a loss config may set, as TorchRL's DQNLossConfig names them.
_LOSS_KEYS = (
    "action_key",
    "action_value_key",
    "value_key",
    "reward_key",
    "done_key",
    "terminated_key",
    "priority_key",
    "priority_weight_key",
)


def _make_loss(loss_class, kwargs, key_names=_LOSS_KEYS):
    """TorchRL's ``_make_dqn_loss``, for any class: keys via set_keys, gamma via the estimator."""
    tensor_keys = {}
    for key in key_names:
        value = kwargs.pop(key, None)
        if value is not None:
            tensor_keys[key.removesuffix("_key")] = _compat.normalize_hydra_key(value)
    gamma = kwargs.pop("gamma", None)
    value_network = kwargs.get("value_network")
    if value_network is not None and hasattr(value_network, "_target_"):
        kwargs["value_network"] = value_network()
    loss = loss_class(**kwargs)
    if tensor_keys:
        loss.set_keys(**tensor_keys)
    if gamma is not None:
        loss.make_value_estimator(gamma=gamma)
    return loss


@dataclass
class DQBSLossConfig(DQNLossConfig):
    """Hydra configuration for :class:`~torchrl_dqbs.DQBSLoss`.

    Every field of TorchRL's ``DQNLossConfig`` (``DQBSLoss`` takes ``DQNLoss``'s
    kwargs), plus ``backward_step_key``.
    """

    backward_step_key: Any = None
    _target_: str = "torchrl_dqbs.configs.make_dqbs_loss"


def make_dqbs_loss(*args, **kwargs):
    """:class:`~torchrl_dqbs.DQBSLoss` from ``DQNLossConfig``'s fields, as TorchRL's
    ``_make_dqn_loss`` builds ``DQNLoss``. Public, so that a TorchRL config's own ``loss`` node
    becomes DQBS with ``loss._target_=torchrl_dqbs.configs.make_dqbs_loss`` (docs/port.md)."""
    from torchrl_dqbs.objectives import DQBSLoss

    if args:
        kwargs["value_network"] = args[0]
    return _make_loss(DQBSLoss, kwargs, (*_LOSS_KEYS, "backward_step_key"))


@dataclass
class SARSALossConfig(LossConfig):
    """Hydra configuration for :class:`~torchrl_dqbs.SARSALoss`.

    Every kwarg accepted by ``SARSALoss.__init__`` is exposed as a field here, with
    the tensordict keys and ``gamma`` as in TorchRL's ``DQNLossConfig``.
    """

    value_network: Any = None
    loss_function: str = "l2"
    delay_value: bool = False
    action_space: Any = None
    gamma: float | None = None
    reduction: str | None = None
    use_prioritized_weights: Any = "auto"
    action_key: Any = None
    action_value_key: Any = None
    value_key: Any = None
    reward_key: Any = None
    done_key: Any = None
    terminated_key: Any = None
    priority_key: Any = None
    priority_weight_key: Any = None
    _target_: str = "torchrl_dqbs.configs._make_sarsa_loss"

    def __post_init__(self) -> None:
        super().__post_init__()


def _make_sarsa_loss(*args, **kwargs):
    from torchrl_dqbs.objectives import SARSALoss

    if args:
        kwargs["value_network"] = args[0]
    return _make_loss(SARSALoss, kwargs)


def _register_configs() -> None:
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(group="sampler", name="backward", node=BackwardSamplerConfig)
    cs.store(group="sampler", name="prioritized_backward", node=PrioritizedBackwardSamplerConfig)
    cs.store(group="loss", name="dqbs", node=DQBSLossConfig)
    cs.store(group="loss", name="sarsa", node=SARSALossConfig)


_register_configs()
