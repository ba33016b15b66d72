"""Backward SARSA updates in your own TorchRL pipeline (the README's example)."""

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate

from torchrl_dqbs import BackwardSampler, SARSALoss

torch.manual_seed(0)
env = GymEnv("CartPole-v1")
actor = QValueActor(
    MLP(out_features=2, num_cells=[64, 64]), in_keys=["observation"], spec=env.action_spec
)
policy = TensorDictSequential(
    actor, EGreedyModule(env.action_spec, eps_init=0.5, eps_end=0.05, annealing_num_steps=2_000)
)
collector = Collector(
    env, policy, frames_per_batch=10, total_frames=3_000, auto_register_policy_transforms=False
)

k, rows = 3, 21  # a chain: one Bellman step on B1, then 2 backward SARSA steps
rb = TensorDictReplayBuffer(
    storage=LazyTensorStorage(10_000),
    sampler=BackwardSampler(backward_steps=k),
    batch_size=k * rows,
)
bellman = DQNLoss(actor, delay_value=True, action_space=env.action_spec)
sarsa = SARSALoss(actor, action_space=env.action_spec)  # online network, detached
for loss in (bellman, sarsa):
    loss.make_value_estimator(gamma=0.99)
target_update = HardUpdate(bellman, value_network_update_interval=50)
optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)

for data in collector:
    rb.extend(data)  # the collector's ("collector", "traj_ids") marks trajectories too
    if len(rb) < k * rows:
        continue
    steps = rb.sample().reshape(k, rows)  # steps[j] = predecessors of steps[j - 1]
    for j, batch in enumerate(steps.unbind(0)):
        loss = (bellman if j == 0 else sarsa)(batch)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    target_update.step()
    policy[1].step(data.numel())

# every backward row is the true predecessor of the row it follows
moved = ~steps[1]["chain_restart"]
assert (steps[1]["next", "observation"] == steps[0]["observation"])[moved].all()
print(f"trained on {len(rb)} transitions; last loss {loss.item():.3f}")
