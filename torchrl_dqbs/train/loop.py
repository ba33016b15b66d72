"""The loop: the paper's Algorithm 1 for one seed or for several as lanes of one process.

Read :func:`train_loop` next to the paper's Algorithm 1: one env step through the collector,
store it, one DQBS iteration (:func:`~torchrl_dqbs.schedule.dqbs_iteration`), and at every
episode end the target copy, the epsilon decay, and every ``eval.interval`` episodes an
evaluation (:func:`evaluate`) and a row of ``eval.csv``; a checkpoint after the first
evaluation, then after an evaluation at most once every ``CHECKPOINT_INTERVAL_S`` seconds, and
(one seed) after the last. :func:`train` and :func:`train_lanes` put the schema
(:mod:`~torchrl_dqbs.train.schema`), the build (:mod:`~torchrl_dqbs.train.build`) and the run
directory (:mod:`~torchrl_dqbs.train.rundir`) around it. SIGTERM or SIGINT while a job trains
(:func:`stop_on_signals`) checkpoints it at the end of its batch and raises :class:`Stopped`.

Lanes (``seed=[227,222,1003,1123]``, :mod:`~torchrl_dqbs.lanes`): each lane is its seed's
run in distribution, with its run directory ``<run_dir>/seed=<s>/`` (``.hydra/config.yaml``
and ``eval.csv``, which the report reads like any run). A lane that has finished its episodes
keeps being stepped (its results are final) until the last lane finishes. A lanes job
checkpoints in its own directory; ``resume=auto`` (or ``true``) continues from it, and a job
without one skips its complete lanes. A job that lanes cannot batch (a buffer with a writer,
``buffer=paper_prioritized``; a network that does not stack) trains its seeds one after another
as single runs, each in its ``seed=<s>/`` directory.

Application module: imports the library, torch/tensordict/torchrl and the ``train`` extra; the
library never imports it.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import torch
import yaml
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_dqbs.lanes import stacked_network
from torchrl_dqbs.samplers.batched import BatchedLaneSampler
from torchrl_dqbs.schedule import dqbs_iteration
from torchrl_dqbs.train import rundir
from torchrl_dqbs.train.build import (
    Parts,
    build,
    make_network,
    make_sampler,
    seeded_env,
    wrap_env,
)
from torchrl_dqbs.train.schema import ConfigError, check, lane_config, lane_seeds

# An interrupted run or lanes job loses at most this much training; a checkpoint costs tens of
# milliseconds (it is fsynced), too much to write at every evaluation of a short run.
CHECKPOINT_INTERVAL_S = 30.0
# A greedy episode longer than this is cut (an env without a step limit).
MAX_EVAL_STEPS = 100_000


class Diverged(RuntimeError):
    """The value estimates became NaN or inf: reported as one line, nothing logged for it."""


class Stopped(Exception):
    """A SIGTERM (a scheduler's preemption) or SIGINT (Ctrl-C) stopped the job at the end of a
    batch, checkpointed: ``resume=auto`` continues it as if uninterrupted."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(
            f"{signal.Signals(signum).name}: checkpointed at the end of the batch; resume=auto "
            "continues the run"
        )


@contextlib.contextmanager
def stop_on_signals(job: Job):
    """While the job trains, SIGTERM and SIGINT set ``job.signalled`` (:func:`train_loop`
    checkpoints at the end of its batch and raises :class:`Stopped`); a second one stops at
    once (KeyboardInterrupt, the last checkpoint kept). The previous handlers come back after.
    Signals reach the main thread only: elsewhere nothing is installed."""

    def handler(signum, frame):
        if job.signalled is not None:
            raise KeyboardInterrupt
        job.signalled = signum

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)


@dataclass
class Progress:
    """Counters a checkpoint carries; everything else is derived from them."""

    episode: int = 0
    frames: int = 0
    iterations: int = 0
    evaluations: int = 0
    return_smoothed: float | None = None
    wall_s: float = 0.0


