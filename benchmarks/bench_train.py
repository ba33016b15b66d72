"""Trainer throughput against a minimal eager DQN loop, and the cost of a DQBS iteration.

Target 1, in ONE process, contenders interleaved (a, b, c, a, b, c, ...) ``--repeats``
times, measuring the source tree this file sits in, same episodes and seed, CartPole-v0, paper protocol (batch 64, MLP 64-64,
Adam 2e-3, gamma 0.99, epsilon 0.8 x0.95 per episode floor 0.05, target copy per
episode, buffer 1e5, one iteration per env step); median frames/s per contender:

(a) ``benchmarks/minimal_dqn.py``: raw gymnasium + eager PyTorch, no evaluation;
(b) ``torchrl_dqbs.train.loop.train`` with ``algo=dqn``;
(c) ``torchrl_dqbs.train.loop.train`` with ``algo=dqbs`` (backward_steps=3).

(b) and (c) run in-process on a ``hydra.compose``d config (as ``python train.py
env=cartpole algo=...`` would) with ``progress=false``, ``eval.interval=episodes``
and ``eval.episodes=1``: one greedy evaluation episode at the very end, which the
trainer's ``wall_s`` includes (its checkpoint write, after ``wall_s``, is not).
frames/s = ``frames / wall_s`` of the last ``eval.csv`` row; nothing else is
subtracted. ``wall_s`` starts after the env, networks, buffer and collector are built.
Targets: b/a >= 0.75, c/a >= 0.57.

Target 2: one ``dqbs_iteration`` with algo="dqbs", k=3 (a chain of 3 x 21 rows,
Bellman + 2 SARSA steps) vs 3 calls of ``dqbs_iteration`` with algo="dqn",
batch_size=21 (3 DQN steps of 21 rows), with networks, losses, optimizer and
buffers built as the trainer builds them (its make_env / make_actor / make_learner /
make_buffer, so the gradient step the config selects: by default, fused=auto, the written-out one),
on buffers holding the same 20,000 CartPole-like transitions (the collector's keys, episodes of 10-200 steps).
Interleaved call by call, median time. Target: ratio <= 1.15.

Then where the time goes, each part with the trainer's own pieces: a steady-state frame
phase by phase (collector step, ``rb.extend``, iteration); the minimal loop's eager gradient
step alone; evaluation (``evaluate`` against TorchRL's rollout); a collector step against
variants without each of the trainer's choices, and split into its policy call, the
``GymWrapper`` step and the collector's bookkeeping; and ``rb.extend`` against a storage
on "cpu".

    OMP_NUM_THREADS=1 python benchmarks/bench_train.py [--episodes 30] [--repeats 2] [--seed 227]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import datetime  # noqa: E402
import gc  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
import torchrl  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs import GymWrapper  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# Measure the tree this file sits in (not whatever an editable install points at).
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import minimal_dqn  # noqa: E402

import torchrl_dqbs  # noqa: E402
from torchrl_dqbs.schedule import dqbs_iteration  # noqa: E402
from torchrl_dqbs.train.build import (  # noqa: E402
    make_actor,
    make_buffer,
    make_collector,
    make_env,
    make_learner,
    make_policy,
    stored_keys,
)
from torchrl_dqbs.train.loop import evaluate, train  # noqa: E402

TARGETS = {"dqn": 0.75, "dqbs": 0.57}
TARGET_ITERATION = 1.15


# -- target 1 -------------------------------------------------------------------


def trainer_config(algo: str, episodes: int, seed: int, extra=()):
    overrides = [
        "env=cartpole",
        f"algo={algo}",
        f"episodes={episodes}",
        f"seed={seed}",
        "progress=false",
        f"eval.interval={episodes}",
        "eval.episodes=1",
        *extra,
    ]
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides)


def run_trainer(algo: str, episodes: int, seed: int, workdir: Path) -> dict:
    cfg = trainer_config(algo, episodes, seed)
    run_dir = Path(tempfile.mkdtemp(prefix=f"{algo}-", dir=workdir))
    train(cfg, run_dir)
    with open(run_dir / "eval.csv", newline="") as file:
        last = list(csv.DictReader(file))[-1]
    frames, seconds = int(last["frames"]), float(last["wall_s"])
    return {"frames": frames, "seconds": seconds, "fps": frames / seconds}


# -- target 2 -------------------------------------------------------------------


def cartpole_like(n: int, generator: torch.Generator) -> TensorDict:
    """``n`` transitions with the collector's keys, in episodes of 10-200 steps."""
    lengths, total = [], 0
    while total < n:
        length = int(torch.randint(10, 201, (1,), generator=generator))
        lengths.append(length)
        total += length
    lengths_t = torch.tensor(lengths)
    ends = lengths_t.cumsum(0) - 1
    done = torch.zeros(total, 1, dtype=torch.bool)
    done[ends] = True
    truncated = torch.zeros(total, 1, dtype=torch.bool)
    truncated[ends[lengths_t == 200]] = True
    traj = torch.repeat_interleave(torch.arange(len(lengths)), lengths_t)
    obs = torch.randn(total + 1, 4, generator=generator)
    action = torch.nn.functional.one_hot(torch.randint(2, (total,), generator=generator), 2)
    action_value = torch.randn(total, 2, generator=generator)
    false = torch.zeros(total, 1, dtype=torch.bool)
    td = TensorDict(
        {
            "observation": obs[:-1],
            "action": action.to(torch.int64),
            "action_value": action_value,
            "chosen_action_value": (action_value * action).sum(-1, keepdim=True),
            "collector": {"traj_ids": traj},
            "done": false,
            "terminated": false.clone(),
            "truncated": false.clone(),
            "next": {
                "observation": obs[1:],
                "reward": torch.ones(total, 1),
                "done": done,
                "terminated": done & ~truncated,
                "truncated": truncated,
            },
        },
        batch_size=[total],
    )
    return td[:n]


