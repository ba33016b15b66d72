"""What training seeds as lanes of one process would buy (speed issue, target 3).

Measures one DQBS iteration (a Bellman step, then two SARSA steps, 21 rows each,
MLP 64-64, Adam) for N independent learners, done (a) as N separate eager steps,
as the trainer does per run today, and (b) as one step on the N learners' stacked
parameters: ``torch.func.functional_call`` under ``torch.vmap`` for the forward, one
backward for the sum of the per-lane losses (the lanes share no parameter, so each
gets exactly its own gradient), and one fused Adam over the stacked tensors (Adam is
elementwise, so this is N independent Adams); (c) the same with the N MLPs written
as batched matmuls over stacked weights (``LaneMLP``); (d) (c) with its backward pass
written out and fused Adam's kernel called directly, as the trainer's ``FusedSteps`` does
for one network (checked against (c) at start-up). Prints time per lane-iteration and the
speed-up.

Then the per-step halves that lanes would share, per lane: one collector step of one
batched env (gymnasium's ``SyncVectorEnv`` of N CartPole-v0, ``SAME_STEP`` autoreset,
through TorchRL's ``GymWrapper`` and ``Collector``; the policy is ``LaneMLP`` plus
epsilon-greedy with one epsilon per lane), one ``rb.extend`` of that step into an
``ndim=2`` storage (time x lanes, ``BackwardSampler(3)``) and one chain sample of N x 63
rows, against the trainer's own single-run parts (``make_env`` / ``make_policy`` /
``make_collector`` / ``make_buffer``; its gradient half is the trainer's own three
``FusedSteps`` calls, whose written-out backward pass the lanes' autograd step lacks). The chain sample draws over all lanes, not per
lane: a lane-stratified sampler, which lanes need and which does not exist yet, does the
same work per row plus a split. Evaluation is not counted.

    python benchmarks/bench_lanes.py [--lanes 1 4 8 16] [--repeats 300] [--steps 1000]
"""
from __future__ import annotations

import argparse
import copy
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictModule
from torch import nn
from torch.func import functional_call, stack_module_state
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymWrapper
from torchrl.modules.tensordict_module.actors import QValueModule

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # measure the tree this file sits in

from torchrl_dqbs import BackwardSampler  # noqa: E402
from torchrl_dqbs.fused import fused_adam_step  # noqa: E402
from torchrl_dqbs.trainer import (  # noqa: E402
    make_actor, make_buffer, make_collector, make_env, make_learner, make_policy, stored_keys,
)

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

    def outputs(self, x):  # x: [N, rows, in] -> the input, then every layer's output
        outputs = [x]
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            outputs.append(torch.baddbmm(b, outputs[-1], w))
            if i < len(self.weights) - 1:
                outputs[-1] = torch.relu(outputs[-1])
        return outputs

    def forward(self, x):
        return self.outputs(x)[-1]


def lane_mlp(net, target, optimizer, data):
    for step in range(3):
        sarsa = step > 0
        with torch.no_grad():
            next_q = (net if sarsa else target)(data["next_obs"])
        loss = td_loss(net(data["obs"]), next_q, data, sarsa).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()


def lane_mlp_written(net, target, optimizer, data):
    """``lane_mlp`` with the backward pass written out (as ``FusedSteps`` does for one net:
    no autograd graph) and fused Adam's kernel called directly."""
    params = [*net.weights, *net.biases]
    rows = data["obs"].shape[-2]
    with torch.no_grad():
        for step in range(3):
            sarsa = step > 0
            next_q = (net if sarsa else target)(data["next_obs"])
            bootstrap = next_q.gather(-1, data["next_action"]) if sarsa else next_q.max(-1, keepdim=True).values
            td_target = data["reward"] + GAMMA * data["not_terminated"] * bootstrap
            outputs = net.outputs(data["obs"])
            chosen = outputs[-1].gather(-1, data["action"])
            # d/dchosen of the sum over lanes of each lane's mean squared error
            grad = torch.zeros_like(outputs[-1]).scatter_(
                -1, data["action"], (chosen - td_target).mul_(2.0 / rows))
            for i in range(len(net.weights) - 1, -1, -1):
                net.weights[i].grad = outputs[i].transpose(1, 2).bmm(grad)
                net.biases[i].grad = grad.sum(1, keepdim=True)
                if i:
                    grad = torch.ops.aten.threshold_backward(
                        grad.bmm(net.weights[i].transpose(1, 2)), outputs[i], 0)
            if not fused_adam_step(optimizer, params):
                optimizer.step()