def check_record(cfg, run: dict, seeds: list[int]) -> None:
    """A ``ValueError`` for a checkpoint's run record (``value.json``) that does not fit this
    job: every value of its type and range, read into nothing before."""

    def need(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"its run record's {what}")

    def count(x) -> bool:
        return type(x) is int and x >= 0

    def number(x) -> bool:
        return type(x) in (int, float) and math.isfinite(x)

    lanes = run["seeds"]
    need(isinstance(lanes, list) and lanes and set(lanes) <= set(seeds), f"seeds are not {seeds}")
    need(len(set(lanes)) == len(lanes), "seeds repeat")
    for key in ("progress", "running", "envs", "rows"):
        need(isinstance(run[key], list) and len(run[key]) == len(lanes), f"{key} is not per lane")
    for p in run["progress"]:
        need(isinstance(p, dict) and set(p) == set(Progress.__annotations__), "progress keys")
        need(all(count(p[k]) for k in ("episode", "frames", "iterations", "evaluations")), "counts")
        need(p["episode"] <= cfg.episodes, f"episode is past episodes={cfg.episodes}")
        need(p["return_smoothed"] is None or number(p["return_smoothed"]), "return_smoothed")
        need(number(p["wall_s"]), "wall_s")
    need(all(type(on) is bool for on in run["running"]), "running flags")
    need(count(run["iterations"]) and number(run["wall_s"]), "iterations or wall_s")
    need(isinstance(run["pending"], list), "pending evaluations")
    for e in run["pending"]:  # [lane, eval.csv row, {scalar: value}]
        need(isinstance(e, list) and len(e) == 3 and e[0] in range(len(lanes)), "pending lanes")
        need(isinstance(e[1], dict) and count(e[1].get("frames")), "pending rows")
        need(isinstance(e[2], dict) and all(type(v) is float for v in e[2].values()), "pending")
    for rows, p in zip(run["rows"], run["progress"]):  # rebuild eval.csv: numbers, one per column
        need(
            isinstance(rows, list) and len(rows) == p["evaluations"], "rows are not per evaluation"
        )
        for row in rows:
            need(isinstance(row, list) and len(row) == len(rundir.EVAL_COLUMNS), "row columns")
            need(count(row[0]) and count(row[1]) and all(map(number, row[2:])), "row values")


def finished(cfg: DictConfig, episodes: int, frames: int) -> bool:
    """Whether a run that has completed ``episodes`` episodes and collected ``frames`` frames is
    done: ``episodes`` reached, or the frame budget ``frames`` where one is set."""
    return episodes >= cfg.episodes or (cfg.frames is not None and frames >= cfg.frames)


def epsilon(cfg: DictConfig, progress: Progress) -> float:
    """The exploration rate after ``progress``: the paper's decay per episode, or with
    ``exploration.annealing_frames`` linear in frames, as TorchRL's ``EGreedyModule`` anneals."""
    e = cfg.exploration
    if e.annealing_frames is None:
        return max(e.eps_end, e.eps_init * e.eps_decay**progress.episode)
    return e.eps_init + (e.eps_end - e.eps_init) * min(1.0, progress.frames / e.annealing_frames)


def discounted_return(rewards: torch.Tensor, gamma: float) -> float:
    """``sum_t gamma^t r_t`` of one episode's rewards, in float64."""
    reward = rewards.reshape(-1).double()
    return float((reward * gamma ** torch.arange(reward.numel(), dtype=torch.float64)).sum())


