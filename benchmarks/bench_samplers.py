"""Sampling cost of DQBS backward chains against TorchRL's stock samplers.

Measures ``rb.sample()`` end to end (``TensorDictReplayBuffer`` over
``LazyTensorStorage``) for buffers of growing size, filled to capacity and
wrapped once (the write seam sits mid-buffer) with CartPole-like transitions in
episodes of 10-200 steps:

1. ``BackwardSampler(backward_steps=k)``: one chain of ``k`` steps of ``batch``
   rows, vs ``RandomSampler`` drawing the same ``k * batch`` rows;
2. ``PrioritizedBackwardSampler(size, 0.5, 0.4, backward_steps=k)`` vs
   ``PrioritizedSampler(size, 0.5, 0.4)``, the same rows, once for
   ``rb.sample()`` alone and once for sample + ``rb.update_tensordict_priority``
   (DQBS updates priorities after every step).

Contenders are interleaved call by call (ABAB...) so drift of a shared machine
hits all of them; the median per-call time is reported, in microseconds.

    OMP_NUM_THREADS=1 python benchmarks/bench_samplers.py \
        [--sizes 1e3 1e4 1e5 1e6] [--repeats N] [--k 3] [--batch 64]
"""

from __future__ import annotations

import argparse
import datetime
import gc
import logging
import os
import platform
import statistics
import sys
import time

import torch
import torchrl
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    PrioritizedSampler,
    RandomSampler,
    TensorDictReplayBuffer,
)

from torchrl_dqbs.samplers import BackwardSampler, PrioritizedBackwardSampler

ALPHA, BETA = 0.5, 0.4


def cartpole_like(n: int, generator: torch.Generator) -> TensorDict:
    """``n`` transitions in episodes of random lengths 10-200, done at each end."""
    lengths = []
    total = 0
    while total < n:
        length = int(torch.randint(10, 201, (1,), generator=generator))
        lengths.append(length)
        total += length
    ends = torch.tensor(lengths).cumsum(0) - 1
    done = torch.zeros(total, 1, dtype=torch.bool)
    done[ends] = True
    done = done[:n]
    obs = torch.randn(n + 1, 4, generator=generator)
    action = torch.nn.functional.one_hot(torch.randint(2, (n,), generator=generator), 2).to(
        torch.int64
    )
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": action,
            "next": {
                "observation": obs[1:],
                "reward": torch.ones(n, 1),
                "done": done,
                "terminated": done.clone(),
            },
        },
        batch_size=[n],
    )


def make_buffer(size: int, sampler, rows: int, data: TensorDict, seed: int):
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=sampler,
        batch_size=rows,
        generator=torch.Generator().manual_seed(seed),
    )
    # Fill to capacity, then wrap half-way round: the write seam is mid-buffer.
    rb.extend(data[:size])
    rb.extend(data[size:])
    assert len(rb) == size
    return rb


def sample_op(rb):
    return lambda: rb.sample()


def sample_update_op(rb, rows: int, seed: int):
    pool = torch.rand(64, rows, generator=torch.Generator().manual_seed(seed))
    state = {"i": 0}

    def op():
        sample = rb.sample()
        sample["td_error"] = pool[state["i"] % 64]
        state["i"] += 1
        rb.update_tensordict_priority(sample)

    return op


