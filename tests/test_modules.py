"""torchrl_dqbs.modules: the first greedy action of tied Q-values, and the docstring examples."""

from __future__ import annotations

import doctest

import torch

from torchrl_dqbs import modules


def test_first_greedy_action_keeps_the_first_of_tied_maxima():
    marked = torch.tensor([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])  # QValueModule's
    expected = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert torch.equal(modules.FirstGreedyAction()(marked), expected)


def test_docstring_examples_run():
    result = doctest.testmod(modules, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
