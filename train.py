"""Train one configuration: python train.py env=acrobot algo=dqbs backward_steps=5

Sweeps: python train.py -m +experiment=comparison env=cartpole
See README.md for the config groups and keys, and conf/ for the defaults.
"""
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from torchrl_dqbs.trainer import ConfigError, train


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    failed = run_dir / "FAILED"  # read by the report: this run crashed, and why
    failed.unlink(missing_ok=True)
    try:
        progress = train(cfg, run_dir)
    except ConfigError as err:
        if HydraConfig.get().mode != RunMode.MULTIRUN:
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        # in a sweep, fail this job only: the launcher goes on with the others
        failed.write_text(f"{err}\n")
        raise
    except BaseException as err:
        failed.write_text(f"{type(err).__name__}: {err}\n")
        raise
    return progress.return_smoothed


if __name__ == "__main__":
    main()
