"""Whether torchrl's compiled extension, with the sum/min trees behind
:class:`~torchrl.data.PrioritizedSampler`, loaded with the installed torch.

torchrl ships ``torchrl._torchrl`` built against one torch release (torch 2.14.1 for
torchrl 0.14.1). With any other torch the library fails to load (an undefined C++
symbol), and torchrl says nothing at import: ``import torchrl`` only checks that the
file exists, ``torchrl.data.replay_buffers.samplers.prioritized`` swallows the
``ImportError`` and sets the tree classes to ``None``, and ``PrioritizedSampler(...)``
then raises ``RuntimeError: SumSegmentTreeFp32 is not available. See warning above.``
with no warning above it. :func:`require_sum_trees` turns that into one error that
names the fix. Everything else in this package (``BackwardSampler``, ``SARSALoss``)
uses no compiled code and works without the extension.

Library module: imports torch, tensordict, torchrl and numpy only.
"""

from __future__ import annotations

import torch
import torchrl
from torchrl.data.replay_buffers.samplers import prioritized as _torchrl_prioritized

from torchrl_dqbs import _compat

__all__ = ["require_sum_trees", "sum_trees_available"]

# The CPU trees that PrioritizedSampler._init builds: one ``from torchrl._torchrl import``
# brings all four, so they load together or not at all. (CUDA trees are optional and
# torchrl raises its own clear error when a CUDA device asks for them.)
_TREES = ("SumSegmentTreeFp32", "SumSegmentTreeFp64", "MinSegmentTreeFp32", "MinSegmentTreeFp64")

# torchrl release -> the torch release its wheels were built against. torchrl's wheel
# does not record it (``torchrl._extension.pytorch_version`` is "unknown" in 0.14.1).
_BUILT_AGAINST = {"0.14.1": "2.14.1"}


def sum_trees_available() -> bool:
    """Whether torchrl's compiled sum/min trees loaded.

    Reads the public names ``SumSegmentTreeFp32`` ... that
    ``torchrl.data.replay_buffers.samplers`` exports: ``None`` when the extension
    did not load. They are read at call time from the module whose globals
    :class:`~torchrl.data.PrioritizedSampler` itself uses, so the answer is the
    one the sampler will act on.
    """
    return all(getattr(_torchrl_prioritized, name, None) is not None for name in _TREES)


def _load_error() -> ImportError | None:
    """The loader's own error, for the traceback (torchrl discards it)."""
    # Only to recover why the load failed (e.g. an undefined symbol): detection does not rely
    # on the private module.
    try:
        _compat.load_extension()
    except ImportError as err:
        return err
    return None


def require_sum_trees(owner: str) -> None:
    """Raises one :class:`ImportError` naming the fix when the trees did not load.

    Does nothing when they loaded. ``owner`` names what needs them (e.g.
    ``"PrioritizedBackwardSampler"``).

    An :class:`ImportError`, not a :class:`RuntimeError`: the cause is a compiled
    module that failed to load (its own ``ImportError`` is chained as the cause)
    and the fix is an install, like any missing dependency.
    """
    if sum_trees_available():
        return
    version = torchrl.__version__ or "unknown"
    built = _BUILT_AGAINST.get(version)
    if built is not None:
        target = f"({built} for torchrl {version}), e.g. pip install torch=={built}"
    else:
        target = (
            "(2.14.1 for torchrl 0.14.1; see torchrl's release notes for yours), "
            "e.g. pip install torch==<that version>"
        )
    raise ImportError(
        f"{owner} needs the sum trees of torchrl's PrioritizedSampler, but torchrl's "
        f"compiled extension did not load with torch {torch.__version__}; install the "
        f"torch version torchrl {version} was built against {target}; "
        "BackwardSampler and SARSALoss work without it."
    ) from _load_error()
