"""The private members of torch, torchrl and tensordict that torchrl_dqbs touches, each with why
no public way exists.

Every use of such a member goes through a name here, so that an upgrade that renames or drops
one breaks in this module only. Sections by library, then by the class or module that owns the
member; the application (``torchrl_dqbs.train``) adds its entries to the same sections. Hooks of
TorchRL's contracts that a subclass overrides or calls through ``super()`` (``Sampler._empty``,
``PrioritizedSampler._init``, ``LossModule._AcceptedKeys``, ...) are not listed.

Library module: imports torch, tensordict and torchrl only (hydra's configs lazily).
"""

from __future__ import annotations

import importlib
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.sample_units import Sequence
from torchrl.data.utils import _find_action_space
from torchrl.objectives.utils import _GAMMA_LMBDA_DEPREC_ERROR

# == torch =========================================================================================

# -- state_dict --------------------------------------------------------------------------------------


def copy_state_dict_metadata(source, target) -> None:
    """Gives ``target`` (a rebuilt state_dict mapping) ``source``'s ``_metadata``, if it has one."""
    # Module.state_dict() records each submodule's version in this private attribute, which
    # load_state_dict reads; a copied mapping must carry it, and nothing public sets it
    if hasattr(source, "_metadata"):
        target._metadata = source._metadata


# == tensordict ====================================================================================
# (none)

# == torchrl =======================================================================================

# -- the compiled extension ------------------------------------------------------------------------


def load_extension() -> None:
    """Imports ``torchrl._torchrl``, raising the loader's own ``ImportError`` if it fails."""
    # torchrl swallows that error and only leaves its tree classes None; the module is private.
    importlib.import_module("torchrl._torchrl")


# -- Storage, TensorStorage ------------------------------------------------------------------------


def storage_data(storage) -> Any:
    """The TensorDict (or other data) a storage holds; None for a storage without any."""
    # no public accessor returns the whole allocation (TensorStorage.get slices to the written part)
    return getattr(storage, "_storage", None)


def storage_len(storage) -> int:
    """``len(storage)``, the transitions written."""
    # len() goes through torch.compile's disable wrapper, several us a call on the chain path
    return storage._len


def set_storage_len(storage, length: int) -> None:
    """Sets a storage's count of written transitions (a view storage over another's data)."""
    # a storage counts its writes itself; nothing public sets the count
    storage._len = length


def storage_time_len(storage) -> int:
    """The written time slots (dimension 0) of a storage."""
    # public only as storage.shape[0], which calls len() twice and builds a torch.Size
    return storage._len_along_dim0


def last_cursor(storage) -> int | None:
    """The time slot of a storage's last write, None where it knows none (e.g. loaded)."""
    # the write cursor has no public getter; TorchRL's own Sequence unit reads it so
    return storage._last_cursor_index


def newest_slot(storage, written: int) -> int:
    """The newest written time slot among ``written``, by TorchRL's own rule."""
    # Sequence._newest_index is a private static method, with no public equivalent
    return Sequence._newest_index(storage, written)


def attached_entities(storage):
    """The entities (replay buffers) attached to a storage, which its writes must mark."""
    # no public iterator; TorchRL's writers mark them through this one
    return storage._attached_entities_iter()


# -- Sampler, Storage, Writer: the buffer's generator ----------------------------------------------


def rng(component) -> torch.Generator | None:
    """The generator a replay buffer handed its sampler or storage (None: the global one)."""
    # ReplayBuffer.set_rng writes it to a private attribute, which has no public getter
    return component._rng


def set_rng(component, generator: torch.Generator | None) -> None:
    """Hands a sampler or storage a generator, as ``ReplayBuffer.set_rng`` does."""
    # samplers and storages have no public setter; set_rng is the buffer's, for its own parts only
    component._rng = generator


# -- Writer ----------------------------------------------------------------------------------------


