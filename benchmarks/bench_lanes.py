"""What training seeds as lanes of one process would buy: the gradient steps (speed issue, target 3).

Measures one DQBS iteration (a Bellman step, then two SARSA steps, 21 rows each,
MLP 64-64, Adam) for N independent learners, done (a) as N separate eager steps,
as the trainer does per run today, and (b) as one step on the N learners' stacked
parameters: ``torch.func.functional_call`` under ``torch.vmap`` for the forward, one
backward for the sum of the per-lane losses (the lanes share no parameter, so each
gets exactly its own gradient), and one fused Adam over the stacked tensors (Adam is
elementwise, so this is N independent Adams); (c) the same with the N MLPs written
as batched matmuls over stacked weights (``LaneMLP``). Prints time per lane-iteration and
the speed-up; it does not yet include the per-step environment / buffer costs that
lanes would also share.

    python benchmarks/bench_lanes.py [--lanes 1 4 8 16] [--repeats 300]
"""
from __future__ import annotations

import argparse
import copy
import platform
import time

import torch
from torch import nn
from torch.func import functional_call, stack_module_state

torch.set_num_threads(1)
OBS, ACTIONS, ROWS, GAMMA = 4, 2, 21, 0.99


def make_net() -> nn.Module:
    return nn.Sequential(nn.Linear(OBS, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
                         nn.Linear(64, ACTIONS))


def batch(lanes: int) -> dict[str, torch.Tensor]:
    shape = (lanes, ROWS)
    return {
        "obs": torch.randn(*shape, OBS), "next_obs": torch.randn(*shape, OBS),
        "action": torch.randint(ACTIONS, (*shape, 1)), "next_action": torch.randint(ACTIONS, (*shape, 1)),
        "reward": torch.randn(*shape, 1), "not_terminated": (torch.rand(*shape, 1) > 0.05).float(),
    }


def td_loss(q, next_q, data, sarsa):
    chosen = q.gather(-1, data["action"])
    with torch.no_grad():
        bootstrap = next_q.gather(-1, data["next_action"]) if sarsa else next_q.max(-1, keepdim=True).values
        target = data["reward"] + GAMMA * data["not_terminated"] * bootstrap
    return ((chosen - target) ** 2).mean(dim=(-2, -1))


def separate(nets, targets, optimizers, data):
    for lane, (net, target, optimizer) in enumerate(zip(nets, targets, optimizers)):
        lane_data = {k: v[lane] for k, v in data.items()}
        for step in range(3):
            sarsa = step > 0
            with torch.no_grad():
                next_q = (net if sarsa else target)(lane_data["next_obs"])
            loss = td_loss(net(lane_data["obs"]), next_q, lane_data, sarsa)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()


def stacked(base, params, target_params, optimizer, data):
    def q(p, obs):
        return functional_call(base, p, (obs,))

    for step in range(3):
        sarsa = step > 0
        with torch.no_grad():
            next_q = torch.vmap(q)(params if sarsa else target_params, data["next_obs"])
        loss = td_loss(torch.vmap(q)(params, data["obs"]), next_q, data, sarsa).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()


class LaneMLP(nn.Module):
    """N MLPs as one module: batched matmuls over stacked weights ``[N, in, out]``."""

    def __init__(self, nets):
        super().__init__()
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.stack([l[i].weight.detach().t() for l in linears]))
            for i in range(len(linears[0])))
        self.biases = nn.ParameterList(
            nn.Parameter(torch.stack([l[i].bias.detach() for l in linears]).unsqueeze(1))
            for i in range(len(linears[0])))

    def forward(self, x):  # x: [N, rows, in]
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.weights) - 1:
                x = torch.relu(x)
        return x


def lane_mlp(net, target, optimizer, data):
    for step in range(3):
        sarsa = step > 0
        with torch.no_grad():
            next_q = (net if sarsa else target)(data["next_obs"])
        loss = td_loss(net(data["obs"]), next_q, data, sarsa).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()


def timed(fn, repeats):
    for _ in range(20):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, nargs="+", default=[1, 4, 8, 16])
    parser.add_argument("--repeats", type=int, default=300)
    args = parser.parse_args()
    print(f"# lanes benchmark ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
          f"torch {torch.__version__} | 1 thread")
    print("| lanes | separate (us / lane-iteration) | vmap over stacked params (speed-up) | batched matmuls, LaneMLP (speed-up) |")
    print("|---:|---:|---:|---:|")
    for lanes in args.lanes:
        nets = [make_net() for _ in range(lanes)]
        targets = [copy.deepcopy(n) for n in nets]
        optimizers = [torch.optim.Adam(n.parameters(), lr=2e-3, fused=True) for n in nets]
        params, _ = stack_module_state(nets)
        target_params = {k: v.detach().clone() for k, v in params.items()}
        stacked_optimizer = torch.optim.Adam(params.values(), lr=2e-3, fused=True)
        base = copy.deepcopy(nets[0]).to("meta")
        lanes_net = LaneMLP(nets)
        lanes_target = copy.deepcopy(lanes_net)
        lanes_optimizer = torch.optim.Adam(lanes_net.parameters(), lr=2e-3, fused=True)
        data = batch(lanes)
        times = {"separate": [], "vmap": [], "bmm": []}
        for _ in range(3):  # interleaved rounds against drift
            times["separate"].append(timed(lambda: separate(nets, targets, optimizers, data), args.repeats))
            times["vmap"].append(timed(lambda: stacked(base, params, target_params, stacked_optimizer, data), args.repeats))
            times["bmm"].append(timed(lambda: lane_mlp(lanes_net, lanes_target, lanes_optimizer, data), args.repeats))
        a, b, c = (sorted(v)[1] / lanes * 1e6 for v in times.values())
        print(f"| {lanes} | {a:,.0f} | {b:,.0f} ({a / b:.2f}x) | {c:,.0f} ({a / c:.2f}x) |")


if __name__ == "__main__":
    main()
