"""Gymnasium's single-agent API over one game of generals.io: ``GeneralsGymEnv``, registered as
``gym_env:Generals-v0``.

    import gymnasium
    env = gymnasium.make("gym_env:Generals-v0", height=12, width=12, render_mode="rgb_array")

From the repository root (the project is a folder of scripts, not an installed package).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from generals_env import OBS_MAX, OBS_DTYPE, GeneralsEnv

GYMNASIUM_ID = "Generals-v0"


class GeneralsGymEnv(gym.Env):
    """One game of generals.io for a single agent in seat 0 against `opponent`.

    `opponent(obs, action_mask) -> action` receives seat 1's observation (C, H, W) and mask
    (n_actions,) and returns an action index; the default passes every tick. The info dict
    carries "action_mask" for the agent, int8 as Gymnasium's ``action_space.sample(mask=...)``
    takes it, and ``action_masks()`` returns it as bool (the method sb3-contrib's MaskablePPO
    asks for). Reward: +1 win, -1 loss, 0 otherwise. ``memory``:
    observations with the memory planes too (N_MEMORY_CHANNELS planes)."""

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}

    def __init__(self, opponent=None, height=None, width=None, preset=None, max_ticks=1000,
                 render_mode=None, memory=False):
        self.env_kwargs = dict(height=height, width=width, preset=preset, max_ticks=max_ticks,
                               memory=memory)
        self.env = GeneralsEnv(1, autoreset=False, **self.env_kwargs)
        self.opponent = opponent
        self.render_mode = render_mode
        H, W = self.env.height, self.env.width
        self.observation_space = spaces.Box(-OBS_MAX - 1, OBS_MAX,
                                            (self.env.n_channels, H, W), dtype=OBS_DTYPE)
        self.action_space = spaces.Discrete(self.env.n_actions)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.env = GeneralsEnv(1, autoreset=False, seed=seed, **self.env_kwargs)
        obs, info = self.env.reset(seed=None)
        self._last = (obs, info)
        return obs[0, 0], {"action_mask": info["action_mask"][0, 0].astype(np.int8)}

    def step(self, action):
        obs, info = self._last
        theirs = (self.env.pass_action if self.opponent is None
                  else int(self.opponent(obs[0, 1], info["action_mask"][0, 1])))
        obs, reward, terminated, truncated, info = self.env.step(
            np.array([[int(action), theirs]]))
        self._last = (obs, info)
        return (obs[0, 0], float(reward[0, 0]), bool(terminated[0]), bool(truncated[0]),
                {"action_mask": info["action_mask"][0, 0].astype(np.int8), "winner": int(info["winner"][0])})

    def action_masks(self) -> np.ndarray:
        """(n_actions,) bool: the agent's legal actions now."""
        return self._last[1]["action_mask"][0, 0]

    def render(self):
        if self.render_mode == "rgb_array":
            return self.env.render_rgb(0)
        return self.env.render(0)


if GYMNASIUM_ID not in gym.registry:   # gymnasium.make("gym_env:Generals-v0") imports this module first
    gym.register(GYMNASIUM_ID, entry_point="gym_env:GeneralsGymEnv")
