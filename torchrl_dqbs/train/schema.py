"""The config schema: every key's type and range, checked before any work starts.

:func:`validate` checks one seed's config, :func:`validate_lanes` a config whose ``seed`` is a
list (the seeds as lanes of one process). Each raises :class:`ConfigError` naming the first
invalid key and what is allowed, which ``train.py`` prints as one line.

Application module: imports the library, torch, gymnasium and omegaconf.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from torchrl_dqbs.schedule import ALGOS

# Buffers with priorities (alpha, beta, eps; an annealed beta). paper_prioritized reproduces
# the paper code's buffer rule (lowest-priority eviction), not a recommendation.
PRIORITIZED_BUFFERS = ("prioritized", "paper_prioritized")


class ConfigError(ValueError):
    """A user's configuration mistake: reported as one line, before any work."""


def validate(cfg: DictConfig) -> None:
    """Raises :class:`ConfigError` naming the first invalid key and what is allowed."""

    def need(ok: bool, key: str, allowed: str) -> None:
        if not ok:
            value = OmegaConf.select(cfg, key, default=None)
            raise ConfigError(f"{key}={value!r} is invalid: {allowed}.")

    def number(key: str):
        value = OmegaConf.select(cfg, key, default=None)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}={value!r} is invalid: it must be a number.")
        return value

    def integer(key: str) -> int:
        value = number(key)
        need(float(value).is_integer(), key, "it must be an integer")
        return int(value)

    def optional_count(key: str, null_means: str, n_means: str) -> None:
        if OmegaConf.select(cfg, key) is not None:
            need(integer(key) >= 1, key, f"null ({null_means}) or an int >= 1 ({n_means})")

    if isinstance(cfg.seed, ListConfig):
        raise ConfigError(
            f"seed={list(cfg.seed)} is a list, which trains lanes: call "
            "torchrl_dqbs.train.loop.train_lanes (python train.py does)."
        )
    need(
        isinstance(cfg.seed, int) and not isinstance(cfg.seed, bool),
        "seed",
        "an int, or a list of ints to train as lanes of one process",
    )
    need(cfg.lanes in ("batched", "exact"), "lanes", "batched or exact (how seed=[...] runs)")
    need(isinstance(cfg.fused, bool), "fused", "true or false")
    need(isinstance(cfg.compile, bool), "compile", "true or false")
    if cfg.compile and cfg.device != "cpu":
        raise ConfigError(
            f"compile=true is invalid with device={cfg.device!r}: the compiled "
            "step is built and tested for CPU only; use device=cpu or compile=false."
        )
    need(cfg.algo.name in ALGOS, "algo.name", f"one of {', '.join(ALGOS)}")
    need(
        cfg.buffer.name in ("random", *PRIORITIZED_BUFFERS),
        "buffer.name",
        "random, prioritized or paper_prioritized",
    )
    k = integer("backward_steps")
    need(k >= 1, "backward_steps", "it must be >= 1 (1 is DQN)")
    need(integer("batch_size") >= k, "batch_size", f"it must be >= backward_steps ({k})")
    need(integer("episodes") >= 1, "episodes", "it must be >= 1")
    optional_count("frames", "a run is `episodes` long", "a run ends once it has that many")
    need(integer("frames_per_batch") >= 1, "frames_per_batch", "it must be >= 1 (1: the paper's)")
    need(integer("updates_per_batch") >= 1, "updates_per_batch", "it must be >= 1")
    optional_count(
        "target_update_interval", "a copy at every episode end", "a copy every N iterations"
    )
    need(integer("buffer.size") >= 1, "buffer.size", "it must be >= 1")
    need(number("lr") > 0, "lr", "it must be > 0")
    need(0 < number("gamma") <= 1, "gamma", "it must be in (0, 1]")
    need(integer("eval.interval") >= 1, "eval.interval", "it must be >= 1")
    need(integer("eval.episodes") >= 1, "eval.episodes", "it must be >= 1")
    need(0 < number("eval.gamma") <= 1, "eval.gamma", "it must be in (0, 1]")
    need(
        0 <= number("exploration.eps_end") <= number("exploration.eps_init") <= 1,
        "exploration.eps_init",
        "need 0 <= exploration.eps_end <= exploration.eps_init <= 1",
    )
    need(0 < number("exploration.eps_decay") <= 1, "exploration.eps_decay", "it must be in (0, 1]")
    optional_count(
        "exploration.annealing_frames", "epsilon decays per episode", "linear over that many frames"
    )
    if cfg.buffer.name in PRIORITIZED_BUFFERS:
        need(number("buffer.alpha") >= 0, "buffer.alpha", "it must be >= 0")
        need(
            cfg.buffer.name != "paper_prioritized" or number("buffer.alpha") > 0,
            "buffer.alpha",
            "it must be > 0 with buffer=paper_prioritized (its eviction reads p ** alpha)",
        )
        need(number("buffer.beta") >= 0, "buffer.beta", "it must be >= 0")
        need(number("buffer.eps") > 0, "buffer.eps", "it must be > 0")
    if cfg.compile and cfg.buffer.name == "paper_prioritized":
        raise ConfigError(
            "compile=true is invalid with buffer=paper_prioritized: the compiled step covers "
            "mean-reduced losses, and that buffer's loss is a weighted sum; use compile=false."
        )
    need(cfg.device == "cpu" or str(cfg.device).startswith("cuda"), "device", "cpu or cuda[:N]")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={cfg.device!r} is invalid: no CUDA device is available here.")
    if cfg.env.id not in gym.registry:
        raise ConfigError(f"env.id={cfg.env.id!r} is invalid: not a registered gymnasium env.")
    need(
        cfg.logger.backend in ("csv", "tensorboard", "wandb"),
        "logger.backend",
        "csv, tensorboard or wandb",
    )
    need(
        cfg.resume in (True, False, "auto"),
        "resume",
        "true (continue this run), false (start one) or auto (continue if there is a checkpoint)",
    )


