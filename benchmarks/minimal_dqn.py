"""A minimal eager-PyTorch DQN on raw gymnasium CartPole-v0: the speed yardstick.

CleanRL-style, one file, no TorchRL. It follows the paper's protocol exactly as
the trainer (``train.py algo=dqn``) does, so that its frames/s is what an honest
hand-written loop costs on this machine:

- CartPole-v0 (200 steps per episode), episode ``i`` reset with seed ``seed + i``;
- Q-network MLP 4-64-64-2, ReLU; Adam, lr 2e-3; gamma 0.99; MSE loss on the
  Bellman target ``r + gamma * (1 - terminated) * max_a' Q_target(s', a')``
  (a time-limit truncation bootstraps, like TorchRL's ``DQNLoss``);
- epsilon-greedy, epsilon 0.8 multiplied by 0.95 after every episode, floor 0.05
  (the greedy action needs a forward pass only when the step does not explore,
  as in CleanRL);
- replay: a numpy ring buffer of 100,000 transitions, 64 rows drawn uniformly
  (with replacement) per update;
- one Adam step per env step once 64 transitions are stored;
- the target network is hard-copied at the end of every episode.

There are NO evaluation episodes: every timed frame is a training frame. The
clock starts after the env, networks, optimizer and buffer are built and stops
after the last episode ends.

    OMP_NUM_THREADS=1 python benchmarks/minimal_dqn.py [--episodes 200] [--seed 227]

or ``from minimal_dqn import run; run(episodes, seed) -> {"frames", "seconds", "fps"}``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import random  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

ENV_ID = "CartPole-v0"
BUFFER_SIZE = 100_000
BATCH_SIZE = 64
LR = 2e-3
GAMMA = 0.99
EPS_INIT, EPS_DECAY, EPS_END = 0.8, 0.95, 0.05


class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int):
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(obs_dim, 64),
            nn.ReLU(),
            nn.Linear(64, 64),
            nn.ReLU(),
            nn.Linear(64, n_actions),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class ReplayBuffer:
    """Numpy ring buffer, uniform sampling with replacement."""

    def __init__(self, size: int, obs_dim: int, rng: np.random.Generator):
        self.obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.actions = np.zeros(size, dtype=np.int64)
        self.rewards = np.zeros(size, dtype=np.float32)
        self.terminated = np.zeros(size, dtype=np.float32)
        self.size, self.pos, self.full, self.rng = size, 0, False, rng

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def add(self, obs, next_obs, action, reward, terminated) -> None:
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.terminated[i] = terminated
        self.pos = (i + 1) % self.size
        self.full = self.full or self.pos == 0

    def sample(self, n: int):
        idx = self.rng.integers(0, len(self), n)
        return (
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.rewards[idx]),
            torch.from_numpy(self.terminated[idx]),
        )


def run(episodes: int = 200, seed: int = 227) -> dict:
    """Trains ``episodes`` episodes; returns frames, seconds (training loop only) and fps."""
    torch.set_num_threads(1)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # CartPole-v0 is "out of date": the paper used it
        env = gym.make(ENV_ID)
    env.action_space.seed(seed)
    obs_dim, n_actions = env.observation_space.shape[0], env.action_space.n
    q_network = QNetwork(obs_dim, n_actions)
    target_network = QNetwork(obs_dim, n_actions)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=LR)
    rb = ReplayBuffer(BUFFER_SIZE, obs_dim, np.random.default_rng(seed))

    frames = 0
    start = time.perf_counter()
    for episode in range(episodes):
        epsilon = max(EPS_END, EPS_INIT * EPS_DECAY**episode)
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            if random.random() < epsilon:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    q_values = q_network(torch.from_numpy(obs).unsqueeze(0))
                action = int(q_values.argmax(dim=1))
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rb.add(obs, next_obs, action, reward, terminated)
            obs = next_obs
            done = terminated or truncated
            frames += 1

            if len(rb) >= BATCH_SIZE:
                b_obs, b_next, b_act, b_rew, b_term = rb.sample(BATCH_SIZE)
                with torch.no_grad():
                    target_max = target_network(b_next).max(dim=1).values
                    td_target = b_rew + GAMMA * target_max * (1.0 - b_term)
                old_val = q_network(b_obs).gather(1, b_act.unsqueeze(1)).squeeze(1)
                loss = nn.functional.mse_loss(old_val, td_target)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
        # end of the episode: hard target copy
        target_network.load_state_dict(q_network.state_dict())
    seconds = time.perf_counter() - start
    env.close()
    return {"frames": frames, "seconds": seconds, "fps": frames / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=227)
    args = parser.parse_args()
    result = run(args.episodes, args.seed)
    print(
        f"minimal DQN {ENV_ID}: {args.episodes} episodes, {result['frames']} frames in "
        f"{result['seconds']:.2f}s -> {result['fps']:.0f} frames/s"
    )


if __name__ == "__main__":
    main()
