"""PettingZoo's Parallel API over one game of generals.io for every player at once:
``GeneralsParallelEnv``.

    import pettingzoo_env
    env = pettingzoo_env.GeneralsParallelEnv(n_players=3, rules="v15")
    observations, infos = env.reset(seed=0)

From the repository root (the project is a folder of scripts, not an installed package).
"""
from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from generals_env import OBS_MAX, OBS_DTYPE, GeneralsEnv


class GeneralsParallelEnv(ParallelEnv):
    """One game of generals.io for every player at once, PettingZoo's Parallel API.

    Agents ``player_0`` .. ``player_{n-1}``. Each observation is a dict: "observation", the
    player's fogged planes (C, H, W) int16 (OBS_PLANES, plus MEMORY_PLANES with ``memory``),
    and "action_mask" (n_actions,) int8, 1 where the action is legal now (the last action,
    the pass, always is). An agent missing from the actions passes. Reward +1 to the winner,
    -1 to a player on the tick its general falls, else 0; a fallen player is terminated and
    leaves ``agents``; the game ends when one is left (terminated) or at ``max_ticks``
    (every one left truncated). ``render_mode``: "rgb_array" (an image (h, w, 3) uint8) or
    "ansi" (text). ``rules``: "classic" or "v15", as for GeneralsEnv."""

    metadata = {"render_modes": ["ansi", "rgb_array"], "name": "generals_v0", "render_fps": 8}

    def __init__(self, n_players=2, height=None, width=None, preset=None, max_ticks=400, render_mode=None,
                 memory=False, rules="classic"):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {', '.join(self.metadata['render_modes'])} or None, "
                             f"got {render_mode!r}")
        self.env_kwargs = dict(n_players=n_players, height=height, width=width, preset=preset,
                               max_ticks=max_ticks, memory=memory, rules=rules)
        self.env = GeneralsEnv(1, autoreset=False, **self.env_kwargs)
        self.render_mode = render_mode
        self.possible_agents = [f"player_{p}" for p in range(n_players)]
        self.agents = []
        H, W = self.env.height, self.env.width   # state()'s planes: kind (0-3), owner (-1 neutral), army
        self.state_space = spaces.Box(np.int32(-1), np.int32(np.iinfo(np.int32).max), (3, H, W), dtype=np.int32)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        H, W = self.env.height, self.env.width
        return spaces.Dict({
            "observation": spaces.Box(-OBS_MAX - 1, OBS_MAX, (self.env.n_channels, H, W), dtype=OBS_DTYPE),
            "action_mask": spaces.Box(0, 1, (self.env.n_actions,), dtype=np.int8)})

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return spaces.Discrete(self.env.n_actions)

    def _observations(self, obs, info, agents):
        return {agent: {"observation": obs[0, p], "action_mask": info["action_mask"][0, p].astype(np.int8)}
                for p, agent in enumerate(self.possible_agents) if agent in agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.env = GeneralsEnv(1, autoreset=False, seed=seed, **self.env_kwargs)
        obs, info = self.env.reset()
        self.agents = list(self.possible_agents)
        return self._observations(obs, info, self.agents), {agent: {} for agent in self.agents}

    def step(self, actions):
        acting = list(self.agents)
        chosen = np.full((1, len(self.possible_agents)), self.env.pass_action, dtype=np.int64)
        for agent, action in actions.items():
            if agent not in acting:
                raise ValueError(f"{agent!r} is not playing (the agents now: {', '.join(acting)})")
            chosen[0, self.possible_agents.index(agent)] = int(action)
        obs, reward, terminated, truncated, info = self.env.step(chosen)
        index = {agent: self.possible_agents.index(agent) for agent in acting}
        rewards = {agent: float(reward[0, p]) for agent, p in index.items()}
        fallen = {agent: bool(self.env.generals[0, p] < 0) for agent, p in index.items()}
        terminations = {agent: bool(terminated[0]) or fallen[agent] for agent in acting}
        truncations = {agent: bool(truncated[0]) and not fallen[agent] for agent in acting}
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        infos = {agent: {"winner": int(info["winner"][0]), "illegal": bool(info["illegal"][0, p])}
                 for agent, p in index.items()}
        return self._observations(obs, info, acting), rewards, terminations, truncations, infos

    def render(self):
        if self.render_mode == "rgb_array":
            return self.env.render_rgb(0)
        if self.render_mode == "ansi":
            return self.env.render(0)
        return None

    def state(self):
        """The whole board, unfogged: (3, H, W) int32 planes kind, owner, army."""
        return np.stack([self.env.kind[0], self.env.owner[0], self.env.army[0]]).astype(np.int32)
