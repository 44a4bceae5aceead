"""Gymnasium's single-agent API over one game of generals.io: ``GeneralsGymEnv``, registered as
``gym_env:Generals-v0``.

    import gymnasium
    env = gymnasium.make("gym_env:Generals-v0", height=12, width=12, render_mode="rgb_array")

From the repository root, or anywhere after ``pip install -e .`` (pyproject.toml).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from generals_env import OBS_MAX, OBS_DTYPE, GeneralsEnv

GYMNASIUM_ID = "Generals-v0"


class GeneralsGymEnv(gym.Env):
    """One game of generals.io for a single agent in seat 0 against `opponent`.

    ``opponent``: an agent spec of evaluate.py (``"flobot"``, ``"random"``, a checkpoint path, ...),
    or a function ``opponent(obs, action_mask) -> action`` of seat 1's observation (C, H, W) and
    mask (n_actions,); None passes every tick. ``max_ticks``: 400, as every evaluation of the
    project; a game still running then ends truncated (a draw). The info dict
    carries "action_mask" for the agent, int8 as Gymnasium's ``action_space.sample(mask=...)``
    takes it, and ``action_masks()`` returns it as bool (the method sb3-contrib's MaskablePPO
    asks for). Reward: +1 win, -1 loss, 0 otherwise. ``memory``:
    observations with the memory planes too (N_MEMORY_CHANNELS planes)."""

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}

    def __init__(self, opponent=None, height=None, width=None, preset=None, max_ticks=400,
                 render_mode=None, memory=False):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {', '.join(self.metadata['render_modes'])} or None, "
                             f"got {render_mode!r}")
        self.env_kwargs = dict(height=height, width=width, preset=preset, max_ticks=max_ticks,
                               memory=memory)
        self.env = GeneralsEnv(1, autoreset=False, **self.env_kwargs)
        # the board size fixes the spaces: a preset's random size is drawn once, here, and kept
        self.env_kwargs.update(height=self.env.height, width=self.env.width)
        self.maps_drawn = False   # the first reset draws the maps' seed from np_random
        self.opponent, self.opponent_agent = opponent, None
        if isinstance(opponent, str):   # an agent spec: built here, playing seat 1 from the whole env
            import evaluate   # (torch and the rest only for an opponent that needs them)
            make = evaluate.agent_factory(opponent)
            if evaluate.needs_memory(make.channels) and not memory:
                raise ValueError(f"opponent {opponent} reads the memory planes: make the env with memory=True")
            self.opponent, self.opponent_agent = None, make(1, 1)
        self.render_mode = render_mode
        H, W = self.env.height, self.env.width
        self.observation_space = spaces.Box(-OBS_MAX - 1, OBS_MAX,
                                            (self.env.n_channels, H, W), dtype=OBS_DTYPE)
        self.action_space = spaces.Discrete(self.env.n_actions)

    def reset(self, *, seed=None, options=None):
        """Gymnasium's convention: the maps come from ``self.np_random``, seeded by ``seed`` (else,
        at the first reset, from fresh entropy); a later reset without a seed plays on the next map."""
        super().reset(seed=seed)
        if seed is not None or not self.maps_drawn:
            self.env = GeneralsEnv(1, autoreset=False, seed=int(self.np_random.integers(2 ** 31)), **self.env_kwargs)
            self.maps_drawn = True
        obs, info = self.env.reset(seed=None)
        if self.opponent_agent is not None:
            self.opponent_agent.reset()
        self._last = (obs, info)
        return obs[0, 0], {"action_mask": info["action_mask"][0, 0].astype(np.int8)}

    def step(self, action):
        obs, info = self._last
        if self.opponent_agent is not None:
            theirs = int(self.opponent_agent.act(self.env, obs, info["action_mask"])[0, 0])
        elif self.opponent is not None:
            theirs = int(self.opponent(obs[0, 1], info["action_mask"][0, 1]))
        else:
            theirs = self.env.pass_action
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
        if self.render_mode == "ansi":
            return self.env.render(0)
        return None   # Gymnasium's convention without a render mode


if GYMNASIUM_ID not in gym.registry:   # gymnasium.make("gym_env:Generals-v0") imports this module first
    gym.register(GYMNASIUM_ID, entry_point="gym_env:GeneralsGymEnv")