@torch.no_grad()
def evaluate(parts: Parts, lanes: list[int], numbers: list[int], gamma: float) -> list[float]:
    """The mean discounted return of evaluation ``numbers[i]`` of lane ``lanes[i]``, for each i.

    An evaluation is one greedy episode in each of the lane's evaluation envs
    (``parts.eval_envs[lane]``), seeded by the evaluation's number, so that evaluation ``n`` of
    a run meets the same starts, resumed or not. Every episode of every evaluation is played at
    once: one call of the actor (``QValueActor`` under ``ExplorationType.DETERMINISTIC``) per
    step on ``[episodes, *obs]`` observations (lanes: ``[lanes, episodes, *obs]``), each env
    stepped until its episode ends; observations, rewards and actions pass through the
    evaluation env's ``GymWrapper`` conversions.
    """
    wrapper, episodes = parts.eval_wrapper, len(parts.eval_envs[0])
    spec = wrapper.observation_spec["observation"]
    observation = torch.zeros((len(parts.seeds), episodes, *spec.shape), dtype=spec.dtype)
    playing = {}  # (lane, episode) -> its env
    for lane, number in zip(lanes, numbers):
        for i, env in enumerate(parts.eval_envs[lane]):
            env.episode = number * episodes + i
            observation[lane, i] = wrapper.read_obs(env.reset()[0])["observation"]
            playing[lane, i] = env
    rewards = {key: [] for key in playing}
    x = observation if parts.lanes else observation[0]
    batch = x.shape[: x.dim() - len(spec.shape)]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(MAX_EVAL_STEPS):
            action = parts.actor(TensorDict(observation=x, batch_size=batch))["action"]
            action = action if parts.lanes else action.unsqueeze(0)
            for (lane, i), env in list(playing.items()):
                step = env.step(wrapper.action_spec.to_numpy(action[lane, i], safe=False))
                observation[lane, i] = wrapper.read_obs(step[0])["observation"]
                rewards[lane, i].append(wrapper.read_reward(step[1]))
                if step[2] or step[3]:  # terminated or truncated
                    del playing[lane, i]
            if not playing:
                break
    return [
        sum(discounted_return(torch.stack(rewards[lane, i]), gamma) for i in range(episodes))
        / episodes
        for lane in lanes
    ]


@dataclass
class Run:
    """One seed's run inside a :class:`Job`: what its episode ends read and write."""

    seed: int
    run_dir: Path
    progress: Progress
    logger: Any
    running: bool = True  # False once it has finished its episodes (its results are final)
    rows: list = field(default_factory=list)  # its eval.csv rows, in EVAL_COLUMNS order


@dataclass
class Job:
    """What :func:`train_loop` steps: the :class:`~torchrl_dqbs.train.build.Parts` of one run or
    of several seeds as lanes, and their runs (lane ``i`` of a step is ``runs[i]``)."""

    cfg: DictConfig
    parts: Parts
    runs: list[Run]
    run_dir: Path  # where its checkpoint is: the run's directory, or the lanes job's
    lanes: bool  # a lanes job (each run in its seed=<s>/), of one lane or more
    describe: str  # the progress bar's label
    iterations: int = 0
    wall_s: float = 0.0  # training time so far, checkpoints included
    # this batch's evaluations, not yet in eval.csv: a checkpoint carries them, then they are
    # written, so a kill in between loses none (resume writes the missing ones)
    pending: list = field(default_factory=list)  # [lane, eval.csv row, {scalar: value}]
    signalled: int | None = None  # a signal that asked the job to stop (stop_on_signals)
    last_checkpoint: float | None = None  # its perf_counter()

    def checkpoint_due(self) -> bool:
        """After a batch with an evaluation: the first evaluation checkpoints, then one at most
        every ``CHECKPOINT_INTERVAL_S``. At the end a single run's last checkpoint says it is
        complete; a lanes job's lanes are complete by their ``eval.csv``."""
        if not any(r.running for r in self.runs):
            return not self.lanes
        return (
            self.last_checkpoint is None
            or time.perf_counter() - self.last_checkpoint >= CHECKPOINT_INTERVAL_S
        )

    def checkpoint(self) -> None:
        rundir.save_checkpoint(
            self.run_dir,
            self.cfg,
            self.parts,
            self.parts.rb,
            {
                "seeds": [r.seed for r in self.runs],
                "progress": [asdict(r.progress) for r in self.runs],
                "running": [r.running for r in self.runs],
                "iterations": self.iterations,
                "wall_s": self.wall_s,
                "envs": [env.state() for env in self.parts.train_envs],
                "pending": self.pending,
                "rows": [r.rows for r in self.runs],
            },
        )
        self.last_checkpoint = time.perf_counter()


