"""Train one configuration: python train.py env=acrobot algo=dqbs backward_steps=5

Several seeds as lanes of one process: python train.py 'seed=[227,222,1003,1123]'

Sweeps: python train.py -m +experiment=comparison env=cartpole
See README.md for the config groups and keys, and conf/ for the defaults.

The entry point of the application, the same as the installed ``dqbs-train``
(:func:`torchrl_dqbs.train.cli.cli`).
"""

from torchrl_dqbs.train.cli import cli

if __name__ == "__main__":
    cli()
