"""Several seeds of one configuration trained as lanes of one process: ``seed=[227,222,1003,1123]``.

A lane is the run ``seed=<s>`` would be, bit for bit on CPU (``tests/test_lanes.py``
compares their ``eval.csv``), but TorchRL's per-step costs are paid once for all lanes:

- one collector steps a gymnasium ``SyncVectorEnv`` of the lanes' envs (each seeding its
  episodes as a single run's does) with :class:`LaneEGreedyPolicy`;
- one ``ndim=2`` replay storage, ``[time, lanes]``, takes a step of every lane per ``extend``;
  a :class:`~torchrl_dqbs.samplers.LaneSampler` draws each lane's rows with that lane's own
  sampler and generator, so a lane reads the rows its single run would;
- one batched gradient step over a network of :class:`~torchrl_dqbs.train.steps.LaneLinear`
  layers, which holds the lanes' own parameters: by default (``fused=auto``, as a single run)
  :class:`~torchrl_dqbs.train.fused.FusedSteps` where it covers the run, else (and with
  ``fused=false``) the loss modules on ``[lanes, rows]`` batches, each lane's mean,
  ``loss.backward()`` and ``optimizer.step()`` (:func:`~torchrl_dqbs.train.steps.lane_loss_steps`).
  Both give each lane its single run's bits.

Per lane, as in its single run: the network's initialisation (``torch.manual_seed(seed)``),
a generator for its exploration draws (the global RNG's state after that initialisation, so
it replays the single run's draws), epsilon, episodes, the target copy at its episode ends,
evaluations, and its run directory ``<run_dir>/seed=<s>/`` with ``.hydra/config.yaml`` and
``eval.csv``, which the report reads like any run. A lane that has finished its episodes
keeps being stepped (its results are final) until the last lane finishes.

A lanes job checkpoints in its own directory after a lane's evaluation, at most once every
``CHECKPOINT_INTERVAL_S`` seconds (a checkpoint dumps the whole ``[time, lanes]`` storage,
tens of milliseconds). Lanes end their episodes at different steps, so the checkpoint is taken
mid-episode for most of them: it carries each lane's env whole (pickled, with the observation
it is at), and the collector built on resume starts from those observations instead of
resetting. ``resume=auto`` (or ``true``) continues from it, each lane bit for bit its
uninterrupted run; without a checkpoint, ``resume=auto`` trains the incomplete lanes from their
start and skips the complete ones.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the library never imports it.
"""

from __future__ import annotations

import csv
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import torch
import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.scheduler import LambdaScheduler
from torchrl.envs import GymWrapper
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate

from torchrl_dqbs.objectives import SARSALoss
from torchrl_dqbs.samplers import LaneSampler
from torchrl_dqbs.train.steps import greedy_one_hot, lane_network, module_free_forward
from torchrl_dqbs.train.trainer import (
    PRIORITIZED_BUFFERS,
    ConfigError,
    Job,
    Progress,
    ResumableEnv,
    Run,
    checkpoint_dir,
    checkpointable,
    epsilon,
    finished,
    learner_state,
    load_checkpoint,
    load_learner_state,
    make_actor,
    make_beta_scheduler,
    make_collector,
    make_env,
    make_learner,
    make_logger,
    make_sampler,
    remove_checkpoint,
    save_checkpoint,
    seeded_env,
    stored_keys,
    train_loop,
    truncate_eval_csv,
    validate,
)

CHECKPOINT_INTERVAL_S = 30.0  # an interrupted job loses at most this much training, and a bit


def lane_seeds(cfg: DictConfig) -> list | None:
    """The lanes' seeds when ``seed`` is a list, else None (a single run)."""
    return list(cfg.seed) if isinstance(cfg.seed, (ListConfig, list, tuple)) else None


def lane_config(cfg: DictConfig, seed: int) -> DictConfig:
    """The config of the single run a lane is."""
    lane = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    lane.seed = seed
    return lane


def validate_lanes(cfg: DictConfig, run_dir: Path) -> list[Path]:
    """Raises :class:`ConfigError` for what lanes cannot do; returns the lanes' run directories."""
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
    dirs = [run_dir / f"seed={s}" for s in seeds]
    for seed, lane_dir in zip(seeds, dirs):
        lane = lane_config(cfg, seed)
        if lane.resume is True:  # the job's checkpoint, checked below, holds the lanes' state
            lane.resume = "auto"
        validate(lane, lane_dir)
    if cfg.buffer.name == "paper_prioritized":  # after validate: env.id and frames are valid
        _check_paper_buffer_never_fills(cfg)
    if (
        cfg.resume is True
        and checkpoint_dir(run_dir) is None
        and not all(_complete(cfg, d) for d in dirs)
    ):
        raise ConfigError(
            f"resume=true but {run_dir} holds no lanes checkpoint: run without "
            "resume=true first (resume=auto continues a job whether or not it has one)."
        )
    return dirs


