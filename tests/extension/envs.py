"""A test env whose state is not plain data, as a Box2D world is not: for checkpoints that
carry an env mid-episode by replaying its actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class World:
    """The simulator: an object, not numbers in the env's attributes."""

    def __init__(self, position: float):
        self.position = position


class NoisyWalk(gym.Env):
    """A walk pushed left or right by the action and by noise from the env's seeded RNG; the
    episode ends past +-3 or at the TimeLimit of its registration."""

    observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.world = World(float(self.np_random.uniform(-0.5, 0.5)))
        return self._observation(), {}

    def step(self, action):
        push = 0.3 if int(action) == 1 else -0.3
        self.world.position += push + float(self.np_random.normal(0.0, 0.5))
        done = abs(self.world.position) > 3.0
        return self._observation(), 1.0 - abs(self.world.position) / 3.0, done, False, {}

    def _observation(self):
        return np.array([self.world.position, float(self.np_random.random())], np.float32)


gym.register("NoisyWalk-v0", entry_point=NoisyWalk, max_episode_steps=40)
