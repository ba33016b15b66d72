"""MinAtar (Young and Tian 2019) for the trainer: ``env.make`` of ``conf/env/minatar_*.yaml``.

The ``minatar`` package (the ``minatar`` extra) declares its gymnasium ids,
``MinAtar/<Game>-v0`` (all 6 actions) and ``-v1`` (the game's minimal action set), as a
``gymnasium.envs`` entry point, which gymnasium 1.x does not load: importing this module
registers them, so that the schema finds ``env.id`` and :func:`make` makes it. Nothing is
fetched: the games are MinAtar's Python code.

Application module: imports gymnasium and minatar; the library never imports it.
"""

from __future__ import annotations

import gymnasium as gym

try:
    from minatar.gym import register_envs
except ImportError as err:  # the schema reports it as one line, naming env.make._target_
    raise ImportError(
        f"{err}: the MinAtar envs need the minatar extra (pip install -e '.[minatar]' "
        "-c constraints.txt)"
    ) from None

if "MinAtar/Breakout-v1" not in gym.registry:
    register_envs()


class StickyActionReset(gym.Wrapper):
    """Starts every episode with MinAtar's sticky action at 0, as a new env's is.

    MinAtar repeats the previous action with probability 0.1 (sticky actions), and its
    ``reset`` keeps that previous action from the last episode: an episode would depend on the
    one before it, and a run resumed at an episode start (a fresh env) would differ from the
    uninterrupted one. With this reset an episode depends on its seed only, as the trainer's
    ``EpisodeSeeds`` requires.
    """

    def reset(self, *, seed=None, options=None):
        self.env.unwrapped.game.last_action = 0
        return self.env.reset(seed=seed, options=options)


def make(id: str, **kwargs) -> gym.Env:
    """``gymnasium.make(id, **kwargs)`` of a MinAtar id, its episodes independent of each other
    (:class:`StickyActionReset`)."""
    return StickyActionReset(gym.make(id, **kwargs))