def lane_seeds(cfg: DictConfig) -> list | None:
    """The lanes' seeds when ``seed`` is a list, else None (a single run)."""
    return list(cfg.seed) if isinstance(cfg.seed, (ListConfig, list, tuple)) else None


def lane_config(cfg: DictConfig, seed: int) -> DictConfig:
    """The config of the single run a lane is."""
    lane = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    lane.seed = seed
    return lane


def validate_lanes(cfg: DictConfig) -> None:
    """Raises :class:`ConfigError` for what lanes cannot do, and for each lane's own config."""
    seeds = lane_seeds(cfg)
    if (
        not seeds
        or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds)
        or len(set(seeds)) != len(seeds)
    ):
        raise ConfigError(
            f"seed={seeds!r} is invalid: an int, or a list of distinct ints (one lane each)."
        )
    if cfg.compile is True:
        raise ConfigError(
            "compile=true is invalid with lanes (seed=[...]): a lane must be bit for "
            "bit its single run, and a compiled step rounds differently; use compile=false."
        )
    if cfg.device != "cpu":
        raise ConfigError(
            f"device={cfg.device!r} is invalid with lanes (seed=[...]): lanes run on cpu."
        )
    if cfg.logger.backend == "wandb":
        raise ConfigError(
            "logger=wandb is invalid with lanes (seed=[...]): one process would hold "
            "a wandb run per lane; use logger=csv or logger=tensorboard."
        )
    for seed in seeds:
        validate(lane_config(cfg, seed))
    if cfg.buffer.name == "paper_prioritized":  # after validate: env.id and frames are valid
        _check_paper_buffer_never_fills(cfg)


def _check_paper_buffer_never_fills(cfg: DictConfig) -> None:
    """Lanes run buffer=paper_prioritized without its writer (whose eviction and pointers act
    within one run's 1-D storage): exact only where a run cannot fill the buffer, so that the
    eviction never acts and the pointers are the ring's order."""
    if cfg.fused:
        raise ConfigError(
            "fused=true is invalid with buffer=paper_prioritized and lanes (seed=[...]): the "
            "paper code's loss is a sum, which the written-out lane steps do not cover; use "
            "fused=false."
        )
    max_steps = gym.spec(cfg.env.id).max_episode_steps
    if cfg.frames is not None:
        longest = cfg.frames
    elif max_steps is not None:
        longest = cfg.episodes * max_steps
    else:
        longest = None
    if longest is None or longest + cfg.frames_per_batch - 1 > cfg.buffer.size:
        reach = (
            f"{cfg.env.id} has no episode step limit"
            if longest is None
            else f"a run may store {longest + cfg.frames_per_batch - 1} transitions"
        )
        raise ConfigError(
            f"buffer.size={cfg.buffer.size} is invalid with buffer=paper_prioritized and lanes "
            f"(seed=[...]): lanes do not reproduce the paper code's eviction, so a run must "
            f"not fill the buffer, and {reach}; raise buffer.size or run the seeds one by one."
        )