def check_written_backward() -> None:
    """The written-out lanes step moves the parameters as the autograd one does."""
    nets = [make_net() for _ in range(3)]
    written, reference = LaneMLP(nets), LaneMLP(nets)
    target = copy.deepcopy(written)
    optimizers = [torch.optim.Adam(n.parameters(), lr=2e-3, fused=True) for n in (written, reference)]
    data = batch(3)
    for _ in range(2):
        lane_mlp_written(written, target, optimizers[0], data)
        lane_mlp(reference, target, optimizers[1], data)
    for a, b in zip(written.parameters(), reference.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


class LanePolicy(nn.Module):
    """Observation [N, obs] -> one-hot action [N, actions]: greedy on the lane's MLP, then
    epsilon-greedy with the lane's own epsilon (the draws of ``FusedEGreedyPolicy``, batched)."""

    def __init__(self, net: LaneMLP, eps: torch.Tensor, spec):
        super().__init__()
        self.net, self.eps, self.action_spec = net, eps, spec

    def forward(self, observation):
        with torch.no_grad():
            action = QValueModule._one_hot(self.net(observation.unsqueeze(1)).squeeze(1))
        explore = torch.rand(observation.shape[:-1]) < self.eps
        return torch.where(explore.unsqueeze(-1), self.action_spec.rand(), action)


def median_us(fn, steps: int) -> float:
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e6 * statistics.median(times)


def trainer_halves(steps: int, fill: int = 2_000) -> dict[str, float]:
    """us per frame of one run, with the trainer's parts (CartPole, algo=dqbs, uniform)."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["env=cartpole", "algo=dqbs"])
    env, _ = make_env(cfg.env.id, cfg.seed, cfg.device)
    actor = make_actor(env, cfg.network.num_cells)
    bellman, sarsa, _, gradient_step = make_learner(cfg, actor, env.action_spec)
    keys = stored_keys(bellman, sarsa)
    rb = make_buffer(cfg, torch.Generator().manual_seed(0))
    collector = make_collector(env, make_policy(actor, 0.1)[0])
    batches = iter(collector)
    for _ in range(fill):
        rb.extend(next(batches).select(*keys))
    data = next(batches).select(*keys)
    chain = rb.sample(63).split(21)

    def iteration():  # the trainer's gradient half: Bellman, then two SARSA steps (FusedSteps)
        for j, batch in enumerate(chain):
            gradient_step(sarsa if j else bellman, batch)

    out = {"collector": median_us(lambda: next(batches), steps),
           "extend": median_us(lambda: rb.extend(data), steps),
           "sample": median_us(lambda: rb.sample(63), steps),
           "iteration": median_us(iteration, steps)}
    collector.shutdown()
    return out


def lane_halves(lanes: int, steps: int, keys, fill: int = 2_000) -> dict[str, float]:
    """us per lane-frame of ``lanes`` lanes sharing one env step, one extend, one sample."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v0") for _ in range(lanes)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    env = GymWrapper(envs, device=None)
    policy = LanePolicy(LaneMLP([make_net() for _ in range(lanes)]), torch.full((lanes,), 0.1),
                        env.action_spec)
    collector = Collector(env, TensorDictModule(policy, ["observation"], ["action"]),
                          frames_per_batch=lanes, total_frames=-1, track_traj_ids=False,
                          trust_policy=True, auto_register_policy_transforms=False)
    # time x lanes; one step is data [1, lanes] along dim 0 (TorchRL 0.14.1 mis-shapes the
    # index of a one-step extend along dim 1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000, ndim=2),
                                sampler=BackwardSampler(3), dim_extend=0)
    batches = iter(collector)

    def step():
        return next(batches).select(*keys).transpose(0, 1)

    for _ in range(fill):
        rb.extend(step())
    data = step()
    out = {"collector": median_us(lambda: next(batches), steps),
           "extend": median_us(lambda: rb.extend(data), steps),
           "sample": median_us(lambda: rb.sample(63 * lanes), steps)}
    collector.shutdown()
    return {name: t / lanes for name, t in out.items()}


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
    parser.add_argument("--steps", type=int, default=1000, help="timed steps of the halves")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="No target network updater")
    print(f"# lanes benchmark ({time.strftime('%Y-%m-%dT%H:%M:%S')}) | {platform.platform()} | "
          f"torch {torch.__version__} | 1 thread")
    check_written_backward()
    print("| lanes | separate (us / lane-iteration) | vmap over stacked params (speed-up) | "
          "batched matmuls, LaneMLP (speed-up) | LaneMLP, written-out backward (speed-up) |")
    print("|---:|---:|---:|---:|---:|")
    iteration = {}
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
        written_net = LaneMLP(nets)
        written_optimizer = torch.optim.Adam(written_net.parameters(), lr=2e-3, fused=True)
        data = batch(lanes)
        times = {"separate": [], "vmap": [], "bmm": [], "written": []}
        for _ in range(3):  # interleaved rounds against drift
            times["separate"].append(timed(lambda: separate(nets, targets, optimizers, data), args.repeats))
            times["vmap"].append(timed(lambda: stacked(base, params, target_params, stacked_optimizer, data), args.repeats))
            times["bmm"].append(timed(lambda: lane_mlp(lanes_net, lanes_target, lanes_optimizer, data), args.repeats))
            times["written"].append(timed(
                lambda: lane_mlp_written(written_net, lanes_target, written_optimizer, data), args.repeats))
        a, b, c, d = (sorted(v)[1] / lanes * 1e6 for v in times.values())
        print(f"| {lanes} | {a:,.0f} | {b:,.0f} ({a / b:.2f}x) | {c:,.0f} ({a / c:.2f}x) | "
              f"{d:,.0f} ({a / d:.2f}x) |")
        iteration[lanes] = (c, d)

    single = trainer_halves(args.steps)
    keys = ["observation", "action", ("next", "observation"), ("next", "reward"),
            ("next", "terminated"), ("next", "done")]
    print(f"\n| lanes | per lane-frame (us, median of {args.steps} steps): collector | rb.extend | "
          "chain sample (63 rows a lane) | DQBS iteration (LaneMLP: autograd / written-out, "
          "above) | sum | vs one run with the trainer's parts |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    one = sum(single.values())
    print(f"| 1 (the trainer's parts; its FusedSteps iteration) | {single['collector']:,.0f} | "
          f"{single['extend']:,.0f} | {single['sample']:,.0f} | {single['iteration']:,.0f} | "
          f"{one:,.0f} | 1.00x |")
    for lanes in (n for n in args.lanes if n > 1):
        halves = lane_halves(lanes, args.steps, keys)
        totals = [sum(halves.values()) + t for t in iteration[lanes]]
        print(f"| {lanes} | {halves['collector']:,.0f} | {halves['extend']:,.0f} | "
              f"{halves['sample']:,.0f} | {' / '.join(f'{t:,.0f}' for t in iteration[lanes])} | "
              f"{' / '.join(f'{t:,.0f}' for t in totals)} | "
              f"{' / '.join(f'{one / t:.2f}x' for t in totals)} |")


if __name__ == "__main__":
    main()