def trainer_parts(algo: str, seed: int, extra=()):
    """The trainer's parts for ``algo`` (and ``extra`` overrides), built by its make_* functions."""
    cfg = trainer_config(algo, 1, seed, extra)
    torch.manual_seed(seed)
    env, _ = make_env(cfg.env, cfg.seed, cfg.device)
    actor = make_actor(env, cfg.network.num_cells)
    bellman, sarsa, _, step = make_learner(cfg, actor, env.action_spec)
    rb = make_buffer(cfg, [seed])
    return cfg, env, actor, rb, bellman, sarsa, step


def iteration_setup(algo: str, seed: int, data: TensorDict):
    """The trainer's parts for ``algo``, buffer filled with ``data``."""
    cfg, _, _, rb, bellman, sarsa, step = trainer_parts(algo, seed)
    rb.extend(data)
    return cfg, rb, bellman, sarsa, step


def bench_iteration(seed: int, repeats: int, warmup: int, k: int = 3, rows: int = 21) -> dict:
    # the trainer pairs DQNLoss with a HardUpdate; here no target copy is timed
    warnings.filterwarnings("ignore", message="No target network updater")
    data = cartpole_like(20_000, torch.Generator().manual_seed(seed))
    _, rb_c, bell_c, sarsa_c, opt_c = iteration_setup("dqbs", seed, data)
    _, rb_d, bell_d, sarsa_d, opt_d = iteration_setup("dqn", seed, data)

    def chain():
        dqbs_iteration(rb_c, "dqbs", k, k * rows, bell_c, sarsa_c, opt_c)

    def singles():
        for _ in range(k):
            dqbs_iteration(rb_d, "dqn", 1, rows, bell_d, sarsa_d, opt_d)

    ops = {"dqbs": chain, "dqn": singles}
    for _ in range(warmup):
        for op in ops.values():
            op()
    times = {name: [] for name in ops}
    clock = time.perf_counter
    gc.disable()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        for r in range(repeats):
            for name in list(ops) if r % 2 == 0 else list(ops)[::-1]:
                start = clock()
                ops[name]()
                times[name].append(clock() - start)
    finally:
        gc.enable()
    cpu_share = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    med = {name: statistics.median(t) for name, t in times.items()}
    return {
        "dqbs_s": med["dqbs"],
        "dqn_s": med["dqn"],
        "ratio": med["dqbs"] / med["dqn"],
        "cpu_share": cpu_share,
    }


# -- where a frame's time goes ---------------------------------------------------------