def _check_paper_buffer_never_fills(cfg: DictConfig) -> None:
    """Lanes run buffer=paper_prioritized without its writer (whose eviction and pointers act
    within one run's 1-D storage): exact only where a run cannot fill the buffer, so that the
    eviction never acts and the pointers are the ring's order."""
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


def make_lane_env(
    env_id: str, seeds: list[int], restored: list[ResumableEnv] | None = None
) -> tuple[GymWrapper, list[ResumableEnv]]:
    """The lanes' envs as one ``SyncVectorEnv``, each seeding its episodes as :func:`make_env` does
    (or the ``restored`` envs of a checkpoint).

    ``AutoresetMode.DISABLED``: TorchRL resets each lane when its episode ends, as it resets a
    single env, so each lane's transitions are its single run's.
    """

    def lane(i, seed):
        if restored is not None:
            return restored[i]
        return ResumableEnv(seeded_env(env_id, seed))

    envs = gym.vector.SyncVectorEnv(
        [lambda i=i, s=s: lane(i, s) for i, s in enumerate(seeds)],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    return GymWrapper(envs, device=None), envs.envs


class LaneEGreedyPolicy(nn.Module):
    """Observations ``[lanes, obs]`` -> one-hot actions: each lane's ``TensorDictSequential(QValueActor, EGreedyModule)``.

    Lane ``i`` acts greedily on ``nets[i]`` (through :func:`~torchrl_dqbs.train.steps.module_free_forward`,
    on one row, as its single run's policy does: the same bits), then draws the
    epsilon coin and the random action from ``generators[i]``, in ``EGreedyModule``'s order,
    with ``eps[i]`` (set it in place).
    """

    def __init__(
        self, nets: list[nn.Module], eps: torch.Tensor, generators: list[torch.Generator], spec
    ):
        super().__init__()
        self.eps, self.generators = eps, generators
        self.q = [module_free_forward(net) for net in nets]
        self.actions, self.dtype = spec.shape[-1], spec.dtype

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        explore = exploration_type() in (ExplorationType.RANDOM, None)
        actions = []
        for q, eps, generator, x in zip(self.q, self.eps, self.generators, observation):
            action = greedy_one_hot(q(x))
            if explore:
                coin = torch.rand((), generator=generator) < eps
                random = F.one_hot(
                    torch.randint(self.actions, (), generator=generator), self.actions
                ).to(self.dtype)
                action = torch.where(coin.unsqueeze(-1), random, action)
            actions.append(action)
        return torch.stack(actions)


def make_lane_buffer(cfg: DictConfig, seeds: list[int]) -> TensorDictReplayBuffer:
    """One ``[time, lanes]`` storage; each lane sampled by the sampler its single run would use."""
    samplers = [make_sampler(cfg, lane=True) for _ in seeds]
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.buffer.size * len(seeds), ndim=2, device="auto"),
        sampler=LaneSampler(samplers, [torch.Generator().manual_seed(s) for s in seeds]),
        dim_extend=0,
    )


class LaneHardUpdate(HardUpdate):
    """TorchRL's ``HardUpdate`` one lane at a time: ``step(lane)`` copies that lane's parameters
    of a :class:`~torchrl_dqbs.train.steps.LaneLinear` network to its target, as the lane's single run
    copies its network at each of its episode ends."""

    def __init__(self, loss_module):
        super().__init__(loss_module, value_network_update_interval=0)
        self._pairs: dict[int, list] = {}  # lane -> [(source, target)]
        for key, source in self._sources.items(True, True):
            if key[-2] in ("weights", "biases"):  # LaneLinear's ParameterLists, one entry per lane
                target = self._targets.get(("target_" + key[0], *key[1:]))
                self._pairs.setdefault(int(key[-1]), []).append((source, target))

    def step(self, lane: int) -> None:
        for source, target in self._pairs[lane]:
            target.data.copy_(source.data)


def _complete(cfg: DictConfig, lane_dir: Path) -> bool:
    """Whether the lane's ``eval.csv`` reaches its end (:func:`~torchrl_dqbs.train.trainer.finished`)."""
    try:
        with open(lane_dir / "eval.csv", newline="") as file:
            rows = [(int(row["episode"]), int(row["frames"])) for row in csv.DictReader(file)]
    except (OSError, KeyError, ValueError):
        return False
    return bool(rows) and finished(cfg, *rows[-1])