def plain_config(cfg: DictConfig) -> SimpleNamespace:
    """``cfg`` resolved into nested namespaces, read as ``cfg`` is: the loop reads keys at every
    step, a ``DictConfig`` read costs microseconds, and an interpolated key (``episodes:
    ${env.episodes}``) is resolved anew at every read."""

    def plain(tree):
        if isinstance(tree, dict):
            return SimpleNamespace(**{k: plain(v) for k, v in tree.items()})
        return tree

    return plain(OmegaConf.to_container(cfg, resolve=True))


def train_loop(job: Job) -> None:
    """The paper's Algorithm 1 for every lane of ``job``: ``frames_per_batch`` env steps of each
    through the collector (1 by default), stored; ``updates_per_batch`` DQBS iterations
    (:func:`~torchrl_dqbs.schedule.dqbs_iteration`, every lane's batches at once; 1 by default),
    the target copied every ``target_update_interval`` of them if that is set; and then, for
    each episode end of the batch in time order, the lane's target copy (when no interval is
    set), its epsilon decay, and every ``eval.interval`` episodes its evaluation; the batch's
    evaluations run together (:func:`evaluate`: no gradient step comes between them), then
    their ``eval.csv`` rows, scalars and the job's checkpoint (when ``job.checkpoint_due``).
    """
    cfg, runs, parts = plain_config(job.cfg), job.runs, job.parts
    lanes, rows = len(runs), cfg.batch_size // cfg.algo.steps
    frames_per_batch, interval = cfg.frames_per_batch, cfg.target_update_interval
    annealing = cfg.exploration.annealing_frames is not None  # epsilon moves with frames
    # the frames of each lane stored before its first iteration
    replay_start = cfg.batch_size if cfg.replay_start_frames is None else cfg.replay_start_frames
    bar = _progress_bar(cfg, job.describe, lanes, sum(r.progress.episode for r in runs))
    started = time.perf_counter() - job.wall_s
    frames_at_start = sum(r.progress.frames for r in runs)
    losses = None

    def evaluations(lanes_now: list[int]) -> None:
        """The evaluations of ``lanes_now``, of their networks now: rows and scalars."""
        numbers = [runs[lane].progress.evaluations for lane in lanes_now]
        returns = evaluate(parts, lanes_now, numbers, cfg.eval.gamma)
        for lane, new in zip(lanes_now, returns):
            p, eps = runs[lane].progress, float(parts.eps[lane])
            loss = (
                math.nan
                if losses is None
                else float(losses.reshape(len(losses), -1)[:, lane].mean())
            )
            p.evaluations += 1
            p.return_smoothed = (
                new if p.return_smoothed is None else 0.3 * new + 0.7 * p.return_smoothed
            )
            p.wall_s = time.perf_counter() - started
            fps = (sum(r.progress.frames for r in runs) - frames_at_start) / max(p.wall_s, 1e-9)
            row = [p.episode, p.frames, new, p.return_smoothed, round(p.wall_s, 3)]
            scalars = {
                "eval/return": new,
                "eval/return_smoothed": p.return_smoothed,
                "train/epsilon": eps,
                "train/fps": fps,
                "train/loss": loss,
            }
            job.pending.append([lane, dict(zip(rundir.EVAL_COLUMNS, row)), scalars])
            runs[lane].rows.append(row)
            bar.set_postfix(eval=f"{new:.1f}", eps=f"{eps:.3f}", fps=f"{fps:.0f}")

    for data in parts.collector if any(r.running for r in runs) else ():
        parts.store(data)
        for lane, run in enumerate(runs):  # an evaluation after this batch counts all its frames
            run.progress.frames += run.running * frames_per_batch
            if annealing:
                parts.eps[lane] = epsilon(cfg, run.progress)
        for _ in range(cfg.updates_per_batch):
            if len(parts.rb) < replay_start * lanes:
                break
            try:
                losses = dqbs_iteration(
                    parts.rb, parts.losses, rows, parts.gradient_step, chain=cfg.algo.chain
                )
            except FloatingPointError as err:
                p = runs[0].progress
                where = (
                    f"episode {p.episode + 1}, frame {p.frames}"
                    if lanes == 1
                    else f"lanes {[r.seed for r in runs]}"
                )
                raise Diverged(
                    f"training diverged at iteration {job.iterations + 1} ({where}): {err}; try a "
                    f"smaller lr (lr={cfg.lr}). The last checkpoint is kept."
                ) from None
            job.iterations += 1
            if parts.beta is not None:
                parts.beta.step()
            if interval is not None and job.iterations % interval == 0:
                parts.copy_target()
        evaluated = []
        # (step, lane) of every episode end, in time order: data is [lanes, frames_per_batch]
        ends = data["next", "done"].reshape(lanes, -1).T.nonzero().tolist()
        for _, lane in ends:
            run = runs[lane]
            if not run.running:
                continue
            p = run.progress
            p.iterations = job.iterations
            p.episode += 1
            if interval is None:
                parts.copy_target([lane])
            parts.eps[lane] = epsilon(cfg, p)
            bar.update(1)
            if p.episode % cfg.eval.interval == 0 or p.episode >= cfg.episodes:
                evaluated.append(lane)
            run.running = p.episode < cfg.episodes
        for lane, run in enumerate(runs):  # a frame budget ends a run at the end of a batch
            if not run.running or not finished(cfg, run.progress.episode, run.progress.frames):
                continue
            if lane not in evaluated:  # its last evaluation, of the network the batch left
                run.progress.iterations = job.iterations
                evaluated.append(lane)
            run.running = False
        if evaluated:
            evaluations(evaluated)
        # a signal checkpoints the complete batch: resume=auto continues from its end
        if (evaluated and job.checkpoint_due()) or job.signalled is not None:
            job.wall_s = time.perf_counter() - started
            job.checkpoint()
        emit(runs, job.pending)
        if not any(r.running for r in runs):
            break
        if job.signalled is not None:
            parts.collector.shutdown()
            bar.close()
            raise Stopped(job.signalled)
    parts.collector.shutdown()
    bar.close()
    for run in runs:
        p = run.progress
        print(
            f"done: seed={run.seed} return_smoothed={p.return_smoothed:.2f} frames={p.frames} "
            f"wall={p.wall_s:.1f}s run_dir={run.run_dir}",
            file=sys.stderr,
        )


