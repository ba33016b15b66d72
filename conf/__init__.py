"""The trainer's Hydra config directory, shipped as ``torchrl_dqbs.conf`` (package data).

``torchrl_dqbs/conf`` links here: ``@hydra.main(config_path="pkg://torchrl_dqbs.conf")`` and
the report's catalog read these files from a checkout and from an installed wheel alike.
"""
