"""The application: the Hydra trainer (``trainer``), seeds as lanes of one process (``lanes``),
the fast gradient steps (``fused``) and the sweep report (``report``).

It imports the library (``torchrl_dqbs.samplers``, ``torchrl_dqbs.objectives``,
``torchrl_dqbs.schedule``) and the ``[train]`` / ``[report]`` extras; the library never
imports it, so ``import torchrl_dqbs`` loads none of this.
"""