def interleaved(ops: dict, repeats: int, warmup: int) -> dict:
    """Median seconds per call of each op, calling them in turn (ABAB...)."""
    names = list(ops)
    for _ in range(warmup):
        for name in names:
            ops[name]()
    times = {name: [] for name in names}
    clock = time.perf_counter
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for r in range(repeats):
            # Alternate the order too, so neither contender always goes first.
            order = names if r % 2 == 0 else names[::-1]
            for name in order:
                op = ops[name]
                start = clock()
                op()
                times[name].append(clock() - start)
    finally:
        if gc_was_enabled:
            gc.enable()
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", type=float, default=[1e3, 1e4, 1e5, 1e6])
    parser.add_argument("--repeats", type=int, default=1000, help="timed calls per contender")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--k", type=int, default=3, help="backward_steps")
    parser.add_argument("--batch", type=int, default=64, help="rows per chain step (b)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # no storage-init chatter
    sizes = [int(s) for s in args.sizes]
    k, b = args.k, args.batch
    rows = k * b

    print(f"# DQBS sampler benchmark  ({datetime.datetime.now().isoformat(timespec='seconds')})")
    print(
        f"machine: {platform.platform()} | {platform.processor() or platform.machine()} | "
        f"os.cpu_count()={os.cpu_count()} | torch threads={torch.get_num_threads()}"
    )
    print(
        f"python {platform.python_version()} | torch {torch.__version__} | "
        f"torchrl {torchrl.__version__}"
    )
    print(
        f"chain: k={k} steps x b={b} rows = {rows} rows per sample; stock samplers draw {rows} rows. "
        f"repeats={args.repeats} (interleaved), warmup={args.warmup}; median us per call."
    )
    print(
        "buffers: LazyTensorStorage filled to capacity + wrapped by half (write seam mid-buffer), "
        "CartPole-like transitions, episodes of 10-200 steps.\n"
    )

    results = {}
    for size in sizes:
        t0 = time.perf_counter()
        data = cartpole_like(size + size // 2, torch.Generator().manual_seed(args.seed + size))
        uniform = {
            "ours": make_buffer(size, BackwardSampler(backward_steps=k), rows, data, args.seed + 1),
            "stock": make_buffer(size, RandomSampler(), rows, data, args.seed + 2),
        }
        u = interleaved(
            {name: sample_op(rb) for name, rb in uniform.items()}, args.repeats, args.warmup
        )
        del uniform
        prio = {
            "ours": make_buffer(
                size,
                PrioritizedBackwardSampler(size, ALPHA, BETA, backward_steps=k),
                rows,
                data,
                args.seed + 3,
            ),
            "stock": make_buffer(
                size, PrioritizedSampler(size, ALPHA, BETA), rows, data, args.seed + 4
            ),
        }
        ops = {}
        for name, rb in prio.items():
            ops[f"{name}_s"] = sample_op(rb)
            ops[f"{name}_su"] = sample_update_op(rb, rows, args.seed + 5)
        p = interleaved(ops, args.repeats, args.warmup)
        del prio, data
        gc.collect()
        results[size] = {
            "u_ours": u["ours"],
            "u_stock": u["stock"],
            "p_ours": p["ours_s"],
            "p_stock": p["stock_s"],
            "pu_ours": p["ours_su"],
            "pu_stock": p["stock_su"],
        }
        print(
            f"  size {size:>9,}: done in {time.perf_counter() - t0:.1f}s",
            file=sys.stderr,
            flush=True,
        )

    sys.stdout.flush()
    us = 1e6
    header = (
        "| buffer size | Backward (us) | Random (us) | ratio | "
        "PrioBackward (us) | Prioritized (us) | ratio | "
        "PrioBackward +update (us) | Prioritized +update (us) | ratio |"
    )
    print(header)
    print("|" + "|".join(["---:"] * 10) + "|")
    for size, r in results.items():
        cells = [f"{size:,}"]
        for ours, stock in (("u_ours", "u_stock"), ("p_ours", "p_stock"), ("pu_ours", "pu_stock")):
            cells += [f"{r[ours] * us:.0f}", f"{r[stock] * us:.0f}", f"{r[ours] / r[stock]:.2f}x"]
        print("| " + " | ".join(cells) + " |")

    lo, hi = min(results), max(results)
    print()
    labels = {
        "u_ours": "BackwardSampler",
        "u_stock": "RandomSampler",
        "p_ours": "PrioritizedBackwardSampler",
        "p_stock": "PrioritizedSampler",
        "pu_ours": "PrioritizedBackwardSampler +update",
        "pu_stock": "PrioritizedSampler +update",
    }
    growth = {key: results[hi][key] / results[lo][key] for key in labels}
    print(f"flatness, median time at {hi:,} / at {lo:,}:")
    for key, label in labels.items():
        print(f"  {label:<36} {growth[key]:.2f}x")

    print("\ntargets:")
    worst_ratio = max(r["u_ours"] / r["u_stock"] for r in results.values())
    ok = worst_ratio <= 2.0
    print(
        f"  [{'PASS' if ok else 'MISS'}] uniform chain <= 2x RandomSampler for the same rows "
        f"(worst {worst_ratio:.2f}x)"
    )
    # "Flat": growing no more than the stock uniform sampler does, with 25% slack for noise.
    flat_limit = max(1.25, 1.25 * growth["u_stock"])
    ok = growth["u_ours"] <= flat_limit
    print(
        f"  [{'PASS' if ok else 'MISS'}] uniform chain flat in buffer size "
        f"({growth['u_ours']:.2f}x from {lo:,} to {hi:,}; RandomSampler {growth['u_stock']:.2f}x; "
        f"limit {flat_limit:.2f}x)"
    )
    for ours, stock, what in (
        ("p_ours", "p_stock", "sample"),
        ("pu_ours", "pu_stock", "sample+update"),
    ):
        ok = growth[ours] <= 1.25 * growth[stock]
        print(
            f"  [{'PASS' if ok else 'MISS'}] prioritized chain ({what}) grows no faster than "
            f"PrioritizedSampler ({growth[ours]:.2f}x vs {growth[stock]:.2f}x, 25% slack)"
        )


if __name__ == "__main__":
    main()
