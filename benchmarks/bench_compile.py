"""What ``torch.compile`` buys the trainer's gradient step on CPU (the speed issue's target 4).

In ONE process, on the trainer's own parts (make_env / make_actor / make_learner /
make_buffer, CartPole-v0, MLP 64-64, fused Adam) and one batch of 21 rows drawn
from a buffer of CartPole-like transitions, median us per gradient step of:

(a) the trainer's eager step (``FusedSteps``, the default ``fused=true``: the
    written-out backward pass and fused Adam's kernel called directly);
(a2) the same ``FusedSteps`` through autograd's ``backward`` and ``optimizer.step()``
    (its path for other networks and losses): what the written-out pass buys;
(b) (a2) under ``torch.compile`` (default inductor backend: forward, loss,
    backward and the Adam step traced through the TensorDict reads; dynamo cannot
    trace (a)'s direct call of the fused Adam kernel);
(c) the same Bellman step written on plain tensors (no TensorDict reads, no
    priority write), eager: what the TensorDict plumbing left in (a) costs;
(d) (c) with only the differentiable part compiled: the network's forward and
    the loss as one compiled function, ``backward`` and the fused Adam step eager.

Each compiled contender's first call (the compilation) is timed separately as its
warm-up (with an empty inductor cache); "break-even" is the number of steps after which the warm-up is paid back,
"never" when the compiled step is not faster. A paper run of CartPole-v0 is about
30,000 iterations (90,000 gradient steps for DQBS, k=3).

    OMP_NUM_THREADS=1 python benchmarks/bench_compile.py [--repeats 500]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
# a cold compile: inductor's on-disk cache would hide the warm-up of a fresh machine
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", __import__("tempfile").mkdtemp(prefix="inductor-"))

import argparse  # noqa: E402
import copy  # noqa: E402
import datetime  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
import torchrl  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_train import cartpole_like, commit, iteration_setup  # noqa: E402

from torchrl.objectives.utils import distance_loss  # noqa: E402


def warm_up(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--seed", type=int, default=227)
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    print(f"# torch.compile benchmark  ({datetime.datetime.now().isoformat(timespec='seconds')})")
    print(f"machine: {platform.platform()} | os.cpu_count()={os.cpu_count()} | torch threads="
          f"{torch.get_num_threads()} | python {platform.python_version()} | torch "
          f"{torch.__version__} | torchrl {torchrl.__version__} | commit {commit()}\n")

    data = cartpole_like(5_000, torch.Generator().manual_seed(args.seed))
    _, rb, bellman, _, step = iteration_setup("dqbs", args.seed, data)
    batch = rb.sample(63)[:21]
    net, optimizer = step.net, step.optimizer
    through_autograd = copy.copy(step)
    through_autograd.layers = None  # FusedSteps' path for networks it cannot write out

    compiled_step = torch.compile(through_autograd)
    key = ("next", bellman.tensor_keys.reward)

    def loss_of(obs, action, reward, terminated, next_obs):  # the Bellman loss of FusedSteps
        with torch.no_grad():
            next_value = step.target_net(next_obs).max(-1, keepdim=True).values
            target = (reward + bellman.value_estimator.gamma * (~terminated) * next_value).squeeze(-1)
        chosen = (net(obs) * action.to(torch.float)).sum(-1)
        return distance_loss(chosen, target, bellman.loss_function).mean()

    compiled_loss = torch.compile(loss_of)
    tensors = (batch["observation"], batch["action"], batch[key],
               batch["next", "terminated"], batch["next", "observation"])

    def plain_step(loss_fn):
        loss = loss_fn(*tensors)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def partly_compiled():
        plain_step(compiled_loss)

    contenders = {
        "(a) eager FusedSteps (the trainer's default)": (None, lambda: step(bellman, batch)),
        "(a2) FusedSteps through autograd and optimizer.step()": (
            None, lambda: through_autograd(bellman, batch)),
        "(b) torch.compile of (a2)": (lambda: compiled_step(bellman, batch),
                                          lambda: compiled_step(bellman, batch)),
        "(c) the same step on plain tensors, eager": (None, lambda: plain_step(loss_of)),
        "(d) (c) with forward + loss compiled, eager backward and Adam": (partly_compiled,
                                                                           partly_compiled),
    }
    warm = {}
    for name, (first, _) in contenders.items():
        warm[name] = warm_up(first) if first is not None else 0.0
        print(f"  {name}: compiled in {warm[name]:.1f}s", file=sys.stderr, flush=True)
    times = {name: [] for name in contenders}
    for r in range(args.repeats):  # interleaved, so that drift and contention hit all alike
        for name, (_, fn) in contenders.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    rows = {name: (warm[name], 1e6 * statistics.median(t)) for name, t in times.items()}
    eager = rows["(a) eager FusedSteps (the trainer's default)"][1]
    print(f"one Bellman gradient step of 21 rows, median of {args.repeats} interleaved calls each\n")
    print("| contender | warm-up (s) | us per step | vs (a) | break-even (steps) |")
    print("|---|---:|---:|---:|---:|")
    for name, (warm, us) in rows.items():
        gain = eager - us
        even = "" if name.startswith("(a)") else (f"{warm / gain * 1e6:,.0f}" if gain > 0 else "never")
        print(f"| {name} | {warm:.1f} | {us:,.0f} | {us / eager:.2f}x | {even} |")


if __name__ == "__main__":
    main()
