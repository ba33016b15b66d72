"""A lanes buffer's priority update: LaneSampler's one pass over all lanes against lane by lane.

After every gradient step of a prioritized lanes job, ``rb.update_priority`` hands the step's
rows (``[lanes, rows]``) to the buffer's ``LaneSampler``. With alike
``PrioritizedBackwardSampler`` lanes it forms every lane's Algorithm 4 sums in one pass (one
walk back over the joint storage, one sum) and sets each lane's deltas and priorities in its
own sampler; lane by lane is each lane sampler's own ``update_priority`` on its column, which is
what LaneSampler did before the one pass, and what it still does for other samplers.

For N lanes, a ``[time, lanes]`` ``LazyTensorStorage`` of ``--capacity`` steps a lane holds
``--fill`` steps of CartPole-like episodes; the rows are one gradient step's, as the trainer
updates them: the first step of a chain sample of ``--k`` steps of ``--rows`` rows a lane (the
trainer's 3 x 21), the priorities squared TD errors from a fixed pool. Contenders are interleaved call by call; the median per-call time is reported, in
microseconds. Each path also updates a buffer of its own with the same calls: "same trees"
says whether every lane's sum and min trees then agree at every position.

    OMP_NUM_THREADS=1 python benchmarks/bench_lane_priorities.py [--lanes 4 16 32] [--k 3 1]
        [--repeats 2000]
"""

from __future__ import annotations

import argparse
import logging
import platform
import sys
import time
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # measure the tree this file sits in
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_samplers import cartpole_like, interleaved  # noqa: E402
from bench_train import commit  # noqa: E402

from torchrl_dqbs.samplers import LaneSampler, PrioritizedBackwardSampler  # noqa: E402
from torchrl_dqbs.samplers._chains import _positions  # noqa: E402


def make_buffer(lanes: int, k: int, capacity: int, fill: int) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity * lanes, ndim=2),
        sampler=LaneSampler(
            [
                PrioritizedBackwardSampler(capacity, 0.5, 0.4, backward_steps=k)
                for _ in range(lanes)
            ],
            [torch.Generator().manual_seed(lane) for lane in range(lanes)],
        ),
        dim_extend=0,
    )
    data = torch.stack(
        [cartpole_like(fill, torch.Generator().manual_seed(100 + lane)) for lane in range(lanes)],
        dim=1,
    )
    rb.extend(data)
    return rb


def one_pass(rb, index, pool):
    state = {"i": 0}

    def op():
        rb.update_priority(index, pool[state["i"] % len(pool)])
        state["i"] += 1

    return op


def lane_by_lane(rb, index, pool):
    """Each lane's sampler on its own column (LaneSampler's view of it: private, no public one)."""
    sampler = rb.sampler
    time_, lane = _positions(index, 2)
    mine = [lane == i for i in range(sampler.lanes)]
    state = {"i": 0}

    def op():
        priority = pool[state["i"] % len(pool)]
        views = sampler._lane_views(rb.storage)
        for lane_sampler, view, rows in zip(sampler.samplers, views, mine):
            lane_sampler.update_priority(time_[rows], priority[rows], storage=view)
        state["i"] += 1

    return op


def trees(rb, capacity: int) -> list[torch.Tensor]:
    positions = torch.arange(capacity)
    return [
        torch.stack(
            [torch.as_tensor(s._sum_tree[positions]), torch.as_tensor(s._min_tree[positions])]
        )
        for s in rb.sampler.samplers
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, nargs="+", default=[4, 16, 32])
    parser.add_argument("--k", type=int, nargs="+", default=[3, 1], help="backward_steps")
    parser.add_argument("--rows", type=int, default=21, help="rows per chain step and lane")
    parser.add_argument("--capacity", type=int, default=100_000, help="steps a lane holds")
    parser.add_argument("--fill", type=int, default=4000, help="steps a lane has stored")
    parser.add_argument("--repeats", type=int, default=2000, help="timed calls per contender")
    parser.add_argument("--warmup", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    print(
        f"# lanes priority update ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
        f"torch {torch.__version__} | commit {commit()} | 1 thread | {args.repeats} calls, "
        f"interleaved; {args.rows} rows a chain step and lane, {args.fill} steps stored a lane"
    )
    print(
        "\n| backward_steps | lanes | one pass (us) | lane by lane (us) | lane by lane / one pass "
        "| same trees |\n|---:|---:|---:|---:|---:|---|"
    )
    for k in args.k:
        for lanes in args.lanes:
            joint, per_lane = (make_buffer(lanes, k, args.capacity, args.fill) for _ in range(2))
            chain = joint.sample(lanes * k * args.rows).reshape(lanes, k, args.rows)
            index = chain[:, 0]["index"].reshape(-1, 2)  # one step's [lanes, rows]
            pool = torch.rand(64, len(index), generator=torch.Generator().manual_seed(k * lanes))
            medians = interleaved(
                {
                    "one pass": one_pass(joint, index, pool),
                    "lane by lane": lane_by_lane(per_lane, index, pool),
                },
                args.repeats,
                args.warmup,
            )
            same = all(
                torch.equal(a, b)
                for a, b in zip(trees(joint, args.capacity), trees(per_lane, args.capacity))
            )
            a, b = 1e6 * medians["one pass"], 1e6 * medians["lane by lane"]
            print(
                f"| {k} | {lanes} | {a:,.0f} | {b:,.0f} | {b / a:.2f}x | {'yes' if same else 'NO'} |",
                flush=True,
            )
    print("\nratio: lane by lane's time / one pass's (above 1: the one pass is faster)")


if __name__ == "__main__":
    main()
