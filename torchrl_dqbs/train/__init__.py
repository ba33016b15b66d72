"""The application: the Hydra trainer (``trainer``, with the default gradient steps in
``steps`` and the opt-in fast ones in ``fused``), seeds as lanes of one process (``lanes``), the
paper code's buffer rule as a reproduction (``paper_buffer``), and the sweep report (``report``,
with the field's statistics in ``stats``).

It imports the library (``torchrl_dqbs.samplers``, ``torchrl_dqbs.objectives``,
``torchrl_dqbs.schedule``) and the ``[train]`` / ``[report]`` extras; the library never
imports it, so ``import torchrl_dqbs`` loads none of this.
"""
