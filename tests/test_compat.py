"""torchrl_dqbs._compat: the library reaches TorchRL's private members through it only, and
each entry reads what TorchRL's public path (where there is one) reads."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import (
    LazyTensorStorage,
    OneHot,
    PrioritizedSampler,
    RandomSampler,
    ReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers.sample_units import Sequence
from torchrl.data.replay_buffers.scheduler import LambdaScheduler
from torchrl.data.replay_buffers.writers import Writer
from torchrl.envs.transforms import MultiStepTransform
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss
from torchrl.objectives.common import LossModule

import torchrl_dqbs
from torchrl_dqbs import _compat
from torchrl_dqbs.objectives import SARSALoss
from torchrl_dqbs.samplers import _extension

PACKAGE = Path(torchrl_dqbs.__file__).parent
# every module of the package but _compat itself: the library and the application
LIBRARY = sorted(p for p in PACKAGE.rglob("*.py") if p.name != "_compat.py")
LIBS = {"torch", "torchrl", "tensordict"}
# Hooks of TorchRL's contracts that a subclass overrides and calls (through super(), or on
# the samplers a composite sampler holds): allowed outside _compat.
HOOKS = {"_empty", "_init", "_AcceptedKeys"}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


class _PlainWriter(Writer):  # Writer's own attributes, without a subclass's
    add = extend = _empty = dumps = loads = state_dict = load_state_dict = None


class _PlainLoss(LossModule):  # LossModule's own attributes, without a subclass's
    def forward(self, tensordict):
        return tensordict


# The TorchRL bases whose constructors set private attributes, built bare.
_INSTANCES = {
    PrioritizedSampler: lambda: PrioritizedSampler(4, 1.0, 1.0),
    Writer: _PlainWriter,
    LossModule: _PlainLoss,
    LambdaScheduler: lambda: LambdaScheduler(
        ReplayBuffer(sampler=PrioritizedSampler(4, 1.0, 1.0)), "beta", lambda n: 0.0
    ),
    MultiStepTransform: lambda: MultiStepTransform(3, 0.9),
}


def _torchrl_names(cls: type) -> set[str]:
    """The private names the torch/torchrl/tensordict classes in ``cls``'s MRO define: class
    members, and the instance attributes their constructors set."""
    names = set()
    for base in cls.__mro__:
        if base.__module__.split(".")[0] not in LIBS:
            continue
        names |= {n for n in vars(base) if _private(n)}
        if base in _INSTANCES:
            names |= {n for n in vars(_INSTANCES[base]()) if _private(n)}
    return names


# Those of any TorchRL object a library module holds (a storage, a sampler, a writer, a loss).
_HELD = (
    PrioritizedSampler,
    LazyTensorStorage,
    Writer,
    DQNLoss,
    Sequence,
    LambdaScheduler,
    MultiStepTransform,
)
# torch's private attribute of a state_dict mapping (an OrderedDict, not a torch class)
TORCHRL_PRIVATE = (set().union(*map(_torchrl_names, _HELD)) | {"_metadata"}) - HOOKS


def _private_uses(source: str, namespace: dict, name: str) -> list[str]:
    """Where the module ``source`` (its classes in ``namespace``) reaches a private member of
    torch, torchrl or tensordict."""
    found = []

    def visit(node, cls=None):
        if isinstance(node, ast.ClassDef):
            cls = namespace.get(node.name)
        where = f"{name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Attribute) and _private(node.attr) and node.attr not in HOOKS:
            receiver = node.value
            if isinstance(receiver, ast.Name) and receiver.id == "self" and cls is not None:
                if node.attr in _torchrl_names(cls):  # inherited from a TorchRL base
                    found.append(f"{where} self.{node.attr}")
            elif node.attr in TORCHRL_PRIVATE:
                found.append(f"{where} .{node.attr}")
        elif isinstance(node, ast.ImportFrom) and node.module:
            parts = node.module.split(".")
            if parts[0] in LIBS:
                for alias in node.names:
                    if _private(alias.name) or any(map(_private, parts)):
                        found.append(f"{where} from {node.module} import {alias.name}")
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) in _GETTERS:
            attribute = node.args[1] if len(node.args) > 1 else None
            if isinstance(attribute, ast.Constant) and attribute.value in TORCHRL_PRIVATE:
                found.append(f"{where} {node.func.id}(..., {attribute.value!r})")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            parts = node.value.split(".")  # a module path, e.g. for importlib
            if parts[0] in LIBS and len(parts) > 1 and any(map(_private, parts)):
                found.append(f"{where} {node.value!r}")
        for child in ast.iter_child_nodes(node):
            visit(child, cls)

    visit(ast.parse(source))
    return found


_GETTERS = ("getattr", "hasattr", "setattr")


def _module_uses(path: Path) -> list[str]:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    # configs is not imported: that registers TorchRL's configs, which clash with the trainer's
    # conf/ in other tests' compositions (its classes reach no TorchRL base's members anyway)
    # (__main__ runs the report's command line when imported)
    skip = path.name in ("configs.py", "__main__.py")
    module = {} if skip else vars(importlib.import_module(name))
    return _private_uses(path.read_text(), module, path.name)


def test_the_package_reaches_private_members_only_through_compat():
    found = [use for path in LIBRARY for use in _module_uses(path)]
    assert not found, f"private torch/torchrl/tensordict members outside _compat: {found}"


PROBE = """
import importlib
from torchrl.data.replay_buffers.samplers import PrioritizedSampler
from torchrl.data.utils import _find_action_space