def _write_lane_dir(cfg: DictConfig, lane_dir: Path, run_dir: Path) -> None:
    """The lane's ``.hydra/``: its config and the job's overrides with its own seed."""
    hydra_dir = lane_dir / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, hydra_dir / "config.yaml")
    job_overrides = run_dir / ".hydra" / "overrides.yaml"
    overrides = yaml.safe_load(job_overrides.read_text()) if job_overrides.is_file() else []
    overrides = [o for o in overrides or [] if not str(o).startswith("seed=")] + [
        f"seed={cfg.seed}"
    ]
    (hydra_dir / "overrides.yaml").write_text(yaml.safe_dump(overrides))


@dataclass
class Lanes:
    """What the lanes share and what each keeps, built as each lane's single run builds its own."""

    env: GymWrapper  # the lanes' envs, batched
    lane_envs: list[ResumableEnv]  # per lane: its env inside the batched one
    eval_envs: list[tuple]  # per lane: (GymWrapper, EpisodeSeeds) of make_env
    nets: list[nn.Module]  # per lane: its Q-network (its parameters train in place)
    eps: torch.Tensor  # per lane: its epsilon (the policy reads it at every step)
    generators: list[torch.Generator]  # per lane: its exploration draws
    bellman_loss: DQNLoss
    sarsa_loss: SARSALoss
    optimizer: torch.optim.Adam  # over every lane's parameters
    gradient_step: Callable  # over the lane network: [lanes, rows] batches
    target_update: LaneHardUpdate
    rb: TensorDictReplayBuffer
    beta: LambdaScheduler | None  # prioritized replay's importance-sampling exponent
    keys: set
    collector: Collector

    def state_dict(self) -> dict:
        """What a checkpoint carries besides the buffer (``rb.dumps``) and the job's counters."""
        return {
            "nets": [net.state_dict() for net in self.nets],
            **learner_state(self.bellman_loss, self.optimizer, self.beta),
            "policy_generators": [g.get_state() for g in self.generators],
            "envs": self.lane_envs,  # mid-episode: each with the observation it is at
        }

    def load_state_dict(self, state: dict, buffer: Path) -> None:
        """Loads :meth:`state_dict` and the buffer dumped at ``buffer``; the envs are
        :func:`make_lanes`' ``restored_envs``."""
        for net, net_state in zip(self.nets, state["nets"], strict=True):
            net.load_state_dict(net_state)
        load_learner_state(state, self.bellman_loss, self.optimizer, self.beta)
        self.rb.loads(buffer)
        for generator, generator_state in zip(
            self.generators, state["policy_generators"], strict=True
        ):
            generator.set_state(generator_state)


def make_lanes(
    cfg: DictConfig, seeds: list[int], restored_envs: list[ResumableEnv] | None = None
) -> Lanes:
    """The lanes of ``seeds``, ready to collect: every random draw so far each lane's single run's
    (with ``restored_envs``, the envs of a checkpoint, whose state the caller then loads)."""
    # per lane, as its single run: the network from torch.manual_seed(seed), then a generator
    # that continues the global RNG from there (its exploration draws)
    eval_envs, nets, generators = [], [], []
    for seed in seeds:
        eval_envs.append(make_env(cfg.env.id, seed + 1_000_000, cfg.device))
        torch.manual_seed(seed)
        nets.append(make_actor(eval_envs[-1][0], cfg.network.num_cells)[0].module)
        generators.append(torch.Generator())
        generators[-1].set_state(torch.get_rng_state())
    env, lane_envs = make_lane_env(cfg.env.id, seeds, restored_envs)
    spec = eval_envs[0][0].action_spec
    lane_actor = QValueActor(lane_network(nets), in_keys=["observation"], spec=spec)
    bellman_loss, sarsa_loss, optimizer, gradient_step = make_learner(
        cfg, lane_actor, spec, lanes=True
    )
    eps = torch.full((len(seeds),), epsilon(cfg, Progress()), dtype=torch.float32)
    policy = LaneEGreedyPolicy(nets, eps, generators, env.action_spec)
    rb = make_lane_buffer(cfg, seeds)
    for lane_env in restored_envs or ():
        lane_env.resume()
    return Lanes(
        env=env,
        lane_envs=lane_envs,
        eval_envs=eval_envs,
        nets=nets,
        eps=eps,
        generators=generators,
        bellman_loss=bellman_loss,
        sarsa_loss=sarsa_loss,
        optimizer=optimizer,
        gradient_step=gradient_step,
        target_update=LaneHardUpdate(bellman_loss),
        rb=rb,
        beta=(
            make_beta_scheduler(rb, cfg.buffer.beta)
            if cfg.buffer.name in PRIORITIZED_BUFFERS
            else None
        ),
        keys=stored_keys(bellman_loss, sarsa_loss),
        # last: building the collector resets the envs (a restored env resumes where it was) and
        # calls the policy once (each lane's first draws, as in its run)
        collector=make_collector(
            env,
            TensorDictModule(policy, in_keys=["observation"], out_keys=["action"]),
            cfg.frames_per_batch,
        ),
    )