def emit(runs: list[Run], pending: list, rows: bool = True) -> None:
    """Writes the ``pending`` evaluations' ``eval.csv`` rows (unless not ``rows``) and scalars,
    and empties it."""
    for lane, row, scalars in pending:
        run = runs[lane]
        if rows:
            rundir.append_eval_row(run.run_dir / "eval.csv", row)
        for name, value in scalars.items():
            run.logger.log_scalar(name, value, step=row["frames"])
    pending.clear()


# -- a job from a config --------------------------------------------------------------


def train(cfg: DictConfig, run_dir: str | Path) -> Progress:
    """Trains one configuration in ``run_dir`` (:func:`train_loop` with one lane); returns the
    final counters."""
    cfg = check(cfg)
    if lane_seeds(cfg) is not None:
        raise ConfigError(
            f"seed={list(cfg.seed)} is a list, which trains lanes: call "
            "torchrl_dqbs.train.loop.train_lanes (python train.py does)."
        )
    return _train_job(cfg, Path(run_dir), [cfg.seed])[0]


def train_lanes(cfg: DictConfig, run_dir: str | Path) -> list[Progress]:
    """Trains the seeds of ``cfg.seed`` (a list) as lanes; returns the trained lanes' final
    counters.

    With ``resume=auto`` (or ``true``) a job continues from its checkpoint. Without one,
    ``resume=auto`` skips the lanes whose ``eval.csv`` is complete and trains the others from
    their start, as a job of those seeds.
    """
    cfg = check(cfg)
    if lane_seeds(cfg) is None:
        raise ConfigError(
            f"seed={cfg.seed} is one seed, which trains no lanes: call "
            "torchrl_dqbs.train.loop.train (python train.py does)."
        )
    return _train_job(cfg, Path(run_dir), lane_seeds(cfg))


def _complete(cfg: DictConfig, lane_dir: Path) -> bool:
    """Whether the lane's ``eval.csv`` reaches its end (:func:`finished`)."""
    try:
        rows = rundir.read_eval_rows(lane_dir / "eval.csv")
    except (OSError, ValueError):
        return False
    return bool(rows) and finished(cfg, *rows[-1][:2])