class Mine(PrioritizedSampler):
    def f(self, storage, loss):
        importlib.import_module("torchrl._torchrl")
        self._empty()  # a hook: allowed
        return self._sum_tree, storage._len, getattr(storage, "_storage", None), loss._reduce_loss

class Own:
    def f(self, sampler):
        return self._sum_tree, self._newest, sampler._newest  # its own names: not TorchRL's
"""


def test_the_guard_finds_each_form_of_access():
    namespace = {}
    exec(compile(PROBE, "probe", "exec"), namespace)
    found = [use.split(" ", 1)[1] for use in _private_uses(PROBE, namespace, "probe")]
    assert found == [
        "from torchrl.data.utils import _find_action_space",
        "'torchrl._torchrl'",
        "self._sum_tree",
        "._len",
        "getattr(..., '_storage')",
        "._reduce_loss",
    ]


# -- each entry against TorchRL's public path ---------------------------------------------------


def _data(n: int, lanes: int | None = None) -> TensorDict:
    shape = [n] if lanes is None else [n, lanes]
    return TensorDict({"obs": torch.arange(float(n * (lanes or 1))).reshape(shape)}, shape)


def test_storage_entries():
    storage = LazyTensorStorage(5)
    rb = ReplayBuffer(storage=storage, sampler=RandomSampler())
    assert _compat.storage_data(storage) is None  # nothing allocated before the first write
    rb.extend(_data(7))  # wraps: slots 0, 1 hold the last two rows
    assert _compat.storage_len(storage) == len(storage) == 5
    assert _compat.last_cursor(storage) == 1
    assert _compat.newest_slot(storage, 5) == 1
    assert _compat.storage_data(storage)["obs"].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert list(_compat.attached_entities(storage)) == [rb]  # the buffer marks its sampler
    assert _compat.writer_storage(rb._writer) is storage
    assert _compat.storage_data(RandomSampler()) is None  # not a storage at all

    lanes = LazyTensorStorage(3 * 4, ndim=2)
    ReplayBuffer(storage=lanes, dim_extend=0).extend(_data(3, lanes=4))
    assert _compat.storage_time_len(lanes) == lanes.shape[0] == 3
    view = LazyTensorStorage(4)
    ReplayBuffer(storage=view).extend(_data(4))
    _compat.set_storage_len(view, 2)
    assert len(view) == 2


def test_rng_entries():
    generator = torch.Generator().manual_seed(0)
    rb = ReplayBuffer(storage=LazyTensorStorage(10), generator=generator)
    assert _compat.rng(rb.sampler) is generator and _compat.rng(rb.storage) is generator
    sampler, storage = RandomSampler(), LazyTensorStorage(10)
    ReplayBuffer(storage=storage, sampler=sampler).extend(_data(10))
    mine = torch.Generator()
    _compat.set_rng(storage, mine)  # RandomSampler draws with its storage's generator
    mine.manual_seed(3)
    first = sampler.sample(storage, 8)[0]
    mine.manual_seed(3)
    assert torch.equal(sampler.sample(storage, 8)[0], first)
    _compat.set_rng(sampler, mine)
    assert _compat.rng(sampler) is mine


def test_prioritized_entries():
    sampler = PrioritizedSampler(8, alpha=0.5, beta=1.0, eps=1e-3, max_priority_within_buffer=True)
    assert _compat.max_priority(sampler) is None and sampler.default_priority == 1.0
    storage = LazyTensorStorage(8)
    TensorDictReplayBuffer(storage=storage, sampler=sampler).extend(_data(8))
    sampler.update_priority(torch.tensor([3, 5]), torch.tensor([4.0, 0.25]))
    assert _compat.sum_tree(sampler)[3] == pytest.approx((4.0 + 1e-3) ** 0.5, rel=1e-6)
    assert _compat.min_tree(sampler).query(0, 8) == pytest.approx((0.25 + 1e-3) ** 0.5, rel=1e-6)
    assert float(_compat.max_priority(sampler)) == pytest.approx(4.0)
    assert _compat.priority_eps(sampler) == 1e-3
    assert _compat.max_priority_within_buffer(sampler) is True


def test_loss_entries():
    actor = QValueActor(nn.Linear(2, 3), in_keys=["obs"], spec=OneHot(3))
    loss = DQNLoss(actor, action_space="one-hot")
    value, weights = torch.tensor([1.0, 4.0]), torch.tensor([3.0, 1.0])
    reduced = _compat.reduce_loss(loss, value, TensorDict(batch_size=[2]), weights)
    assert reduced.item() == pytest.approx((3 * 1 + 1 * 4) / 4)  # TorchRL's weighted mean
    _compat.clear_weakrefs(loss, TensorDict(), "value_network_params")  # a no-op when eager
    assert _compat.find_action_space("one-hot") == "one_hot"
    assert _compat.find_action_space(OneHot(3)) == "one_hot"
    with pytest.raises(TypeError) as error:
        SARSALoss(actor, gamma=0.9)
    assert str(error.value) == _compat.GAMMA_DEPRECATION_ERROR
    with pytest.raises(TypeError) as stock:
        DQNLoss(actor, gamma=0.9)
    assert str(stock.value) == str(error.value)


@pytest.mark.slow
def test_normalize_hydra_key():
    # In a process of its own: the import registers TorchRL's configs in Hydra's ConfigStore,
    # which would clash with the trainer's conf/ in other tests' compositions.
    pytest.importorskip("omegaconf")
    code = (
        "from torchrl_dqbs import _compat\n"
        "assert _compat.normalize_hydra_key(['next', 'done']) == ('next', 'done')\n"
        "assert _compat.normalize_hydra_key(['action']) == 'action'\n"
        "assert _compat.normalize_hydra_key('action') == 'action'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_load_extension():
    if not _extension.sum_trees_available():
        with pytest.raises(ImportError):
            _compat.load_extension()
    else:
        assert _compat.load_extension() is None


def test_scheduler_and_state_dict_entries():
    rb = ReplayBuffer(sampler=PrioritizedSampler(4, 1.0, 1.0))
    scheduler = LambdaScheduler(rb, "beta", lambda n: 0.1 * n)
    for _ in range(3):
        scheduler.step()
    assert _compat.scheduler_steps(scheduler) == 3
    _compat.set_scheduler_steps(scheduler, 7)
    assert _compat.scheduler_steps(scheduler) == 7
    scheduler.step()
    assert rb.sampler.beta == pytest.approx(0.8)  # the lambda of the loaded count, stepped
    module_state = nn.Linear(2, 2).state_dict()
    copy = type(module_state)(module_state.items())
    _compat.copy_state_dict_metadata(module_state, copy)
    assert copy._metadata == module_state._metadata
    nn.Linear(2, 2).load_state_dict(copy)


def test_multistep_window_entries():
    transform = MultiStepTransform(2, 0.5)
    assert _compat.multistep_window(transform) is None  # nothing written yet
    rb = ReplayBuffer(storage=LazyTensorStorage(10), transform=transform)
    data = TensorDict(
        {
            "obs": torch.arange(4.0),
            "next": {"obs": torch.arange(1.0, 5.0), "reward": torch.ones(4, 1)},
            ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        },
        [4],
    )
    rb.extend(data)
    assert _compat.multistep_window(transform)["obs"].tolist() == [2.0, 3.0]  # its last 2
    _compat.set_multistep_window(transform, data[:2])
    rb.extend(data[2:3])  # continues from the set steps: obs 0 gets its 2-step row
    assert rb[:]["obs"].tolist() == [0.0, 1.0, 0.0]
    assert rb[:]["next", "obs"].tolist() == [2.0, 3.0, 2.0]
