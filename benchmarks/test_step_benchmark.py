"""One DQBS iteration in the trainer's own parts, eager against ``compile=true``.

The default run's parts (CartPole-v0, DQBS, 3 gradient steps of 21 rows, uniform replay),
built by ``torchrl_dqbs.train.build`` from the shipped config with the same seed, their
buffer filled by the same 300 collected steps. Timed: one iteration, a chain draw and its
three gradient steps (the loss module, autograd, Adam); the compiled parts' first three
iterations, which compile, run before the clock starts.

    OMP_NUM_THREADS=1 python -m pytest benchmarks/test_step_benchmark.py
"""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_module

from torchrl_dqbs.schedule import dqbs_iteration
from torchrl_dqbs.train.build import build
from torchrl_dqbs.train.schema import check


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compiled"])
def test_dqbs_iteration(benchmark, compiled):
    with initialize_config_module("torchrl_dqbs.conf", version_base="1.3"):
        cfg = check(compose("config", overrides=[f"compile={str(compiled).lower()}"]))
    parts = build(cfg, [cfg.seed])
    for i, data in enumerate(parts.collector):
        parts.store(data)
        if i >= 300:
            break
    rows = cfg.batch_size // cfg.algo.steps

    def iterate():
        return dqbs_iteration(
            parts.rb, parts.losses, rows, parts.gradient_step, chain=cfg.algo.chain
        )

    for _ in range(3):
        losses = iterate()
    assert losses.shape[0] == cfg.algo.steps == 3 and losses.isfinite().all()
    benchmark.group = f"a DQBS iteration: a chain draw and 3 gradient steps of {rows} rows"
    benchmark(iterate)