def frame_breakdown(algo: str, seed: int, frames: int, warmup: int = 2_000, extra=()) -> dict:
    """Median us per steady-state frame of the trainer's loop, phase by phase.

    The parts are the trainer's own (make_env / make_actor / make_learner /
    make_buffer / make_collector / stored_keys); the buffer is first filled with
    ``warmup`` frames of the untrained policy.
    """
    warnings.filterwarnings("ignore", message="No target network updater")
    cfg, env, actor, rb, bellman, sarsa, step = trainer_parts(algo, seed, extra)
    keys = stored_keys(bellman, sarsa)
    collector = make_collector(env, make_policy(actor, 0.1)[0])
    batches = iter(collector)
    for _ in range(warmup):
        rb.extend(next(batches).select(*keys))
    phases = {"collector": [], "extend": [], "iteration": []}
    clock = time.perf_counter
    for _ in range(frames):
        t0 = clock()
        data = next(batches)
        t1 = clock()
        rb.extend(data.select(*keys))
        t2 = clock()
        dqbs_iteration(rb, algo, cfg.backward_steps, cfg.batch_size, bellman, sarsa, step)
        t3 = clock()
        for name, seconds in zip(phases, (t1 - t0, t2 - t1, t3 - t2)):
            phases[name].append(seconds)
    collector.shutdown()
    return {name: 1e6 * statistics.median(t) for name, t in phases.items()}