def _write_lane_dir(cfg: DictConfig, lane_dir: Path, run_dir: Path) -> None:
    """The lane's ``.hydra/``: its config and the job's overrides with its own seed."""
    hydra_dir = lane_dir / ".hydra"
    hydra_dir.mkdir(parents=True, exist_ok=True)
    rundir.replace_file(hydra_dir / "config.yaml", OmegaConf.to_yaml(cfg))
    job_overrides = run_dir / ".hydra" / "overrides.yaml"
    overrides = yaml.safe_load(job_overrides.read_text()) if job_overrides.is_file() else []
    overrides = [o for o in overrides or [] if not str(o).startswith("seed=")] + [
        f"seed={cfg.seed}"
    ]
    rundir.replace_file(hydra_dir / "overrides.yaml", yaml.safe_dump(overrides))


def unbatched(cfg: DictConfig) -> str | None:
    """Why the seeds of ``cfg`` cannot train as batched lanes, or None where they can."""
    if cfg.buffer.writer is not None:
        return f"buffer={cfg.buffer.name}'s writer acts within one run's storage"
    try:  # the samplers it batches: TorchRL's RandomSampler and the chain samplers
        BatchedLaneSampler([make_sampler(cfg), make_sampler(cfg)], torch.Generator())
    except ValueError as err:
        return str(err).rstrip(".")
    net = make_network(cfg, wrap_env(seeded_env(cfg.env, 0), cfg.device))
    if stacked_network([net]) is None:
        return f"network {cfg.network._target_} is not a stack of nn.Linear and nn.ReLU layers"
    return None


def _train_job(cfg: DictConfig, run_dir: Path, seeds: list[int]) -> list[Progress]:
    """One seed (``run_dir`` is its run directory) or lanes (each in ``run_dir/seed=<s>``)."""
    lanes = lane_seeds(cfg) is not None
    why = unbatched(cfg) if lanes else None
    lock = rundir.open_run_dir(run_dir)  # held to the end of this process, or of this job
    try:
        if why is None:
            return _train_locked(cfg, run_dir, seeds, lanes)
        print(f"lanes: {why}; training seeds {seeds} one by one", file=sys.stderr)
        progress = []
        for seed in seeds:
            lane_cfg, lane_dir = lane_config(cfg, seed), run_dir / f"seed={seed}"
            _write_lane_dir(lane_cfg, lane_dir, run_dir)
            progress += _train_job(lane_cfg, lane_dir, [seed])
        return progress
    finally:
        os.close(lock)


