"""DQBS on CartPole, ported from TorchRL's DQN CartPole recipe (sota-implementations/dqn).

The port is the two lines marked ``# DQBS``: a backward sampler that hands out one step
of a chain per ``sample()`` call, and ``DQBSLoss`` in place of ``DQNLoss``. Every
``--backward-steps`` consecutive updates make one DQBS iteration (a Bellman step, then
SARSA steps on the predecessors of its batch), so ``--num-updates`` is a multiple of it.

    python examples/dqn_recipe_dqbs.py --frames 1000 --frames-per-batch 100
"""

import argparse

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, GymEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import HardUpdate

from torchrl_dqbs import BackwardSampler, DQBSLoss

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--frames", type=int, default=500_000)
parser.add_argument("--frames-per-batch", type=int, default=1000)
parser.add_argument("--init-random-frames", type=int, default=10_000)
parser.add_argument("--num-updates", type=int, default=99, help="updates per collected batch")
parser.add_argument("--backward-steps", type=int, default=3)
parser.add_argument("--batch-size", type=int, default=128)
parser.add_argument("--hard-update-freq", type=int, default=50, help="in gradient updates")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
# A short run (--frames 1000) still trains: at most a tenth of it is random.
init_random_frames = min(args.init_random_frames, args.frames // 10)

device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
torch.manual_seed(args.seed)


def make_env():
    return TransformedEnv(GymEnv("CartPole-v1"), Compose(StepCounter(), RewardSum()))


# Model, exploration and loss
test_env = make_env()
n_obs = test_env.observation_spec["observation"].shape[-1]
model = QValueActor(
    MLP(in_features=n_obs, out_features=2, num_cells=[120, 84], device=device),
    in_keys=["observation"],
    spec=test_env.action_spec.to(device),
)
greedy_module = EGreedyModule(
    model.spec, annealing_num_steps=args.frames // 2, eps_init=1.0, eps_end=0.05, device=device
)
loss_module = DQBSLoss(model, loss_function="l2", delay_value=True)  # DQBS
loss_module.make_value_estimator(gamma=0.99)
target_net_updater = HardUpdate(loss_module, value_network_update_interval=args.hard_update_freq)
optimizer = torch.optim.Adam(loss_module.parameters(), lr=2.5e-4)

# Collector and replay buffer (the storage may live on the training device)
collector = Collector(
    make_env,
    TensorDictSequential(model, greedy_module),
    frames_per_batch=args.frames_per_batch,
    total_frames=args.frames,
    device="cpu",
    storing_device="cpu",
    init_random_frames=init_random_frames,
    auto_register_policy_transforms=False,
)
replay_buffer = TensorDictReplayBuffer(
    storage=LazyTensorStorage(max_size=10_000, device=device),
    sampler=BackwardSampler(backward_steps=args.backward_steps, stepwise=True),  # DQBS
    batch_size=args.batch_size,
)


def update(sampled_tensordict):
    q_loss = loss_module(sampled_tensordict)["loss"]
    optimizer.zero_grad()
    q_loss.backward()
    optimizer.step()
    target_net_updater.step()  # counts gradient updates, not iterations
    return q_loss.detach()


collected_frames, q_losses, episode_rewards = 0, [], []
for data in collector:
    data = data.reshape(-1)
    replay_buffer.extend(data)
    collected_frames += data.numel()
    greedy_module.step(data.numel())
    episode_rewards += data["next", "episode_reward"][data["next", "done"]].tolist()
    if collected_frames < init_random_frames:
        continue
    for _ in range(args.num_updates):
        sampled_tensordict = replay_buffer.sample(args.batch_size).to(device)
        q_losses.append(update(sampled_tensordict))
    collector.update_policy_weights_()
collector.shutdown()

with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
    test_reward = test_env.rollout(500, model)["next", "reward"].sum().item()
print(
    f"{collected_frames} frames, {len(q_losses)} updates, q_loss {torch.stack(q_losses[-10:]).mean():.3f}, "
    f"train episodes {len(episode_rewards)}, test reward {test_reward:.0f}"
)
