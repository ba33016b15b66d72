"""The sampler configs of torchrl_dqbs.configs build the samplers their fields describe."""

from __future__ import annotations

import pytest

hydra = pytest.importorskip("hydra")

from hydra.errors import InstantiationException  # noqa: E402

# Registers TorchRL's configs and ours for this module only (test_configs says why).
from tests.test_configs import configs  # noqa: E402, F401
from torchrl_dqbs import BackwardSampler, PrioritizedBackwardSampler  # noqa: E402

PRIORITIZED = {"max_capacity": 20, "alpha": 0.6, "beta": 0.4}


@pytest.mark.parametrize(
    "name, kwargs, sampler_class",
    [
        ("BackwardSamplerConfig", {}, BackwardSampler),
        ("PrioritizedBackwardSamplerConfig", PRIORITIZED, PrioritizedBackwardSampler),
    ],
)
def test_end_keys_in_a_config_build_a_sampler_of_end_keys(configs, name, kwargs, sampler_class):  # noqa: F811
    # A config passes end_key at its default beside end_keys, which the samplers refuse
    config = getattr(configs, name)
    ends = [["next", "crashed"], ["next", "gone"]]
    sampler = hydra.utils.instantiate(config(**kwargs, end_keys=ends))
    assert type(sampler) is sampler_class
    assert sampler.end_keys == (("next", "crashed"), ("next", "gone"))
    assert hydra.utils.instantiate(config(**kwargs, end_key=["next", "stop"])).end_key == (
        "next",
        "stop",
    )
    with pytest.raises(InstantiationException, match="end_key and end_keys are exclusive"):
        hydra.utils.instantiate(config(**kwargs, end_key="stop", end_keys=ends))
