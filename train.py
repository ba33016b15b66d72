"""Train one configuration: python train.py env=acrobot algo=dqbs backward_steps=5

Sweeps: python train.py -m +experiment=comparison env=cartpole
See README.md for the config groups and keys, and conf/ for the defaults.
"""
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_dqbs.trainer import ConfigError, train


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    try:
        progress = train(cfg, HydraConfig.get().runtime.output_dir)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    return progress.return_smoothed


if __name__ == "__main__":
    main()