def eager_step_floor(rows: tuple[int, ...], repeats: int, warmup: int = 30) -> dict[int, float]:
    """Median us of the minimal loop's gradient step alone (MLP 64-64), per row count, interleaved."""
    torch.manual_seed(0)
    q, target = minimal_dqn.QNetwork(4, 2), minimal_dqn.QNetwork(4, 2)
    optimizer = torch.optim.Adam(q.parameters(), lr=minimal_dqn.LR)

    def step(n: int) -> None:
        obs, next_obs = torch.randn(n, 4), torch.randn(n, 4)
        action, reward, terminated = torch.randint(2, (n,)), torch.ones(n), torch.zeros(n)
        start = time.perf_counter()
        with torch.no_grad():
            td_target = reward + minimal_dqn.GAMMA * target(next_obs).max(1).values * (
                1 - terminated
            )
        loss = nn.functional.mse_loss(q(obs).gather(1, action.unsqueeze(1)).squeeze(1), td_target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return time.perf_counter() - start

    for _ in range(warmup):
        for n in rows:
            step(n)
    times = {n: [] for n in rows}
    for _ in range(repeats):
        for n in rows:
            times[n].append(step(n))
    return {n: 1e6 * statistics.median(t) for n, t in times.items()}


# -- the collector step -------------------------------------------------------------------


COLLECTOR_CONTENDERS = {  # name: (env device, fused policy, the collector clones each step)
    "trainer": (None, True, False),
    "modules policy": (None, False, False),
    "device='cpu'": ("cpu", True, False),
    "clone per step": (None, True, True),
}


def bench_collector_step(seed: int, steps: int) -> dict:
    """us per collector step: the trainer's (a device-less CPU env, the fused
    epsilon-greedy policy, ``return_same_td``) against TorchRL's
    ``TensorDictSequential(actor, EGreedyModule)`` policy, the env wrapped with
    ``device="cpu"``, and the collector's default clone of every step.

    The same network and episode seeds; the collectors alternate step by step;
    median per contender.
    """
    cfg = trainer_config("dqn", 1, seed)
    collectors = {}
    for name, (device, fused, clone) in COLLECTOR_CONTENDERS.items():
        torch.manual_seed(seed)
        env, _ = make_env(cfg.env, cfg.seed, cfg.device)
        if device is not None:  # the same gym env, wrapped as make_env did before
            env = GymWrapper(env._env, device=device)
        actor = make_actor(env, cfg.network.num_cells)
        collectors[name] = make_collector(env, make_policy(actor, 0.1, fused)[0])
        collectors[name].return_same_td = not clone  # read at every step
    batches = {name: iter(c) for name, c in collectors.items()}
    times = {name: [] for name in collectors}
    for _ in range(steps):
        for name, it in batches.items():
            start = time.perf_counter()
            next(it)
            times[name].append(time.perf_counter() - start)
    for c in collectors.values():
        c.shutdown()
    return {name: 1e6 * statistics.median(t) for name, t in times.items()}


def collector_step_parts(seed: int, steps: int) -> dict:
    """Where a collector step's time goes: us per step (median, the four interleaved) of

    - ``collector``: one step of the trainer's collector;
    - ``policy``: the trainer's policy (``make_policy``) called on the step's TensorDict;
    - ``env``: ``env.step_and_maybe_reset`` of the trainer's ``GymWrapper`` env, the
      action set;
    - ``raw``: what the minimal loop pays for the same: the network's forward, the
      greedy action and one step of a raw gymnasium env.

    ``collector - policy - env`` is the collector's own bookkeeping.
    """
    cfg = trainer_config("dqn", 1, seed)
    torch.manual_seed(seed)
    envs = [make_env(cfg.env, cfg.seed, cfg.device)[0] for _ in range(2)]
    actor = make_actor(envs[0], cfg.network.num_cells)
    policy = make_policy(actor, 0.1)[0]
    net = actor[0].module
    collector = make_collector(envs[0], policy)
    batches = iter(collector)
    env = envs[1]
    td = env.reset()
    raw = gym.make(cfg.env.id)
    observation, _ = raw.reset(seed=seed)
    times = {"collector": [], "policy": [], "env": [], "raw": []}
    clock = time.perf_counter
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        for _ in range(steps):
            t0 = clock()
            next(batches)
            t1 = clock()
            policy(td)
            t2 = clock()
            _, td = env.step_and_maybe_reset(td)
            t3 = clock()
            action = int(net(torch.as_tensor(observation, dtype=torch.float32)).argmax())
            observation, _, terminated, truncated, _ = raw.step(action)
            if terminated or truncated:
                observation, _ = raw.reset()
            t4 = clock()
            for name, seconds in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                times[name].append(seconds)
    collector.shutdown()
    return {name: 1e6 * statistics.median(t) for name, t in times.items()}


def bench_extend(seed: int, steps: int, fill: int = 2_000) -> dict:
    """us per ``rb.extend`` of one collected step: the trainer's buffer (storage device
    "auto", so the device-less data's None on CPU) against the same buffer with its
    storage on "cpu", which casts every row it is given. Alternating, median."""
    cfg, env, actor, _, bellman, sarsa, _ = trainer_parts("dqbs", seed)
    buffers = {
        "trainer": make_buffer(cfg, [seed]),
        "storage on 'cpu'": make_buffer(cfg, [seed]),
    }
    buffers["storage on 'cpu'"].storage.device = torch.device("cpu")  # before its first write
    keys = stored_keys(bellman, sarsa)
    collector = make_collector(env, make_policy(actor, 0.1)[0])
    batches = iter(collector)
    steps_data = [next(batches).select(*keys).clone() for _ in range(fill + steps)]
    collector.shutdown()
    times = {name: [] for name in buffers}
    for i, data in enumerate(steps_data):
        for name, rb in buffers.items():
            start = time.perf_counter()
            rb.extend(data)
            if i >= fill:
                times[name].append(time.perf_counter() - start)
    return {name: 1e6 * statistics.median(t) for name, t in times.items()}


# -- evaluation ----------------------------------------------------------------------


def bench_evaluation(seed: int, rounds: int, episodes: int = 5) -> dict:
    """us per greedy step: the trainer's ``evaluate`` against TorchRL's rollout of the actor.

    Both play the same ``episodes`` episodes of one untrained actor (same returns, see
    tests/test_trainer.py); interleaved ``rounds`` times, median per contender. On
    MountainCar-v0, whose untrained greedy episodes last the full 200 steps, as a
    trained CartPole-v0 policy's do (an untrained CartPole one falls in ~10 steps, and
    the per-episode reset would dominate).
    """
    cfg = trainer_config("dqn", 1, seed, extra=("env=mountaincar",))
    torch.manual_seed(seed)
    env, seeded = make_env(cfg.env, cfg.seed, cfg.device)
    actor = make_actor(env, cfg.network.num_cells)
    net = actor[0].module

    def rollout() -> int:
        seeded.episode = 0
        steps = 0
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(episodes):
                steps += env.rollout(100_000, actor, break_when_any_done=True).numel()
        return steps

    def direct() -> int:
        evaluate(env, seeded, net, episodes, cfg.eval.gamma, first_episode=0)
        return rollout_steps  # the same episodes

    rollout_steps = rollout()
    times = {"rollout": [], "evaluate": []}
    for _ in range(rounds):
        for name, fn in (("rollout", rollout), ("evaluate", direct)):
            start = time.perf_counter()
            steps = fn()
            times[name].append((time.perf_counter() - start) / steps)
    med = {name: 1e6 * statistics.median(t) for name, t in times.items()}
    return {**med, "steps": rollout_steps, "ratio": med["rollout"] / med["evaluate"]}


# -- report -----------------------------------------------------------------------


def commit() -> str:
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def mark(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=2, help="interleaved rounds of a, b, c")
    parser.add_argument("--seed", type=int, default=227)
    parser.add_argument(
        "--iter-repeats", type=int, default=400, help="timed calls per contender for target 2"
    )
    parser.add_argument("--iter-warmup", type=int, default=30)
    parser.add_argument("--eval-rounds", type=int, default=10)
    parser.add_argument(
        "--breakdown-frames",
        type=int,
        default=1_000,
        help="timed frames per algo for the per-phase breakdown",
    )
    args = parser.parse_args()

    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    print(
        f"# Trainer throughput benchmark  ({datetime.datetime.now().isoformat(timespec='seconds')})"
    )
    print(
        f"machine: {platform.platform()} | {platform.processor() or platform.machine()} | "
        f"os.cpu_count()={os.cpu_count()} | torch threads={torch.get_num_threads()} | "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}"
    )
    print(
        f"python {platform.python_version()} | torch {torch.__version__} | "
        f"torchrl {torchrl.__version__} | commit {commit()} | "
        f"torchrl_dqbs from {Path(torchrl_dqbs.__file__).parent}"
    )
    print(
        f"CartPole-v0, {args.episodes} episodes, seed {args.seed}, {args.repeats} interleaved "
        f"rounds (a, b, c); median frames/s. Trainer: eval.interval={args.episodes}, "
        "eval.episodes=1 (one greedy episode at the end, inside wall_s), progress=false; "
        "fps = frames / wall_s from eval.csv.\n"
    )

    contenders = {
        "minimal": lambda wd: minimal_dqn.run(args.episodes, args.seed),
        "dqn": lambda wd: run_trainer("dqn", args.episodes, args.seed, wd),
        "dqbs": lambda wd: run_trainer("dqbs", args.episodes, args.seed, wd),
    }
    results = {name: [] for name in contenders}
    with tempfile.TemporaryDirectory(prefix="bench_train-") as workdir:
        for r in range(args.repeats):
            for name, fn in contenders.items():
                gc.collect()
                wall0, cpu0 = time.perf_counter(), time.process_time()
                out = fn(Path(workdir))
                # CPU share of the whole call (setup included): well under 1 = the
                # process waited for a core, i.e. the machine was contended
                out["cpu_share"] = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
                results[name].append(out)
                print(
                    f"  round {r + 1} {name:<8} {out['frames']:>6} frames {out['seconds']:7.2f}s "
                    f"{out['fps']:7.0f} frames/s  cpu share {out['cpu_share']:.2f}",
                    file=sys.stderr,
                    flush=True,
                )

    fps = {name: statistics.median(o["fps"] for o in outs) for name, outs in results.items()}
    frames = {name: statistics.median(o["frames"] for o in outs) for name, outs in results.items()}
    secs = {name: statistics.median(o["seconds"] for o in outs) for name, outs in results.items()}
    share = {name: min(o["cpu_share"] for o in outs) for name, outs in results.items()}

    print("  timing target 2 ...", file=sys.stderr, flush=True)
    it = bench_iteration(args.seed, args.iter_repeats, args.iter_warmup)

    print("  timing the phases of a frame ...", file=sys.stderr, flush=True)
    breakdown = {
        name: frame_breakdown(name, args.seed, args.breakdown_frames) for name in ("dqn", "dqbs")
    }
    floor = eager_step_floor((64, 21), args.iter_repeats)
    evaluation = bench_evaluation(args.seed, args.eval_rounds)
    collector_step = bench_collector_step(args.seed, args.breakdown_frames)
    extend = bench_extend(args.seed, args.breakdown_frames)
    parts = collector_step_parts(args.seed, args.breakdown_frames)

    sys.stdout.flush()
    labels = {
        "minimal": "(a) minimal eager DQN (`benchmarks/minimal_dqn.py`)",
        "dqn": "(b) `train.py env=cartpole algo=dqn`",
        "dqbs": "(c) `train.py env=cartpole algo=dqbs` (k=3)",
    }
    print("| contender | frames | wall (s) | frames/s | vs (a) | target | | min CPU share |")
    print("|---|---:|---:|---:|---:|---:|---|---:|")
    for name, label in labels.items():
        ratio = fps[name] / fps["minimal"]
        if name in TARGETS:
            target, result = f">= {TARGETS[name]:.2f}x", mark(ratio >= TARGETS[name])
        else:
            target, result = "", ""
        print(
            f"| {label} | {frames[name]:,.0f} | {secs[name]:.2f} | {fps[name]:,.0f} | "
            f"{ratio:.2f}x | {target} | {result} | {share[name]:.2f} |"
        )
    print(
        "\n(medians over rounds; min CPU share = least process CPU time / wall time of a "
        "contender's calls: well under 1.00 means another process held the core)\n"
    )
    print(
        f"| one iteration, 63 rows ({args.iter_repeats} interleaved calls, CPU share "
        f"{it['cpu_share']:.2f}) | median time (us) | ratio | target | |"
    )
    print("|---|---:|---:|---:|---|")
    print(
        f"| `dqbs_iteration` algo=dqbs, k=3 x 21 rows | {it['dqbs_s'] * 1e6:,.0f} | "
        f"{it['ratio']:.2f}x | <= {TARGET_ITERATION:.2f}x | {mark(it['ratio'] <= TARGET_ITERATION)} |"
    )
    print(f"| 3 x `dqbs_iteration` algo=dqn, 21 rows | {it['dqn_s'] * 1e6:,.0f} | 1.00x | | |")

    print(
        "\n| where a frame's time goes, us (median of "
        f"{args.breakdown_frames} steady-state frames) | collector | rb.extend | "
        "dqbs_iteration | sum | minimal loop frame (1e6 / fps of (a)) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name in ("dqn", "dqbs"):
        b = breakdown[name]
        print(
            f"| algo={name} | {b['collector']:,.0f} | {b['extend']:,.0f} | {b['iteration']:,.0f} | "
            f"{sum(b.values()):,.0f} | {1e6 / fps['minimal']:,.0f} |"
        )
    print(
        f"\nthe eager floor: the minimal loop's gradient step alone (forward, MSE, backward, Adam) "
        f"takes {floor[64]:,.0f} us for 64 rows and {floor[21]:,.0f} us for 21 rows; a DQBS "
        f"frame (k=3) needs three of the latter, {3 * floor[21]:,.0f} us = "
        f"{3 * floor[21] * fps['minimal'] / 1e6:.2f} minimal-loop frames before any env step."
    )

    print(
        f"\nevaluation (MountainCar-v0 greedy episodes, {evaluation['steps']} steps per round, "
        f"{args.eval_rounds} interleaved rounds): TorchRL's env.rollout of the actor "
        f"{evaluation['rollout']:,.0f} us per step, the trainer's evaluate() "
        f"{evaluation['evaluate']:,.0f} us per step ({evaluation['ratio']:.1f}x faster, "
        "same returns); the paper's protocol plays 5 greedy episodes every 5 training episodes."
    )

    ours = collector_step["trainer"]
    others = ", ".join(
        f"{name} {t:,.0f} us ({t / ours:.2f}x)"
        for name, t in collector_step.items()
        if name != "trainer"
    )
    print(
        f"\ncollector step ({args.breakdown_frames} alternating steps, median): the trainer's "
        f"(device-less CPU env, fused epsilon-greedy policy, no clone) {ours:,.0f} us; {others}."
    )
    print(
        f"\nwhere a collector step goes ({args.breakdown_frames} interleaved steps, median us): "
        f"the trainer's collector step {parts['collector']:,.0f} = its policy on a TensorDict "
        f"{parts['policy']:,.0f} + the GymWrapper env's step_and_maybe_reset {parts['env']:,.0f} "
        f"+ the collector's own bookkeeping {parts['collector'] - parts['policy'] - parts['env']:,.0f}; "
        f"the minimal loop's forward, greedy action and raw gymnasium step: {parts['raw']:,.0f}."
    )
    ours = extend["trainer"]
    others = ", ".join(
        f"{name} {t:,.0f} us ({t / ours:.2f}x)" for name, t in extend.items() if name != "trainer"
    )
    print(
        f"\nrb.extend of one step ({args.breakdown_frames} alternating, median): the trainer's "
        f"(storage device 'auto') {ours:,.0f} us; {others}."
    )

    print("\ntargets:")
    for name in ("dqn", "dqbs"):
        ratio = fps[name] / fps["minimal"]
        print(
            f"  [{mark(ratio >= TARGETS[name])}] algo={name}: {fps[name]:.0f} / {fps['minimal']:.0f} "
            f"frames/s = {ratio:.2f}x of the minimal loop (target >= {TARGETS[name]:.2f}x)"
        )
    print(
        f"  [{mark(it['ratio'] <= TARGET_ITERATION)}] DQBS iteration k=3: {it['ratio']:.2f}x of 3 "
        f"DQN steps of 21 rows (target <= {TARGET_ITERATION:.2f}x)"
    )


if __name__ == "__main__":
    main()
