"""The sampler configs of torchrl_dqbs.configs build the samplers their fields describe.

In a process of their own: importing the configs registers TorchRL's in Hydra's ConfigStore,
which clash with the trainer's conf/ in other tests' compositions, and test_configs registers
them (and removes them again) for its own module only.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("hydra")

CHECK = textwrap.dedent(
    """
    import hydra
    import pytest
    from hydra.errors import InstantiationException

    from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler
    from torchrl_dqbs.configs import BackwardSamplerConfig, PrioritizedBackwardSamplerConfig

    PRIORITIZED = {"max_capacity": 20, "alpha": 0.6, "beta": 0.4}
    ENDS = [["next", "crashed"], ["next", "gone"]]
    for config, kwargs, sampler_class in [
        (BackwardSamplerConfig, {}, BackwardSampler),
        (PrioritizedBackwardSamplerConfig, PRIORITIZED, PrioritizedBackwardSampler),
    ]:
        # a config passes end_key at its default beside end_keys, which the samplers refuse
        sampler = hydra.utils.instantiate(config(**kwargs, end_keys=ENDS))
        assert type(sampler) is sampler_class
        assert sampler.end_keys == (("next", "crashed"), ("next", "gone"))
        sampler = hydra.utils.instantiate(config(**kwargs, end_key=["next", "stop"]))
        assert sampler.end_key == ("next", "stop") and sampler.end_keys is None
        with pytest.raises(InstantiationException, match="end_key and end_keys are exclusive"):
            hydra.utils.instantiate(config(**kwargs, end_key="stop", end_keys=ENDS))
    """
)


@pytest.mark.slow
def test_end_keys_in_a_config_build_a_sampler_of_end_keys():
    subprocess.run([sys.executable, "-c", CHECK], check=True)
