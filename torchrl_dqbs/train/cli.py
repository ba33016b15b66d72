"""The trainer's command line: ``dqbs-train`` and ``python train.py`` (the same Hydra app).

``dqbs-train env=acrobot algo=dqbs backward_steps=5``; several seeds as lanes of one process:
``dqbs-train 'seed=[227,222,1003,1123]'``; sweeps: ``dqbs-train -m +experiment=comparison``.
The config is ``torchrl_dqbs.conf``, the checkout's ``conf/`` shipped as package data.
"""

import contextlib
import os
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from torchrl_dqbs.train.loop import Diverged, Stopped, train, train_lanes
from torchrl_dqbs.train.rundir import CheckpointWriteError, refuse_links, replace_file
from torchrl_dqbs.train.schema import ConfigError, check, config_error, lane_seeds

EXIT_CODES = {Diverged: 3, OSError: 4}  # and 2 for a ConfigError, 128 + signal for Stopped


class RefuseLinks(Callback):
    """Refuses a run directory (or a sweep's) holding a link before Hydra writes ``.hydra/``
    and ``train.log`` into it, which it would write through (conf/config.yaml's
    ``hydra.callbacks``); the trainer checks the run directory again when it starts."""

    def on_run_start(self, config: DictConfig, **kwargs) -> None:
        self._refuse_links(config, "hydra.run.dir")

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        self._refuse_links(config, "hydra.sweep.dir")

    @staticmethod
    def _refuse_links(config: DictConfig, key: str) -> None:
        HydraConfig.instance().set_config(config)  # as run_job does first: the dir's ${hydra:}
        try:
            refuse_links(Path(OmegaConf.select(config, key)))
        except ConfigError as err:  # Hydra turns a callback's Exception into a warning
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)


# The config ships in the package (torchrl_dqbs/conf links to the checkout's conf/).
@hydra.main(version_base="1.3", config_path="pkg://torchrl_dqbs.conf", config_name="config")
def main(cfg: DictConfig) -> float:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    failed = run_dir / "FAILED"  # read by the report: this run crashed, and why
    multirun = HydraConfig.get().mode == RunMode.MULTIRUN
    try:
        cfg = check(cfg)
        if lane_seeds(cfg) is not None:  # seed=[...]: the seeds as lanes of this process
            train_lanes(cfg, run_dir)
            result = None
        else:
            result = train(cfg, run_dir).return_smoothed
        failed.unlink(missing_ok=True)
        return result
    except Stopped as err:  # SIGTERM: 143, SIGINT: 130, as a shell reports the signal
        print(f"stopped: {err}", file=sys.stderr)
        sys.exit(128 + err.signum)
    except ConfigError as err:
        if multirun:  # a sweep fails this job only; the launcher goes on with the others
            write_failed(failed, f"ConfigError: {err}\n")
            raise
        print(f"error: {err}", file=sys.stderr)  # nothing was started: the directory is untouched
        sys.exit(2)
    except BaseException as err:
        message = str(err)
        if isinstance(err, CheckpointWriteError):  # e.g. a full disk
            message = (
                f"could not write {err.filename or run_dir}: {err.strerror or err}; the "
                "last complete checkpoint is kept, resume=true continues from it"
            )
        elif isinstance(err, OSError):
            message = f"{err.strerror or err}: {err.filename or run_dir}"
        write_failed(failed, f"{type(err).__name__}: {message}\n")
        code = next((c for kind, c in EXIT_CODES.items() if isinstance(err, kind)), None)
        if code is None or multirun:
            raise
        print(f"error: {message}", file=sys.stderr)
        sys.exit(code)


def write_failed(failed: Path, text: str) -> None:
    """``FAILED`` written whole or not at all (a full disk leaves none, never an empty one),
    and never in place of a link planted there."""
    if not os.path.islink(failed):
        with contextlib.suppress(OSError):
            replace_file(failed, text)


def cli() -> None:
    """:func:`main`, with what Hydra refuses while it composes (a value of the wrong type, an
    unknown option or override) as one line and exit code 2, as a :class:`ConfigError`."""
    traces = os.environ.get("HYDRA_FULL_ERROR") == "1"  # the user asked for Hydra's traceback
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra raises instead of printing several lines
    try:
        main()
    except (HydraException, ConfigError) as err:  # ConfigError: a sweep's failed job, re-raised
        if traces:
            raise
        if isinstance(err, HydraException):
            err = config_error(err)
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except (OSError, ValueError) as err:  # e.g. Hydra creating an unwritable run directory or
        # its log file (logging's ValueError, caused by the OSError), before main
        cause = err if isinstance(err, OSError) else err.__cause__
        if traces or not isinstance(cause, OSError) or cause.filename is None:
            raise
        print(f"error: could not write {cause.filename}: {cause.strerror}.", file=sys.stderr)
        sys.exit(4)
