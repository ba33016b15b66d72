"""The application: the Hydra trainer in four parts, the config schema (``schema``), the build
from a config to env, collector, buffer and losses for one seed or lanes (``build``), the
training loop (``loop``) and the run directory (``rundir``); the default gradient steps
(``steps``) and the opt-in fast ones (``fused``); and the sweep report (``report``, with the field's statistics in ``stats``).

It imports the library (``torchrl_dqbs.samplers``, ``torchrl_dqbs.objectives``,
``torchrl_dqbs.schedule``) and the ``[train]`` / ``[report]`` extras; the library never
imports it, so ``import torchrl_dqbs`` loads none of this.
"""