def writer_storage(writer) -> Any:
    """The storage a writer writes to."""
    # Writer.register_storage keeps it in a private attribute, with no public getter
    return writer._storage


# -- PrioritizedSampler ----------------------------------------------------------------------------


def sum_tree(sampler):
    """A prioritized sampler's sum tree: each slot's ``(p + eps) ** alpha``."""
    # no public read of a slot's priority; PrioritizedSampler.sample reads the tree itself
    return sampler._sum_tree


def min_tree(sampler):
    """A prioritized sampler's min tree (the ``p_min`` of its importance weights)."""
    # no public read of the minimum; PrioritizedSampler.sample reads the tree itself
    return sampler._min_tree


def max_priority(sampler) -> float | torch.Tensor | None:
    """The largest priority a prioritized sampler has set, None before any."""
    # public only through default_priority, which reads 1.0 both before any and after a 1.0
    return sampler._max_priority[0]


def priority_eps(sampler) -> float:
    """A prioritized sampler's ``eps``, added to every priority."""
    # PrioritizedSampler has public alpha and beta, but no eps getter
    return sampler._eps


def max_priority_within_buffer(sampler) -> bool:
    """A prioritized sampler's ``max_priority_within_buffer`` setting."""
    # a constructor argument PrioritizedSampler keeps with no public getter
    return sampler._max_priority_within_buffer


# -- LossModule, torchrl.objectives ----------------------------------------------------------------


def reduce_loss(
    loss, value: torch.Tensor, tensordict, weights: torch.Tensor | None
) -> torch.Tensor:
    """``value`` reduced as ``loss``'s reduction says, with TorchRL's weights and masks."""
    # LossModule's reduction (weighted mean, loss masks) is a private method, with no public one
    return loss._reduce_loss(value, tensordict=tensordict, weights=weights)


def clear_weakrefs(loss, *tensordicts) -> None:
    """What TorchRL's losses do at the end of a forward under torch.compile."""
    # LossModule's private method; every TorchRL loss's forward ends with it
    loss._clear_weakrefs(*tensordicts)


# TorchRL's losses refuse ``gamma=`` with this message; it is a private constant.
GAMMA_DEPRECATION_ERROR: str = _GAMMA_LMBDA_DEPREC_ERROR

# ``"one_hot"`` / ``"categorical"`` ... from a name or a spec, as TorchRL's losses read it; private.
find_action_space = _find_action_space


# -- LambdaScheduler (torchrl.data.replay_buffers.scheduler) ---------------------------------------


def scheduler_steps(scheduler) -> int:
    """The number of ``step()`` calls a parameter scheduler has made."""
    # its state_dict holds the count beside its lambda (code): the count alone has no getter
    return scheduler._step_cnt


def set_scheduler_steps(scheduler, steps: int) -> None:
    """Sets a parameter scheduler's count of ``step()`` calls (its whole state)."""
    # load_state_dict takes the private key; there is no public setter
    scheduler.load_state_dict({"_step_cnt": steps})


# -- MultiStepTransform ----------------------------------------------------------------------------


def multistep_window(transform) -> Any:
    """The steps a ``MultiStepTransform`` holds until their successors come (its last
    ``n_steps`` inputs, a TensorDict; None before its first write)."""
    # a plain attribute, outside its state_dict, with no public getter
    return transform._buffer


def set_multistep_window(transform, window) -> None:
    """Sets the steps a ``MultiStepTransform`` holds (:func:`multistep_window`'s)."""
    # no public setter: a resumed buffer's transform continues from the checkpoint's steps
    transform._buffer = window


# -- torchrl.trainers (hydra configs) --------------------------------------------------------------


def normalize_hydra_key(key: Any) -> NestedKey:
    """A Hydra list (``[next, done]``) as a nested key, as TorchRL's loss configs read it."""
    # a private helper of TorchRL's configs, imported here (with omegaconf) only when called
    from torchrl.trainers.algorithms.configs.common import _normalize_hydra_key

    return _normalize_hydra_key(key)