def _train_locked(cfg, run_dir: Path, seeds: list[int], lanes: bool) -> list[Progress]:
    """The job in ``run_dir``, its lock held: refused where ``resume`` does not fit what the
    directory holds, continued from its checkpoint where there is one to resume."""
    dirs = {s: run_dir / f"seed={s}" if lanes else run_dir for s in seeds}
    cfgs = {s: lane_config(cfg, s) if lanes else cfg for s in seeds}
    complete = {s: lanes and _complete(cfgs[s], dirs[s]) for s in seeds}
    has_checkpoint = rundir.checkpoint_dir(run_dir) is not None
    if lanes and cfg.resume and all(complete.values()):
        print(f"done: every lane of {run_dir} is complete", file=sys.stderr)
        return []
    if lanes and cfg.resume is True and not has_checkpoint:
        raise ConfigError(
            f"resume=true but {run_dir} holds no lanes checkpoint: run without "
            "resume=true first (resume=auto continues a job whether or not it has one)."
        )
    for s in seeds:  # a lanes job's checkpoint is the record of all its lanes
        if not complete[s] and not (lanes and has_checkpoint):
            rundir.check_resume(cfgs[s], dirs[s], has_checkpoint)

    torch.set_num_threads(1)  # tiny networks: more threads only add overhead
    record = rundir.read_run_record(cfg, run_dir)
    resumed = record is not None
    try:  # a record that passed its checksums, crafted or of another version: refused
        if resumed and "rows" not in record:  # an earlier trainer's record
            record["rows"] = _written_rows(record, run_dir, lanes)
        if resumed:
            check_record(cfg, record, seeds)
        todo = (  # a checkpoint's lanes, or (resume=auto) those not complete
            record["seeds"]
            if resumed
            else [s for s in seeds if not (complete[s] and cfg.resume == "auto")]
        )
        if len(todo) < len(seeds):
            print(
                f"resume: seeds {[s for s in seeds if s not in todo]} are complete; "
                f"training {todo}",
                file=sys.stderr,
            )
        progress = [Progress(**p) for p in record["progress"]] if resumed else None
        parts = build(cfg, todo, env_states=record["envs"] if resumed else None)
    except (ValueError, TypeError, KeyError) as err:
        if not resumed:
            raise
        raise rundir.refuse(rundir.checkpoint_dir(run_dir), err) from None
    if resumed:
        rundir.load_checkpoint(run_dir, parts, parts.rb)
    else:  # a fresh job's record
        progress = [Progress() for _ in todo]
        record = {"running": [True] * len(todo), "iterations": 0, "wall_s": 0.0, "pending": []}
        record["rows"] = [[] for _ in todo]

    runs, mode = [], "lanes" if lanes else "single"
    for lane, (seed, p) in enumerate(zip(todo, progress)):
        parts.eps[lane] = epsilon(cfg, p)
        if lanes:
            _write_lane_dir(cfgs[seed], dirs[seed], run_dir)
        # eval.csv is the checkpoint's rows, whatever a kill or damage left in it; the scalars
        # logged after it (its pending evaluations' too) come again
        rundir.write_eval_csv(dirs[seed] / "eval.csv", record["rows"][lane])
        rundir.record_provenance(dirs[seed], rundir.provenance(mode, p.episode))
        logger = rundir.make_logger(cfgs[seed], dirs[seed])
        waiting = any(e[0] == lane for e in record["pending"])  # logged at the checkpoint's frame
        rundir.truncate_scalars(dirs[seed], (p.frames + (not waiting)) * resumed, logger)
        on = record["running"][lane] and not finished(cfg, p.episode, p.frames)
        runs.append(Run(seed, dirs[seed], p, logger, running=on, rows=record["rows"][lane]))
    emit(runs, record["pending"], rows=False)  # the checkpoint's evaluations' scalars

    describe = f"{cfg.algo.name}/{cfg.buffer.name} {cfg.env.name} " + (
        f"{len(todo)} lanes" if lanes else f"seed {cfg.seed}"
    )
    job = Job(cfg, parts, runs, run_dir, lanes, describe, record["iterations"], record["wall_s"])
    with stop_on_signals(job):
        train_loop(job)
    if lanes:
        rundir.remove_checkpoint(run_dir)  # every lane is complete: nothing to resume
    return progress


def _written_rows(run: dict, run_dir: Path, lanes: bool) -> list[list]:
    """The rows of a run record that lacks them (an earlier trainer's): each lane's ``eval.csv``
    rows up to its checkpoint, then its pending ones; a ValueError where ``eval.csv`` is
    damaged (such a checkpoint has no rows to rebuild it from)."""
    rows = []
    for lane, (seed, p) in enumerate(zip(run["seeds"], run["progress"])):
        path = (run_dir / f"seed={seed}" if lanes else run_dir) / "eval.csv"
        kept = [r for r in rundir.read_eval_rows(path) if r[0] <= p["episode"]]
        last = kept[-1][0] if kept else -1
        kept += [
            [e[1][c] for c in rundir.EVAL_COLUMNS]
            for e in run["pending"]
            if e[0] == lane and e[1]["episode"] > last
        ]
        rows.append(kept)
    return rows


def _progress_bar(cfg: DictConfig, describe: str, lanes: int, done: int):
    from tqdm import tqdm

    return tqdm(
        total=cfg.episodes * lanes if cfg.frames is None else None,  # unknown with a frame budget
        initial=done,
        unit="ep",
        disable=not cfg.progress,
        desc=describe,
        dynamic_ncols=True,
    )
