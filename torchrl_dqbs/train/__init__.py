"""The application: the Hydra trainer, one engine for every algorithm, network and number of
seeds, and the sweep report.

The trainer: the config schema (``schema``); the build from a config to env, network,
collector, buffer, loss modules and optimizer, for one seed or for several as lanes of one
process (``build``, with the lanes' stacked network and target copy in ``lanes``); the gradient
step through the loss modules, autograd and ``torch.optim`` (``steps``); the training loop and
the evaluation (``loop``); and the run directory (``rundir``). The report: ``report``, with the
field's statistics in ``report.stats`` and the envs' and algorithms' facts in ``report.catalog``.

It imports the library (``torchrl_dqbs.samplers``, ``torchrl_dqbs.objectives``,
``torchrl_dqbs.schedule``) and the ``[train]`` / ``[report]`` extras; the library never
imports it, so ``import torchrl_dqbs`` loads none of this.
"""
