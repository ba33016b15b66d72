"""The library works in a lean install: torch, tensordict, torchrl and numpy only.

``pip install torchrl-dqbs`` (no extras) installs none of the application's packages
(hydra, omegaconf, gymnasium, pandas, scipy, matplotlib, tqdm, pyyaml); the samplers,
the loss and the schedule must neither need nor import them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch
import torchrl
from torchrl.data.replay_buffers.samplers import prioritized as torchrl_prioritized

from torchrl_dqbs.samplers import _extension
from torchrl_dqbs.samplers._extension import require_sum_trees, sum_trees_available

# Top-level modules of the ``train`` and ``report`` extras (``gym``: the legacy name,
# which torchrl probes for).
BLOCKED = (
    "hydra",
    "omegaconf",
    "gymnasium",
    "gym",
    "pandas",
    "scipy",
    "matplotlib",
    "tqdm",
    "yaml",
)
# Their distributions, for importlib.metadata.
BLOCKED_DISTS = (
    "hydra-core",
    "omegaconf",
    "gymnasium",
    "gym",
    "pandas",
    "scipy",
    "matplotlib",
    "tqdm",
    "pyyaml",
)

LEAN_SCRIPT = textwrap.dedent(
    """
    import re
    import sys

    BLOCKED = set({blocked!r})
    BLOCKED_DISTS = set({blocked_dists!r})


    class _Blocking:
        # A meta path finder in front of each of the interpreter's own, that finds
        # nothing for a blocked module (nor its distribution) and passes everything
        # else on. Wrapping the finders, rather than putting one in front that
        # raises ImportError, makes a blocked module absent the way an uninstalled
        # one is: ``import tqdm`` raises ModuleNotFoundError and
        # ``importlib.util.find_spec("tqdm")`` returns None. torch and torchrl probe
        # with find_spec at import (torch._dynamo's skip list, torchrl's
        # ``_has_gym``-style flags), and a raising finder would break those probes
        # where a lean install does not.
        def __init__(self, finder):
            self._finder = finder

        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in BLOCKED:
                return None
            find_spec = getattr(self._finder, "find_spec", None)
            return None if find_spec is None else find_spec(name, path, target)

        def find_distributions(self, *args, **kwargs):
            find = getattr(self._finder, "find_distributions", None)
            for dist in () if find is None else find(*args, **kwargs):
                name = re.sub(r"[-_.]+", "-", dist.metadata["Name"] or "").lower()
                if name not in BLOCKED_DISTS:
                    yield dist

        def __getattr__(self, attr):
            return getattr(self._finder, attr)


    already = sorted(m for m in BLOCKED if m in sys.modules)
    assert not already, f"imported before the test started: {{already}}"
    sys.meta_path[:] = [_Blocking(finder) for finder in sys.meta_path]
    import importlib.util
    assert importlib.util.find_spec("tqdm") is None
    try:
        import tqdm  # noqa: F401
    except ImportError:
        pass
    else:
        raise AssertionError("the blocker let tqdm through")

    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer
    from torchrl.modules import MLP, QValueActor

    import torchrl_dqbs
    import torchrl_dqbs.objectives
    import torchrl_dqbs.samplers
    import torchrl_dqbs.schedule
    from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler, SARSALoss
    from torchrl_dqbs.samplers._extension import require_sum_trees, sum_trees_available

    torch.manual_seed(0)
    n, n_obs, n_act, steps, rows = 20, 4, 3, 3, 4
    spec = OneHot(n_act)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[9] = done[19] = True  # two episodes of 10 steps
    data = TensorDict(
        {{
            "observation": torch.randn(n, n_obs),
            "action": spec.rand((n,)),
            ("next", "done"): done,
            ("next", "terminated"): done.clone(),
            ("next", "reward"): torch.randn(n, 1),
            ("next", "observation"): torch.randn(n, n_obs),
        }},
        batch_size=[n],
    )
    actor = QValueActor(MLP(in_features=n_obs, out_features=n_act, num_cells=[8]),
                        in_keys=["observation"], spec=spec)
    loss = SARSALoss(actor, action_space=spec)
    loss.make_value_estimator(gamma=0.9)


    def backward_step(sampler):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), sampler=sampler)
        rb.extend(data)
        chain = rb.sample(steps * rows)
        assert chain.batch_size == torch.Size([steps * rows])
        step = chain.split(rows)[1]  # a backward step: SARSA on ("next", "action")
        value = loss(step)["loss"]
        assert value.shape == () and torch.isfinite(value), value
        value.backward()
        assert step["td_error"].shape == (rows, 1)
        return rb, step


    backward_step(BackwardSampler(backward_steps=steps))
    if sum_trees_available():
        rb, step = backward_step(PrioritizedBackwardSampler(n, 0.6, 0.4, backward_steps=steps))
        rb.update_tensordict_priority(step)
        prioritized = "ok"
    else:  # torchrl's compiled extension did not load: the one clear error
        try:
            require_sum_trees("PrioritizedBackwardSampler")
        except ImportError as err:
            assert "pip install torch==" in str(err), err
        else:
            raise AssertionError("require_sum_trees did not raise")
        prioritized = "skipped (extension not loaded)"

    imported = sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED)
    assert not imported, f"the library imported {{imported}}"
    print("lean ok; prioritized:", prioritized)
    """
).format(blocked=BLOCKED, blocked_dists=BLOCKED_DISTS)


@pytest.mark.slow
def test_library_needs_no_application_packages():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-c", LEAN_SCRIPT],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "lean ok" in result.stdout


# -- torchrl's compiled extension -------------------------------------------------

_TREES = ("SumSegmentTreeFp32", "SumSegmentTreeFp64", "MinSegmentTreeFp32", "MinSegmentTreeFp64")


def test_require_sum_trees_names_the_fix(monkeypatch):
    # What torchrl leaves when ``from torchrl._torchrl import ...`` fails.
    for name in _TREES:
        monkeypatch.setattr(torchrl_prioritized, name, None)
    monkeypatch.setattr(torchrl, "__version__", "0.14.1")
    assert not sum_trees_available()
    with pytest.raises(ImportError) as info:
        require_sum_trees("PrioritizedBackwardSampler")
    message = str(info.value)
    assert message.startswith("PrioritizedBackwardSampler needs")
    assert f"did not load with torch {torch.__version__};" in message
    assert "torchrl 0.14.1 was built against (2.14.1 for torchrl 0.14.1)" in message
    assert "pip install torch==2.14.1" in message
    assert "BackwardSampler and SARSALoss work without it" in message


def test_require_sum_trees_unknown_torchrl_version(monkeypatch):
    monkeypatch.setattr(torchrl_prioritized, "SumSegmentTreeFp32", None)
    monkeypatch.setattr(torchrl, "__version__", "0.15.0")
    with pytest.raises(
        ImportError, match=r"torchrl 0\.15\.0 was built against .*2\.14\.1 for torchrl 0\.14\.1"
    ):
        require_sum_trees("PrioritizedBackwardSampler")


def test_require_sum_trees_passes_when_loaded(monkeypatch):
    for name in _TREES:
        monkeypatch.setattr(torchrl_prioritized, name, object())
    assert sum_trees_available()
    require_sum_trees("PrioritizedBackwardSampler")  # no error


def test_sum_trees_read_where_torchrl_reads_them():
    # The module require_sum_trees reads holds the globals PrioritizedSampler._init uses
    # (torchrl rewrites the class's __module__ to the package, so compare the globals).
    init_globals = torchrl_prioritized.PrioritizedSampler._init.__globals__
    assert vars(_extension._torchrl_prioritized) is init_globals