def train_lanes(cfg: DictConfig, run_dir: str | Path) -> list[Progress]:
    """Trains the seeds of ``cfg.seed`` (a list) as lanes; returns the trained lanes' final counters.

    With ``resume=auto`` (or ``true``) a job continues from its checkpoint. Without one,
    ``resume=auto`` skips the lanes whose ``eval.csv`` is complete and trains the others from
    their start: a lane is its seed's single run whichever lanes train beside it.
    """
    run_dir = Path(run_dir)
    seeds = lane_seeds(cfg)
    lane_dirs = validate_lanes(cfg, run_dir)
    lane_cfgs = [lane_config(cfg, s) for s in seeds]
    if cfg.resume and all(_complete(c, d) for c, d in zip(lane_cfgs, lane_dirs)):
        print(f"done: every lane of {run_dir} is complete", file=sys.stderr)
        return []
    checkpoint, state = load_checkpoint(cfg, run_dir)
    if checkpoint is not None:  # the lanes it was training
        todo = [seeds.index(s) for s in state["seeds"]]
    elif cfg.resume == "auto":
        todo = [i for i, (c, d) in enumerate(zip(lane_cfgs, lane_dirs)) if not _complete(c, d)]
    else:
        todo = list(range(len(seeds)))
    if len(todo) < len(seeds):
        print(
            f"resume: seeds {[s for i, s in enumerate(seeds) if i not in todo]} are complete; "
            f"training {[seeds[i] for i in todo]}",
            file=sys.stderr,
        )
    seeds, lane_dirs, lane_cfgs = ([x[i] for i in todo] for x in (seeds, lane_dirs, lane_cfgs))
    torch.set_num_threads(1)
    lanes = len(seeds)

    parts = make_lanes(cfg, seeds, state["envs"] if state else None)
    can_checkpoint = all(checkpointable(env) for env in parts.lane_envs)
    if not can_checkpoint:
        warnings.warn(
            f"{cfg.env.id} does not pickle with its state: these lanes keep no checkpoint "
            "(an interrupted job trains its incomplete lanes again).",
            stacklevel=2,
        )

    progress = [Progress() for _ in seeds]
    running, iterations, wall_s = [True] * lanes, 0, 0.0
    if state is not None:
        parts.load_state_dict(state, checkpoint / "buffer")
        progress = [Progress(**p) for p in state["progress"]]
        running, iterations, wall_s = state["running"], state["iterations"], state["wall_s"]
        for lane, p in enumerate(progress):
            parts.eps[lane] = epsilon(cfg, p)
    runs = []
    for seed, lane_cfg, lane_dir, p, (eval_env, eval_seeded), net, on in zip(
        seeds, lane_cfgs, lane_dirs, progress, parts.eval_envs, parts.nets, running
    ):
        _write_lane_dir(lane_cfg, lane_dir, run_dir)
        truncate_eval_csv(lane_dir / "eval.csv", p.episode)  # rows after the checkpoint come again
        runs.append(
            Run(
                seed,
                lane_dir,
                p,
                eval_env,
                eval_seeded,
                net,
                make_logger(lane_cfg, lane_dir),
                running=on,
            )
        )
    last_checkpoint = time.perf_counter()

    def save(job: Job) -> None:  # after a lane's evaluation, at most every CHECKPOINT_INTERVAL_S
        nonlocal last_checkpoint
        if (
            can_checkpoint
            and any(r.running for r in runs)
            and time.perf_counter() - last_checkpoint >= CHECKPOINT_INTERVAL_S
        ):
            save_checkpoint(
                run_dir,
                cfg,
                {
                    **parts.state_dict(),
                    "seeds": seeds,
                    "progress": [asdict(p) for p in progress],
                    "running": [r.running for r in runs],
                    "iterations": job.iterations,
                    "wall_s": job.wall_s,
                },
                parts.rb,
            )
            last_checkpoint = time.perf_counter()

    keys = parts.keys
    train_loop(
        Job(
            cfg=cfg,
            runs=runs,
            collector=parts.collector,
            # [lanes, frames_per_batch] -> [time, lanes], the storage's layout
            store=lambda data: parts.rb.extend(
                data.select(*keys).reshape(lanes, -1).transpose(0, 1)
            ),
            rb=parts.rb,
            bellman_loss=parts.bellman_loss,
            sarsa_loss=parts.sarsa_loss,
            gradient_step=parts.gradient_step,
            beta=parts.beta,
            eps=parts.eps,
            copy_target=parts.target_update.step,
            checkpoint=save,
            describe=f"{cfg.algo.name}/{cfg.buffer.name} {cfg.env.name} {lanes} lanes",
            iterations=iterations,
            wall_s=wall_s,
        )
    )
    remove_checkpoint(run_dir)  # every lane is complete: nothing to resume
    return progress
