"""PPO on batched multi-player environments, shared by iterated RPS and generals.

Read top to bottom, this file is the whole algorithm, in the order CleanRL's
``ppo.py`` tells it: networks, the masked categorical (then the RPS networks, which
use it), agents that play the other seats, the rollout, GAE, the clipped-surrogate
update, then behavioural cloning, checkpoints, and the command line helpers that
``csp.py``, ``hasp.py`` and ``plots.py`` share. Nothing runs at import; ``python ppo.py
bench`` times the generals training loop against its network-only bound.

Environment interface (``rps_env.RPSEnv`` and ``generals_env.GeneralsEnv``)::

    obs, info = env.reset(seed)                   # obs (n_envs, n_players, *obs_shape)
    obs, reward, terminated, truncated, info = env.step(actions)   # actions (n_envs, n_players)
    reward (n_envs, n_players) float32, terminated / truncated (n_envs,) bool,
    info["action_mask"] (n_envs, n_players, n_actions) bool, info["winner"] (n_envs,) int, -1 = none.

Envs reset themselves: after a game ends, ``obs`` already holds the first
observation of the next game while ``reward``/``terminated``/``truncated`` describe
the game that ended. Truncation at the tick cap is part of the training game's
definition (a draw worth 0), so it ends the return exactly like termination:
PPO never bootstraps across either.
"""
from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import hashlib
import io
import math
import os
import sys
import tempfile
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

import rps_env
from generals_env import MEMORY_PLANES, N_CHANNELS, OBS_PLANES, Agent, seats_array  # noqa: F401 (seats_array: part of the agent API)

# --------------------------------------------------------------------------- networks

NETWORKS: dict[str, type[nn.Module]] = {}


def register_network(cls):
    """Class decorator: lets checkpoints name ``cls`` and rebuild it from its kwargs."""
    NETWORKS[cls.__name__] = cls
    return cls


def layer_init(layer: nn.Module, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Module:
    """Orthogonal weights, constant bias (CleanRL): keeps the initial policy near uniform."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


@register_network
class MLPPolicy(nn.Module):
    """Separate tanh MLPs for policy and value (CleanRL's default for small vector games).

    forward(obs (B, obs_dim), any dtype) -> logits (B, n_actions) float32, value (B,) float32.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 64):
        super().__init__()
        self.kwargs = dict(obs_dim=obs_dim, n_actions=n_actions, hidden=hidden)

        def trunk(out: int, out_std: float) -> nn.Sequential:
            return nn.Sequential(
                layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(),
                layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
                layer_init(nn.Linear(hidden, out), std=out_std))

        self.actor = trunk(n_actions, 0.01)  # small last layer: near-uniform start
        self.critic = trunk(1, 1.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.float()
        return self.actor(x), self.critic(x).squeeze(-1)


class BoardBlock(nn.Module):
    """A residual block that sees the whole board: ``h + relu(conv(h) + bias(pool(h)))`` with a
    dilated 3x3 conv and a per-channel bias read off the board's mean and max (KataGo's global
    pooling bias). forward((B, C, H, W)) -> (B, C, H, W)."""

    def __init__(self, channels: int, dilation: int):
        super().__init__()
        self.conv = layer_init(nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation))
        self.pool_bias = layer_init(nn.Linear(2 * channels, channels))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1)
        return h + torch.relu(self.conv(h) + self.pool_bias(pooled)[:, :, None, None])


BOARD_DILATIONS = (1, 2, 4)  # with the stem, 3 blocks see 15x15 tiles; the pooling bias the rest


class UNetTrunk(nn.Module):
    """A small U-Net: ``levels`` stride-2 3x3 convs down (12 -> 6 -> 3 on a 12x12 board), then up
    again, each step up adding the features of the same size on the way down (skips); at the
    coarsest level a bias read off the board's mean and max (as in BoardBlock) lets every cell see
    the whole board, while the skips keep its own detail. Any H x W: the way up resizes to the
    skip's size. forward((B, C_in, H, W)) -> (B, channels, H, W)."""

    def __init__(self, in_channels: int, channels: int, levels: int = 2):
        super().__init__()
        self.stem = nn.Sequential(layer_init(nn.Conv2d(in_channels, channels, 3, padding=1)), nn.ReLU())
        self.down = nn.ModuleList(nn.Sequential(layer_init(nn.Conv2d(channels, channels, 3, stride=2, padding=1)),
                                                nn.ReLU()) for _ in range(levels))
        self.up = nn.ModuleList(nn.Sequential(layer_init(nn.Conv2d(2 * channels, channels, 3, padding=1)), nn.ReLU())
                                for _ in range(levels))
        self.pool_bias = layer_init(nn.Linear(2 * channels, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        h = skips.pop()
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1)
        h = torch.relu(h + self.pool_bias(pooled)[:, :, None, None])
        for up in self.up:
            skip = skips.pop()
            h = up(torch.cat([nn.functional.interpolate(h, size=skip.shape[-2:], mode="nearest"), skip], dim=1))
        return h


TRUNKS = ("plain", "board", "unet")
CORES = ("none", "gru")


class RecurrentCore:
    """What the networks with a GRU memory of the game share (ConvPolicy and MetaPolicy with
    core="gru"): ``step`` is ``sequence`` over one tick, and ``run_core`` steps the GRU cell
    ``self.core`` through the ticks, a game's memory restarting at zero where it begins."""

    memory_size = 0   # numbers of memory per game; 0: feedforward

    def step(self, obs: torch.Tensor, memory: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One tick of a recurrent network: obs (B, C, H, W), memory (B, memory_size) before it
        (None: every game at its start) -> logits (B, A), value (B,), memory after it."""
        memory = torch.zeros(len(obs), self.memory_size, device=obs.device) if memory is None else memory
        starts = torch.zeros((1, len(obs)), dtype=torch.bool, device=obs.device)
        logits, value, memory = self.sequence(obs[None], memory, starts)
        return logits[0], value[0], memory

    def run_core(self, inputs: torch.Tensor, memory: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """inputs (T, B, F) of T consecutive ticks, memory (B, memory_size) before the first,
        starts (T, B) bool -> the memory after each tick (T, B, memory_size), float32."""
        memories = []
        for t in range(len(inputs)):
            memory = self.core(inputs[t].float(), torch.where(starts[t, :, None], 0.0, memory.float()))
            memories.append(memory)
        return torch.stack(memories)


@register_network
class ConvPolicy(RecurrentCore, nn.Module):
    """The paper's fully convolutional generals network (section 3.1, figure 3).

    ``n_shared`` 3x3 conv layers are shared by the policy and value heads (the paper
    shares 3); each head adds ``n_head`` 3x3 conv layers of its own. The policy head ends
    in a 1x1 conv with 8 channels per cell (channel = direction*2 + half) and a pass
    logit read from globally pooled features; the value head pools globally. Padding
    keeps the board size, so one network plays any height x width. ``trunk="board"`` makes
    the shared layers a 3x3 stem and ``n_shared`` BoardBlocks (dilations 1, 2, 4, 1, 2, 4, ...),
    so every cell's features depend on the whole board; ``trunk="unet"`` makes them a
    ``UNetTrunk`` with ``n_shared - 1`` levels down and up (at least one).

    ``core="gru"`` adds a memory that runs through the game: a GRU cell over the board's pooled
    shared features, tick after tick, whose state (``channels`` numbers, zero at a game's start)
    is added as a per-channel bias to the shared features before both heads. It carries what
    the planes do not show (a plan in progress, what was seen long ago); such a network plays
    through ``step`` and ``sequence`` (or the module-level ``policy_step``), not ``forward``.

    forward(obs (B, C >= in_channels, H, W), int16 planes; the first in_channels are read) ->
        logits (B, H*W*8 + 1) with index ((row*W + col)*4 + direction)*2 + half and the
        last index = pass; value (B,).
    """

    def __init__(self, in_channels: int, channels: int = 32, n_shared: int = 3, n_head: int = 1,
                 trunk: str = "plain", core: str = "none"):
        super().__init__()
        if (n_shared < 1 or n_head < 0 or trunk not in TRUNKS or (trunk == "unet" and n_shared < 2)
                or core not in CORES):
            raise ValueError(f"ConvPolicy needs n_shared >= 1 (unet: 2), n_head >= 0, trunk one of "
                             f"{', '.join(TRUNKS)} and core one of {', '.join(CORES)}, "
                             f"got {n_shared}, {n_head}, {trunk!r}, {core!r}")
        self.kwargs = dict(in_channels=in_channels, channels=channels, n_shared=n_shared, n_head=n_head)
        # checkpoints of plain feedforward networks keep the kwargs they always had
        if trunk != "plain":
            self.kwargs["trunk"] = trunk
        if core != "none":
            self.kwargs["core"] = core
        self.memory_size = channels if core == "gru" else 0

        def convs(n: int, first_in: int) -> list[nn.Module]:
            layers = []
            for i in range(n):
                layers += [layer_init(nn.Conv2d(first_in if i == 0 else channels, channels, 3, padding=1)), nn.ReLU()]
            return layers

        if trunk == "plain":
            self.shared = nn.Sequential(*convs(n_shared, in_channels))
        elif trunk == "unet":
            self.shared = UNetTrunk(in_channels, channels, levels=n_shared - 1)
        else:
            self.shared = nn.Sequential(*convs(1, in_channels), *[
                BoardBlock(channels, BOARD_DILATIONS[i % len(BOARD_DILATIONS)]) for i in range(n_shared)])
        self.policy_trunk = nn.Sequential(*convs(n_head, channels))
        self.value_trunk = nn.Sequential(*convs(n_head, channels))
        self.move_logits = layer_init(nn.Conv2d(channels, 8, 1), std=0.01)
        self.pass_logit = layer_init(nn.Linear(channels, 1), std=0.01)
        # The critic's output layer starts at zero: the value of every state is 0 (an even game)
        # until PPO fits it. Behavioural cloning without value targets leaves the head untouched,
        # and a random head reads an arbitrary offset off the cloned features (about -4 with
        # std 1), which PPO's clipped value loss takes tens of iterations to remove while every
        # game's last tick gets a large positive advantage, wins and losses alike.
        self.value_head = nn.Sequential(layer_init(nn.Linear(2 * channels, channels)), nn.ReLU(),
                                        layer_init(nn.Linear(channels, 1), std=0.0))
        if core == "gru":
            self.core = nn.GRUCell(2 * channels, channels)
            # starts at zero: a fresh recurrent network computes what its feedforward twin does
            self.memory_bias = layer_init(nn.Linear(channels, channels), std=0.0)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) planes -> (B, channels, H, W) shared features."""
        # planes past in_channels are ignored: a network trained on the classic planes plays in an
        # env that also produces the memory planes (generals_env.MEMORY_PLANES come after them)
        x = obs[:, :self.kwargs["in_channels"]].float()
        x = torch.log1p(x.clamp(min=0))  # army counts reach thousands, flags are 0/1
        return self.shared(x)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.memory_size:
            raise ValueError("a ConvPolicy with core='gru' plays with its memory: call step() or sequence() "
                             "(or ppo.policy_step), not forward()")
        return self.heads(self.features(obs))

    def sequence(self, obs: torch.Tensor, memory: torch.Tensor, starts: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """T consecutive ticks of B games: obs (T, B, C, H, W), memory (B, memory_size) before the
        first, starts (T, B) bool (a new game begins at that tick: its memory restarts at zero)
        -> logits (T, B, A), value (T, B), memory after the last tick (B, memory_size). The
        convolutions run on all T*B boards at once; only the GRU cell steps through the ticks."""
        T, B = obs.shape[:2]
        h = self.features(obs.flatten(0, 1))
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1).view(T, B, -1)
        memories = self.run_core(pooled, memory, starts)
        h = h + self.memory_bias(memories.flatten(0, 1)).to(h.dtype)[:, :, None, None]
        logits, value = self.heads(h)
        return logits.view(T, B, -1), value.view(T, B), memories[-1]

    def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, channels, H, W) shared features -> logits (B, A), value (B,)."""
        p = self.policy_trunk(h)
        move = self.move_logits(p).permute(0, 2, 3, 1).flatten(1)  # (B, H*W*8), channel fastest
        pass_ = self.pass_logit(p.mean(dim=(2, 3)))
        v = self.value_trunk(h)
        pooled = torch.cat([v.mean(dim=(2, 3)), v.amax(dim=(2, 3))], dim=1)
        # float32 out whatever the autocast precision inside: the masked softmax and losses need it
        return torch.cat([move, pass_], dim=1).float(), self.value_head(pooled).squeeze(-1).float()


@register_network
class MetaPolicy(RecurrentCore, nn.Module):
    """HASP's high-level policy for generals: which sub-policy plays this tick.

    A small conv net over the same observation planes, pooled globally, so it works on any
    board size. With ``n_shared`` > 0 its convs sit on ``n_shared`` 3x3 conv layers of
    ``shared_channels`` shaped as a plain ConvPolicy's shared layers, so that they can start as a
    copy of a trained one's (``from_clone``): it then sees what the FloBot clone learned to see,
    over a wider field. With ``summary`` its heads also read opponent_summary (where each side's
    land lies, the public scores), which global pooling of small convs cannot tell.
    With ``core="gru"`` its heads also read a memory of the game: a GRU cell (``channels``
    numbers, zero at a game's start) over the pooled features of each decision, so that a pick
    can answer what the opponent did over the game so far, not only what the board shows now.
    forward(obs (B, C, H, W) int16) -> logits (B, n_options), value (B,); a recurrent one plays
    through ``step`` and ``sequence`` (or policy_step) instead.
    """

    def __init__(self, in_channels: int, n_options: int, channels: int = 16, n_layers: int = 2,
                 shared_channels: int = 0, n_shared: int = 0, summary: bool = False, core: str = "none"):
        super().__init__()
        if core not in CORES:
            raise ValueError(f"MetaPolicy's core is one of {', '.join(CORES)}, not {core!r}")
        self.kwargs = dict(in_channels=in_channels, n_options=n_options, channels=channels, n_layers=n_layers)
        if n_shared:  # checkpoints without shared layers (a summary, a core) keep the kwargs they always had
            self.kwargs.update(shared_channels=shared_channels, n_shared=n_shared)
        if summary:
            self.kwargs.update(summary=True)
        if core != "none":
            self.kwargs.update(core=core)
        self.memory_size = channels if core == "gru" else 0
        shared = []
        for i in range(n_shared):
            shared += [layer_init(nn.Conv2d(in_channels if i == 0 else shared_channels, shared_channels, 3, padding=1)),
                       nn.ReLU()]
        self.shared = nn.Sequential(*shared)
        layers = []
        for i in range(n_layers):
            first = (shared_channels if n_shared else in_channels) if i == 0 else channels
            layers += [layer_init(nn.Conv2d(first, channels, 3, padding=1)), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        features = 2 * channels + (N_SUMMARY if summary else 0)
        if core == "gru":
            self.core = nn.GRUCell(features, channels)
        self.policy = layer_init(nn.Linear(features + self.memory_size, n_options), std=0.01)
        self.value = nn.Sequential(layer_init(nn.Linear(features + self.memory_size, channels)), nn.ReLU(),
                                   layer_init(nn.Linear(channels, 1), std=1.0))

    @classmethod
    def from_clone(cls, clone: "ConvPolicy", n_options: int, channels: int = 16, n_layers: int = 2,
                   summary: bool = False, core: str = "none") -> "MetaPolicy":
        """A MetaPolicy whose shared layers start as a copy of ``clone``'s (a plain-trunk ConvPolicy)."""
        if clone.kwargs.get("trunk", "plain") != "plain":
            raise ValueError(f"a high-level policy can start from a plain-trunk clone, not a {clone.kwargs['trunk']!r} one")
        meta = cls(clone.kwargs["in_channels"], n_options, channels, n_layers, clone.kwargs["channels"],
                   clone.kwargs["n_shared"], summary, core)
        meta.shared.load_state_dict(clone.shared.state_dict())
        return meta

    def pooled(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) planes -> (B, features): the convs pooled globally (and the opponent summary)."""
        h = self.trunk(self.shared(torch.log1p(obs[:, :self.kwargs["in_channels"]].float().clamp(min=0))))
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1)
        if self.kwargs.get("summary"):
            pooled = torch.cat([pooled, opponent_summary(obs).to(pooled.dtype)], dim=1)
        return pooled

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.memory_size:
            raise ValueError("a MetaPolicy with core='gru' picks with its memory: call step() or sequence() "
                             "(or ppo.policy_step), not forward()")
        pooled = self.pooled(obs)
        return self.policy(pooled).float(), self.value(pooled).squeeze(-1).float()

    def sequence(self, obs: torch.Tensor, memory: torch.Tensor, starts: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """T consecutive decisions of B games: obs (T, B, C, H, W), memory (B, memory_size) before
        the first, starts (T, B) bool (a game begins there) -> logits (T, B, n_options), value
        (T, B), memory after the last (B, memory_size)."""
        T, B = obs.shape[:2]
        pooled = self.pooled(obs.flatten(0, 1)).view(T, B, -1)
        memories = self.run_core(pooled, memory, starts)
        x = torch.cat([pooled.float(), memories], dim=-1)
        return self.policy(x).float(), self.value(x).squeeze(-1).float(), memories[-1]


SUMMARY_SCORES = ("own_land", "enemy_land", "own_total_army", "enemy_total_army")
N_SUMMARY = 2 * 4 + len(SUMMARY_SCORES) + 1   # each side's land by half, the public scores, the tick


def opponent_summary(obs: torch.Tensor) -> torch.Tensor:
    """What MetaPolicy(summary=True) reads beside its pooled convs: where each side's land lies and
    how the game stands. obs (B, C, H, W) int16 -> (B, N_SUMMARY) float: for own land and the
    enemy's (visible, and remembered where the memory planes are there), the shares of it in the
    left, right, top and bottom halves of the board (a middle row or column in none); then log1p
    of the public land and army counts and of the tick (the tick phase without the memory planes)."""
    x = obs.float()
    own = x[:, OBS_PLANES.index("own")]
    enemy = x[:, OBS_PLANES.index("enemy")]
    memory = obs.shape[1] > N_CHANNELS
    if memory:   # where the enemy was last seen counts too
        enemy = enemy + x[:, N_CHANNELS + MEMORY_PLANES.index("remembered_enemy")]
    h, w = own.shape[1:]
    shares = []
    for land in (own, enemy):
        total = land.sum(dim=(1, 2)).clamp(min=1.0)
        shares += [land[:, :, :w // 2].sum(dim=(1, 2)) / total, land[:, :, w - w // 2:].sum(dim=(1, 2)) / total,
                   land[:, :h // 2].sum(dim=(1, 2)) / total, land[:, h - h // 2:].sum(dim=(1, 2)) / total]
    tick = x[:, N_CHANNELS + MEMORY_PLANES.index("tick")] if memory else x[:, OBS_PLANES.index("tick_phase")]
    scores = [x[:, OBS_PLANES.index(name), 0, 0] for name in SUMMARY_SCORES] + [tick[:, 0, 0]]
    return torch.cat([torch.stack(shares, dim=1), torch.log1p(torch.stack(scores, dim=1).clamp(min=0))], dim=1)


@register_network
class MixturePolicy(nn.Module):
    """HASP's high-level policy as a fixed mixture over sub-policies (the LP route of paper section
    3.3: the Nash mixture of an empirical payoff matrix), played with a pick once per game.
    forward(obs (B, ...)) -> log-weights (B, n_options), value zeros (B,)."""

    def __init__(self, weights: Sequence[float]):
        super().__init__()
        w = torch.as_tensor(list(weights), dtype=torch.float32)
        if w.ndim != 1 or len(w) == 0 or (w < 0).any() or not torch.isclose(w.sum(), torch.tensor(1.0)):
            raise ValueError(f"MixturePolicy needs non-negative weights summing to 1, got {list(weights)}")
        self.kwargs = dict(weights=w.tolist())
        self.register_buffer("log_weights", torch.log(w))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = obs.shape[0]
        return self.log_weights.expand(batch, -1), torch.zeros(batch, device=obs.device)


HIGH_LEVEL = ("MetaPolicy", "MixturePolicy")  # the network classes of HASP checkpoints


def memory_size(net: nn.Module) -> int:
    """How many numbers a recurrent network carries from tick to tick per game (0: feedforward)."""
    return getattr(net, "memory_size", 0)


def policy_step(net: nn.Module, obs: torch.Tensor, memory: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One tick of any policy network: obs (B, ...) and, for a recurrent one, its memory (B, M)
    before the tick (None: fresh games) -> logits (B, A), value (B,), memory after the tick
    (None for a feedforward network)."""
    if not memory_size(net):
        return (*net(obs), None)
    return net.step(obs, memory)


def forget(memory: torch.Tensor | None, rows) -> None:
    """Zero the memory rows of games that ended (a bool mask or indices), in place."""
    if memory is not None:
        memory[rows if isinstance(rows, slice) else torch.as_tensor(rows, device=memory.device)] = 0.0


# --------------------------------------------------------------------------- masked categorical

# A large finite logit for illegal actions: exp() underflows to exactly 0 so they are never
# sampled, yet log-probabilities and entropy stay finite (0 * -1e8 = 0, where -inf gives NaN).
MASKED_LOGIT = -1e8


def masked_log_probs(logits: torch.Tensor, action_mask: torch.Tensor) -> torch.Tensor:
    """(B, A) logits, (B, A) bool mask -> (B, A) normalised log-probabilities."""
    return torch.log_softmax(torch.where(action_mask, logits, MASKED_LOGIT), dim=-1)


def sample_actions(log_probs: torch.Tensor) -> torch.Tensor:
    """Gumbel-max sample, one action per row: (B, A) -> (B,) long. Masked rows' -1e8 never wins."""
    gumbel = -torch.log(-torch.log(torch.rand_like(log_probs)))
    return (log_probs + gumbel).argmax(dim=-1)


def entropy(log_probs: torch.Tensor) -> torch.Tensor:
    """(B, A) log-probabilities -> (B,) entropy in nats."""
    return -(log_probs.exp() * log_probs).sum(dim=-1)


def kl_divergence(log_p: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """(B, A), (B, A) log-probabilities -> (B,) KL(p || q) in nats (masked actions add 0)."""
    return (log_p.exp() * (log_p - log_q)).sum(dim=-1)


# --------------------------------------------------------------------------- the RPS networks

# Every iterated-RPS policy is a table (rps_env.PolicyTable): TablePolicy plays a table as a network,
# SymmetricPolicy is the network the RPS sub-policies train, network_table reads any RPS network's table.


@register_network
class TablePolicy(nn.Module):
    """An RPS policy table (rps_env.PolicyTable) played as a network (scripted players, checkpointed
    sub-policy 0).

    forward(obs (B, rps_env.OBS_DIM)) -> logits (B, 3) = log-probabilities (zero probability ->
    MASKED_LOGIT, so never sampled), value (B,) zeros (a table is never trained).
    """

    def __init__(self, turn1: list, turn2: list):
        super().__init__()
        table = rps_env.PolicyTable(np.asarray(turn1), np.asarray(turn2))
        self.kwargs = table.to_json()

        def logits(p: np.ndarray) -> torch.Tensor:
            return torch.log(torch.as_tensor(p, dtype=torch.float32)).clamp(min=MASKED_LOGIT)

        self.register_buffer("turn1_logits", logits(table.turn1), persistent=False)
        self.register_buffer("turn2_logits", logits(table.turn2), persistent=False)

    @classmethod
    def of(cls, table: rps_env.PolicyTable) -> "TablePolicy":
        return cls(**table.to_json())

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if obs.shape[-1] != rps_env.OBS_DIM:
            raise ValueError(f"TablePolicy expects RPS observations of size {rps_env.OBS_DIM}, got {tuple(obs.shape)}")
        turn, own, opp = rps_env.observation_parts(obs)
        second_turn = turn[:, 1] > 0
        logits = torch.where(second_turn[:, None], self.turn2_logits[own.argmax(-1), opp.argmax(-1)], self.turn1_logits)
        return logits, torch.zeros(obs.shape[0], device=obs.device)


@register_network
class SymmetricPolicy(nn.Module):
    """An RPS policy network that respects the game's symmetry under relabelling the moves.

    The rules do not change if rock, paper and scissors are rotated together, so this net
    scores each candidate move a from the history expressed relative to a (own and
    opponent turn-1 moves as offsets from a), with one MLP shared by the three moves. It
    therefore cannot favour a move a priori (turn 1 is exactly uniform) and spans exactly
    the "reasoning level" players of section 4.2 (repeat, counter_k) and their mixtures.
    Why: with the plain MLPPolicy, PPO's turn-1 move drifts to one action, each counter
    exploits that drift, and Counter Self-Play collapses to rock/paper/scissors cycles.

    forward(obs (B, rps_env.OBS_DIM)) -> logits (B, 3), value (B,).
    """

    def __init__(self, hidden: int = 64):
        super().__init__()
        self.kwargs = dict(hidden=hidden)
        self.mlp = MLPPolicy(rps_env.OBS_DIM, 1, hidden)  # actor: one logit per relative view; critic: value

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs.float()
        turn, own, opp = rps_env.observation_parts(x)
        relative = torch.stack([torch.cat([turn, own.roll(-a, 1), opp.roll(-a, 1)], 1)
                                for a in range(rps_env.N_ACTIONS)], 1)  # (B, 3, OBS_DIM): index x -> x - a
        return self.mlp.actor(relative).squeeze(-1), self.mlp.critic(x).squeeze(-1)


@torch.no_grad()
def network_table(net: nn.Module) -> rps_env.PolicyTable:
    """Read any RPS network's complete policy off its outputs on the 10 possible observations."""
    device = next(iter(net.parameters()), next(iter(net.buffers()), torch.zeros(0))).device
    obs = torch.as_tensor(rps_env.probe_observations(), device=device)
    log_probs = masked_log_probs(net(obs)[0], torch.ones(10, rps_env.N_ACTIONS, dtype=torch.bool, device=device))
    probs = log_probs.double().exp().cpu().numpy()
    return rps_env.PolicyTable(probs[0], probs[1:].reshape(3, 3, 3))


# --------------------------------------------------------------------------- precision

PRECISIONS = ("fp32", "bf16")


def bf16_is_native(device: str | torch.device) -> bool:
    """Whether the device computes bf16 matrix products in hardware (CPU: AVX-512 bf16 or AMX)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_bf16_supported()
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


def resolve_precision(precision: str, device: str | torch.device) -> str:
    """The precision to run: ``auto`` is bf16 where the device runs it natively, else fp32; bf16
    without native support falls back to fp32 with a one-line notice (emulated bf16 is several
    times slower than fp32)."""
    if precision not in (*PRECISIONS, "auto"):
        raise ValueError(f"--precision must be one of auto, {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bf16" if bf16_is_native(device) else "fp32"
    if precision == "bf16" and not bf16_is_native(device):
        print(f"note: {device} has no native bf16 units; using fp32", file=sys.stderr)
        return "fp32"
    return precision


COMPILE_CHOICES = ("auto", "on", "off")


def resolve_compile(choice: str, device: str | torch.device) -> bool:
    """Whether training runs the network through torch.compile: ``on``, ``off``, or ``auto``, on
    where its code generator is at hand (a C++ compiler for the CPU, triton for CUDA)."""
    if choice not in COMPILE_CHOICES:
        raise ValueError(f"--compile must be one of {', '.join(COMPILE_CHOICES)}, got {choice!r}")
    if choice == "off":
        return False
    cuda = str(device).startswith("cuda")
    if cuda:
        import importlib.util
        available, needs = importlib.util.find_spec("triton") is not None, "triton"
    else:
        import shutil
        compilers = (os.environ.get("CXX", "g++"), "g++", "c++", "clang++")
        available, needs = any(shutil.which(c) for c in compilers), "a C++ compiler (g++ or clang++)"
    if not available and choice == "on":
        raise ValueError(f"--compile on needs {needs}, which this machine lacks; use --compile off")
    return available


def autocast(precision: str, device: str | torch.device):
    """The forward passes' context: bf16 autocast (convolutions and matrix products in bf16, the
    networks' outputs in fp32) or plain fp32."""
    dev = torch.device(device)
    return torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16")


# --------------------------------------------------------------------------- agents: the one API for every player

# ``Agent`` (and ``seats_array``) live in generals_env, which needs no torch, so that FloBot and the
# scripted players run without it; every learned agent below derives from the same class.


class PolicyAgent(Agent):
    """A network playing one seat per game, sampling from its masked policy (argmax when ``greedy``).
    The network is used as it is, not copied: pass a copy if it will be trained on. A recurrent
    network's memory of each game (``memory``, (n_envs, M)) is kept here and forgotten when
    the game ends."""

    def __init__(self, net: nn.Module, n_envs: int, seats, device: str | torch.device = "cpu",
                 greedy: bool = False, precision: str = "fp32"):
        super().__init__(n_envs, seats)
        self.net, self.device, self.greedy, self.precision = net.to(device).eval(), device, greedy, precision
        size = memory_size(net)
        self.memory = torch.zeros(self.n_envs, size, device=device) if size else None

    @torch.no_grad()
    def act(self, env, obs, action_mask, active=None) -> np.ndarray:
        games, o, m, out = self._one_seat(obs, action_mask, active)
        if len(games):
            rows = torch.as_tensor(games, device=self.device)
            with autocast(self.precision, self.device):
                logits, _, memory = policy_step(self.net, torch.as_tensor(o, device=self.device),
                                                None if self.memory is None else self.memory[rows])
            if memory is not None:
                self.memory[rows] = memory.float()
            log_probs = masked_log_probs(logits, torch.as_tensor(m, device=self.device))
            out[games, 0] = (log_probs.argmax(-1) if self.greedy else sample_actions(log_probs)).cpu().numpy()
        return out

    def games_ended(self, ended: np.ndarray) -> None:
        forget(self.memory, ended)

    def reset(self, env_indices=None) -> None:
        forget(self.memory, slice(None) if env_indices is None else env_indices)


class PoolAgent(Agent):
    """An opponent pool: each game is played by one member drawn with ``weights`` at its start.
    Members are Agents on the same (n_envs, seats) and act only on the games assigned to them,
    so each member costs one batched call per step however many envs there are."""

    def __init__(self, members: Sequence[Agent], weights: Sequence[float], n_envs: int, seats, seed: int = 0):
        super().__init__(n_envs, seats)
        w = np.asarray(weights, dtype=np.float64)
        if len(members) == 0 or w.shape != (len(members),) or (w < 0).any() or not np.isclose(w.sum(), 1.0):
            raise ValueError(f"PoolAgent needs one non-negative weight per member summing to 1, got {weights}")
        self.members, self.weights = list(members), w
        self.rng = np.random.default_rng(seed)
        self.assignment = self.rng.choice(len(members), size=n_envs, p=w)  # (n_envs,) member per game

    def act(self, env, obs, action_mask, active=None) -> np.ndarray:
        out = np.full((self.n_envs, self.k), action_mask.shape[-1] - 1, dtype=np.int64)
        for j, member in enumerate(self.members):
            mine = (self.assignment == j) & (True if active is None else np.asarray(active, dtype=bool))
            if mine.any():
                out[mine] = member.act(env, obs, action_mask, active=mine)[mine]
        return out

    def games_ended(self, ended: np.ndarray) -> None:
        for member in self.members:
            member.games_ended(ended)
        self.assignment[ended] = self.rng.choice(len(self.members), size=int(ended.sum()), p=self.weights)


class SubPolicyBank:
    """HASP's frozen sub-policies. act() runs each feedforward sub-policy only on the samples that
    chose it, so a HASP tick costs one sub-policy forward pass per sample, not one per
    sub-policy. A recurrent sub-policy runs on every sample, chosen or not, so that its memory
    follows the whole game; the memories belong to the caller (``new_memories``), one table per
    game and seat, so one bank serves any number of players."""

    def __init__(self, nets: Sequence[nn.Module], device: str | torch.device = "cpu", precision: str = "fp32"):
        self.nets = [net.to(device).eval().requires_grad_(False) for net in nets]
        self.device, self.precision = device, precision

    def new_memories(self, n_rows: int) -> list[torch.Tensor | None]:
        """Fresh memories for n_rows (game, seat) rows: one (n_rows, M) table per recurrent sub-policy."""
        return [torch.zeros(n_rows, memory_size(net), device=self.device) if memory_size(net) else None
                for net in self.nets]

    @torch.no_grad()
    def act(self, obs: np.ndarray, action_mask: np.ndarray, choice: np.ndarray,
            memories: list[torch.Tensor | None] | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        """obs (B, *obs_shape), action_mask (B, A), choice (B,) sub-policy index -> actions (B,).
        With recurrent sub-policies, ``memories`` (from new_memories) and ``rows`` (B,) (which of
        their rows these samples are) are updated in place."""
        actions = np.empty(len(choice), dtype=np.int64)
        for k, net in enumerate(self.nets):
            chosen = np.flatnonzero(choice == k)
            if memory_size(net):
                if memories is None or rows is None:
                    raise ValueError("SubPolicyBank.act needs memories and rows for a recurrent sub-policy")
                slots = torch.as_tensor(rows, device=self.device)
                with autocast(self.precision, self.device):
                    logits, _, memory = net.step(torch.as_tensor(obs, device=self.device), memories[k][slots])
                memories[k][slots] = memory.float()
                logits = logits[torch.as_tensor(chosen, device=self.device)]
            elif len(chosen):
                with autocast(self.precision, self.device):
                    logits = net(torch.as_tensor(obs[chosen], device=self.device))[0]
            if len(chosen):
                mask = torch.as_tensor(action_mask[chosen], device=self.device)
                actions[chosen] = sample_actions(masked_log_probs(logits, mask)).cpu().numpy()
        return actions


class HASPAgent(Agent):
    """HASP (paper section 3.3): its high-level policy ``meta`` picks a sub-policy, which plays
    from the same observation until the next pick: every tick (``interval`` 1, the paper's), at
    every ``interval``-th tick of a game, or once per game (``interval`` 0). ``meta=None`` is the
    Random-Ens baseline (a uniformly random sub-policy, seeded by ``seed``). ``choices`` counts
    the ticks each sub-policy played (Table 5); ``last_choice`` (n_envs,) is each game's current
    pick (-1 before any)."""

    def __init__(self, meta: nn.Module | None, bank: SubPolicyBank, n_envs: int, seats,
                 device: str | torch.device = "cpu", seed: int = 0, interval: int = 1):
        super().__init__(n_envs, seats)
        if interval < 0:
            raise ValueError(f"a HASP pick lasts a positive number of ticks, or 0 (the whole game), not {interval}")
        self.meta = None if meta is None else meta.to(device).eval()
        self.bank, self.device, self.interval = bank, device, interval
        self.rng = np.random.default_rng(seed)
        self.choices = np.zeros(len(bank.nets), dtype=np.int64)
        self.last_choice = np.full(self.n_envs, -1, dtype=np.int64)
        self.held = np.zeros(self.n_envs, dtype=np.int64)  # ticks the current pick of each game has played
        self.memories = bank.new_memories(self.n_envs)  # recurrent sub-policies' memory of each game
        # a recurrent high-level policy's memory of each game, stepped at its picks alone, as it trained
        size = 0 if meta is None else memory_size(meta)
        self.meta_memory = torch.zeros(self.n_envs, size, device=device) if size else None

    @torch.no_grad()
    def act(self, env, obs, action_mask, active=None) -> np.ndarray:
        games, o, m, out = self._one_seat(obs, action_mask, active)
        if len(games):
            due = (self.last_choice[games] < 0) | (self.interval > 0) & (self.held[games] >= self.interval)
            if due.any():
                if self.meta is None:
                    picked = self.rng.integers(len(self.bank.nets), size=int(due.sum()))
                else:
                    rows = torch.as_tensor(games[due], device=self.device)
                    with autocast(self.bank.precision, self.device):
                        logits, _, memory = policy_step(self.meta, torch.as_tensor(o[due], device=self.device),
                                                        None if self.meta_memory is None else self.meta_memory[rows])
                    if memory is not None:
                        self.meta_memory[rows] = memory.float()
                    picked = sample_actions(torch.log_softmax(logits.float(), dim=-1)).cpu().numpy()
                self.last_choice[games[due]], self.held[games[due]] = picked, 0
            choice = self.last_choice[games]
            self.held[games] += 1
            self.choices += np.bincount(choice, minlength=len(self.bank.nets))
            out[games, 0] = self.bank.act(o, m, choice, self.memories, games)
        return out

    def games_ended(self, ended: np.ndarray) -> None:
        for memory in [*self.memories, self.meta_memory]:
            forget(memory, ended)
        self.last_choice[ended] = -1  # the next game starts with a fresh pick

    def reset(self, env_indices=None) -> None:
        self.games_ended(slice(None) if env_indices is None else env_indices)


# --------------------------------------------------------------------------- configs
# Every config of the project (PPOConfig below; the stage configs of evaluate.py; the learner and
# HASP benchmarks) is a dataclass of option() fields, and every command line is built from them
# (evaluate.build_parser). A field's tags say what it is to a run, so that no list of names is kept
# by hand: ``keys``, the stages whose key (what their result depends on) holds it; ``runtime``, a
# field that says how a command runs or how much it evaluates, never compared with what a run
# recorded; ``before``, for a field added after runs were made, the value those runs had.


def option(default, help: str, group: str | None = None, *, keys: tuple[str, ...] = (), runtime: bool = False,
           **extra):
    """A config field: its default, its --help text, the --help group it is listed in, its tags
    (above), its limits (``minimum``, ``above``, ``maximum``, ``choices``, ``why``) and ``alone``: a
    function giving the value of the flag given without one."""
    return field(default=default, metadata={"help": help, "group": group, "keys": tuple(keys), "runtime": runtime,
                                            **extra})


def key_fields(config_cls, stage: str) -> tuple[str, ...]:
    """The fields of ``config_cls`` in the key of ``stage``, in declaration order."""
    return tuple(f.name for f in dataclasses.fields(config_cls) if stage in f.metadata.get("keys", ()))


def runtime_fields(config_cls) -> frozenset[str]:
    """The fields of ``config_cls`` that say how a command runs, not what the run is."""
    return frozenset(f.name for f in dataclasses.fields(config_cls) if f.metadata.get("runtime"))


def later_values(config_cls) -> dict:
    """{field: the value runs made before it existed had}, for the fields added after runs were made."""
    return {f.name: f.metadata["before"] for f in dataclasses.fields(config_cls) if "before" in f.metadata}


# --------------------------------------------------------------------------- PPO


@dataclass
class PPOConfig:
    seed: int = option(1, "seeds torch and the env; CPU runs are reproducible")
    device: str = option("cpu", "cpu or cuda")
    iterations: int = option(100, "rollout + update cycles")
    n_steps: int = option(16, "steps per env per rollout")
    lr: float = option(2.5e-4, "Adam learning rate")
    anneal_lr: bool = option(True, "linearly anneal the learning rate to 0")
    critic_warmup: int = option(0, "first iterations that fit only the value-only layers (value*, critic*), the "
                                   "policy untouched")
    kl_coef: float = option(0.0, "weight of KL(policy || reference policy), with train(reference=...)")
    gamma: float = option(0.99, "discount")
    gae_lambda: float = option(0.95, "GAE lambda")
    n_minibatches: int = option(4, "minibatches per epoch")
    update_epochs: int = option(4, "passes over each rollout")
    norm_adv: bool = option(True, "normalise advantages per minibatch")
    clip_coef: float = option(0.2, "surrogate clipping")
    clip_vloss: bool = option(True, "clip the value loss like the policy")
    ent_coef: float = option(0.01, "entropy bonus")
    anneal_ent: bool = option(False, "anneal the entropy bonus linearly to 0 at the last iteration")
    vf_coef: float = option(0.5, "value loss weight")
    max_grad_norm: float = option(0.5, "gradient norm clip")
    target_kl: typing.Optional[float] = option(None, "stop an update early above this KL")
    lr_warmup: int = option(0, "first iterations over which the learning rate ramps up linearly from 0 (0: none)")
    adv_keep: float = option(1.0, "share of each minibatch's samples, those with the largest |advantage|, that the "
                                  "policy loss uses (1: all)")
    value_lr_scale: float = option(1.0, "learning rate of the critic's own layers (value*, critic*) as a multiple "
                                        "of lr")
    ema_decay: float = option(0.0, "decay per optimizer step of an exponential moving average of the weights, with "
                                   "train(ema_net=...) (0: off)")
    precision: str = option("fp32", "fp32, or bf16 autocast for the network passes", choices=list(PRECISIONS))
    compile: bool = option(False, "torch.compile the network's forward pass (a feedforward network's rollout and "
                                  "update passes)")


def config_from(cfg, **given) -> PPOConfig:
    """The PPOConfig of a stage: every PPOConfig field that the stage's config ``cfg`` has under the
    same name (its flags), then ``given`` (what the stage derives: seeds, budgets, precision)."""
    names = {f.name for f in dataclasses.fields(PPOConfig)}
    return PPOConfig(**{**{k: v for k, v in dataclasses.asdict(cfg).items() if k in names}, **given})


def value_parameters(net: nn.Module) -> list[nn.Parameter]:
    """The critic's own parameters: those of top-level modules named value* or critic*."""
    return [p for name, p in net.named_parameters() if name.split(".")[0].startswith(("value", "critic"))]


RewardFn = Callable[[object, np.ndarray, np.ndarray, np.ndarray, dict], np.ndarray]


class ReturnScale:
    """Return normalisation as a reward_fn: ``inner``'s reward divided by a running standard
    deviation of the discounted return within the game, R_t = gamma R_{t-1} + r_t, restarted at 0
    after each game (the reward scaling of Engstrom et al. 2020; gymnasium's NormalizeReward), so
    the critic's targets keep a scale near 1 whatever the reward's. The running variance is over
    every (game, seat) column and every step so far (Chan et al.'s parallel update); it goes on
    across rollouts, and ``state_dict`` / ``load_state_dict`` carry it across a resume.

    Called as reward_fn(env, reward, terminated, truncated, info) -> (n_envs, n_players) float32.
    """

    def __init__(self, inner: RewardFn | None, gamma: float, epsilon: float = 1e-8):
        self.inner, self.gamma, self.epsilon = inner, gamma, epsilon
        self.count, self.mean, self.var = 0, 0.0, 1.0
        self.running = None  # (n_envs, n_players) discounted return of each game so far

    def __call__(self, env, reward, terminated, truncated, info) -> np.ndarray:
        reward = np.asarray(reward if self.inner is None else self.inner(env, reward, terminated, truncated, info),
                            dtype=np.float64)
        self.running = reward if self.running is None else self.gamma * self.running + reward
        self.update(self.running.ravel())
        self.running = np.where((terminated | truncated)[:, None], 0.0, self.running)
        return (reward / math.sqrt(self.var + self.epsilon)).astype(np.float32)

    def update(self, batch: np.ndarray) -> None:
        """Fold a batch of returns into the running count, mean and (population) variance."""
        n, mean, var = len(batch), float(batch.mean()), float(batch.var())
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta ** 2 * self.count * n / total
        self.count, self.mean, self.var = total, self.mean + delta * n / total, m2 / total

    def state_dict(self) -> dict:
        return dict(count=self.count, mean=self.mean, var=self.var)

    def load_state_dict(self, state: dict) -> None:
        self.count, self.mean, self.var = int(state["count"]), float(state["mean"]), float(state["var"])


@dataclass
class Rollout:
    """One rollout's buffers: (T, N, ...) with T = cfg.n_steps and N = n_envs * learner seats
    (env-major, seat-minor), filled step by step by ``collect_rollout``."""
    obs: torch.Tensor          # (T, N, *obs_shape) the learner's observations
    mask: torch.Tensor         # (T, N, A) bool legal actions
    actions: torch.Tensor      # (T, N) long
    logp: torch.Tensor         # (T, N) log-probability of the action when it was sampled
    values: torch.Tensor       # (T, N) critic's value when it was sampled
    rewards: torch.Tensor      # (T, N) the reward the learner trains on (after reward_fn)
    ended: torch.Tensor        # (T, N) 1.0 where the game ended at that step (terminated or truncated)
    starts: torch.Tensor       # (T, N) bool: a new game begins at that step (recurrent networks restart)
    ref_logp: torch.Tensor | None  # (T, N, A) the reference policy's log-probabilities (kl_coef > 0)
    memory: torch.Tensor | None = None  # (N, M) a recurrent learner's memory at the rollout's start

    @classmethod
    def empty(cls, T: int, N: int, obs: torch.Tensor, n_actions: int, with_reference: bool) -> "Rollout":
        zeros = lambda *shape, dtype=torch.float32: torch.zeros(shape, dtype=dtype, device=obs.device)  # noqa: E731
        return cls(obs=zeros(T, N, *obs.shape[2:], dtype=obs.dtype), mask=zeros(T, N, n_actions, dtype=torch.bool),
                   actions=zeros(T, N, dtype=torch.long), logp=zeros(T, N), values=zeros(T, N), rewards=zeros(T, N),
                   ended=zeros(T, N), starts=zeros(T, N, dtype=torch.bool),
                   ref_logp=zeros(T, N, n_actions) if with_reference else None)


@dataclass
class Carry:
    """What runs on from one rollout to the next: the env's last observation, the learner's and
    the reference's memories, which learner seats start a new game, each game's running return."""
    obs: np.ndarray            # (n_envs, n_players, *obs_shape)
    info: dict
    memory: torch.Tensor | None
    ref_memory: torch.Tensor | None
    starts: torch.Tensor       # (N,) bool
    game_return: np.ndarray    # (n_envs, k) the env's own reward summed over the current game


def collect_rollout(env, net: nn.Module, cfg: PPOConfig, seats: list[int], opponents: list[Agent],
                    reward_fn: RewardFn | None, reference: nn.Module | None, carry: Carry, buf: Rollout
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Play cfg.n_steps steps of every game into ``buf``: one batched forward pass for all learner
    seats, one per opponent. Returns the finished games' scores and true returns, both (games, k)."""
    n_envs, k, device = env.n_envs, len(seats), buf.obs.device
    N, obs_shape = n_envs * k, buf.obs.shape[2:]
    buf.memory = None if carry.memory is None else carry.memory.clone()  # the update replays from here
    scores, returns = [], []
    for t in range(cfg.n_steps):
        obs = torch.as_tensor(carry.obs, device=device)
        buf.obs[t] = obs[:, seats].reshape(N, *obs_shape)
        buf.mask[t] = torch.as_tensor(carry.info["action_mask"], device=device)[:, seats].reshape(N, -1)
        buf.starts[t] = carry.starts
        with torch.inference_mode(), autocast(cfg.precision, device):
            logits, value, carry.memory = policy_step(net, buf.obs[t], carry.memory)
            log_probs = masked_log_probs(logits, buf.mask[t])
            action = sample_actions(log_probs)
            if buf.ref_logp is not None:
                ref_logits, _, carry.ref_memory = policy_step(reference, buf.obs[t], carry.ref_memory)
                buf.ref_logp[t] = masked_log_probs(ref_logits, buf.mask[t])
        buf.actions[t], buf.values[t] = action, value
        buf.logp[t] = log_probs.gather(1, action[:, None]).squeeze(1)

        actions = np.zeros((n_envs, env.n_players), dtype=np.int64)
        actions[:, seats] = action.view(n_envs, k).cpu().numpy()
        for agent in opponents:
            agent.place(agent.act(env, carry.obs, carry.info["action_mask"]), actions)
        carry.obs, reward, terminated, truncated, carry.info = env.step(actions)
        ended = terminated | truncated
        train_reward = reward if reward_fn is None else reward_fn(env, reward, terminated, truncated, carry.info)
        buf.rewards[t] = torch.as_tensor(np.asarray(train_reward)[:, seats].reshape(N), device=device)
        buf.ended[t] = torch.as_tensor(np.repeat(ended, k), device=device)
        carry.starts = buf.ended[t].bool()
        carry.memory, carry.ref_memory = (None if m is None else torch.where(carry.starts[:, None], 0.0, m.float())
                                          for m in (carry.memory, carry.ref_memory))
        for agent in opponents:
            agent.games_ended(ended)

        carry.game_return += reward[:, seats]
        if ended.any():
            winner = carry.info["winner"][ended][:, None]
            scores.append(np.where(winner == np.array(seats), 1.0, np.where(winner == -1, 0.5, 0.0)))
            returns.append(carry.game_return[ended].copy())
            carry.game_return[ended] = 0.0
    return (np.concatenate(scores) if scores else np.zeros((0, k)),
            np.concatenate(returns) if returns else np.zeros((0, k)))


def gae(rewards: torch.Tensor, values: torch.Tensor, ended: torch.Tensor, next_value: torch.Tensor,
        gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout.

    rewards, values, ended: (T, N); ended[t] marks that the game ended at step t (terminated
    or truncated), so neither the value nor the advantage of the next game leaks back.
    next_value: (N,) value of the observation after the last step.
    Returns advantages and returns (= advantages + values), both (T, N).
    """
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        following = next_value if t == T - 1 else values[t + 1]
        alive = 1.0 - ended[t].to(rewards.dtype)
        delta = rewards[t] + gamma * following * alive - values[t]
        last = delta + gamma * gae_lambda * alive * last
        advantages[t] = last
    return advantages, advantages + values


def rollout_advantages(net: nn.Module, cfg: PPOConfig, seats: list[int], carry: Carry, buf: Rollout
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE over ``buf``, bootstrapped from the critic's value of the observation after its last step
    (games that ended at that step bootstrap nothing: ``gae`` masks them). -> advantages, returns (T, N)."""
    device = buf.obs.device
    with torch.inference_mode(), autocast(cfg.precision, device):
        next_obs = torch.as_tensor(carry.obs, device=device)[:, seats].reshape(-1, *buf.obs.shape[2:])
        next_value = policy_step(net, next_obs, carry.memory)[1]
    return gae(buf.rewards, buf.values, buf.ended, next_value.float(), cfg.gamma, cfg.gae_lambda)


def minibatch_indices(cfg: PPOConfig, T: int, N: int, recurrent: bool, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """One epoch's minibatches as (flat sample indices t*N + i, learner columns i): shuffled samples,
    or for a recurrent network whole columns (a learner seat's ticks in order, replayed through its memory)."""
    if recurrent:
        columns = torch.randperm(N, device=device).chunk(cfg.n_minibatches)
        return [((torch.arange(T, device=device)[:, None] * N + cols).flatten(), cols) for cols in columns]
    size = T * N // cfg.n_minibatches
    order = torch.randperm(T * N, device=device)
    return [(order[i:i + size], None) for i in range(0, size * cfg.n_minibatches, size)]


def ppo_loss(net: nn.Module, cfg: PPOConfig, buf: Rollout, advantages: torch.Tensor, returns: torch.Tensor,
             mb: torch.Tensor, cols: torch.Tensor | None) -> tuple[torch.Tensor, dict]:
    """The clipped-surrogate loss of one minibatch (flat indices ``mb``): policy, value (clipped like the
    policy), entropy bonus and, with kl_coef, KL to the reference. -> (loss, float stats incl. v_loss)."""
    with autocast(cfg.precision, buf.obs.device):
        if cols is not None:
            logits, new_value, _ = net.sequence(buf.obs[:, cols], buf.memory[cols], buf.starts[:, cols])
            logits, new_value = logits.flatten(0, 1), new_value.flatten()
        else:
            logits, new_value = net(buf.obs.flatten(0, 1)[mb])
    log_probs = masked_log_probs(logits, buf.mask.flatten(0, 1)[mb])
    new_logp = log_probs.gather(1, buf.actions.flatten()[mb, None]).squeeze(1)
    log_ratio = new_logp - buf.logp.flatten()[mb]
    ratio = log_ratio.exp()

    mb_adv = advantages.flatten()[mb]
    if cfg.norm_adv and len(mb) > 1:
        mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
    surrogate = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef))
    if cfg.adv_keep < 1.0:  # only the samples whose advantage says most move the policy
        keep = mb_adv.abs() >= torch.quantile(mb_adv.abs().float(), 1.0 - cfg.adv_keep)
        pg_loss = (surrogate * keep).sum() / keep.sum().clamp(min=1)
    else:
        pg_loss = surrogate.mean()

    old_value, target = buf.values.flatten()[mb], returns.flatten()[mb]
    v_loss = (new_value - target) ** 2
    if cfg.clip_vloss:
        v_clipped = old_value + (new_value - old_value).clamp(-cfg.clip_coef, cfg.clip_coef)
        v_loss = torch.max(v_loss, (v_clipped - target) ** 2)
    v_loss = 0.5 * v_loss.mean()
    ent = entropy(log_probs).mean()
    loss = pg_loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss
    kl_ref = float("nan")
    if buf.ref_logp is not None:
        kl = kl_divergence(log_probs, buf.ref_logp.flatten(0, 1)[mb]).mean()
        loss, kl_ref = loss + cfg.kl_coef * kl, kl.item()
    with torch.no_grad():
        stats = dict(policy_loss=pg_loss.item(), value_loss=v_loss.item(), entropy=ent.item(),
                     approx_kl=((ratio - 1) - log_ratio).mean().item(),  # low-variance KL estimator
                     kl_reference=kl_ref, clip_frac=((ratio - 1.0).abs() > cfg.clip_coef).float().mean().item())
    return loss, dict(stats, v_loss=v_loss)


def update(net: nn.Module, optimizer: torch.optim.Optimizer, cfg: PPOConfig, buf: Rollout,
           advantages: torch.Tensor, returns: torch.Tensor, warming_up: bool, value_only: set[int],
           ema_net: nn.Module | None = None) -> dict:
    """cfg.update_epochs passes of shuffled minibatches over the rollout (stopped early past
    cfg.target_kl). During the critic warm-up only the value loss is minimised and only the
    critic's own layers move. ``ema_net`` follows the weights after every step. -> last stats."""
    T, N = buf.actions.shape
    stats, clip_fracs = {}, []
    for epoch in range(cfg.update_epochs):
        for mb, cols in minibatch_indices(cfg, T, N, buf.memory is not None, buf.obs.device):
            loss, stats = ppo_loss(net, cfg, buf, advantages, returns, mb, cols)
            optimizer.zero_grad()
            (cfg.vf_coef * stats.pop("v_loss") if warming_up else loss).backward()
            if warming_up:  # Adam skips parameters without a gradient: the policy stays as it is
                for p in net.parameters():
                    if id(p) not in value_only:
                        p.grad = None
            nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            optimizer.step()
            stats.pop("v_loss", None)
            clip_fracs.append(stats["clip_frac"])
            if ema_net is not None:
                with torch.no_grad():
                    for p_ema, p in zip(ema_net.parameters(), net.parameters()):
                        p_ema.lerp_(p, 1.0 - cfg.ema_decay)
        if cfg.target_kl is not None and stats["approx_kl"] > cfg.target_kl:
            break
    return dict(stats, clip_frac=float(np.mean(clip_fracs)))


def entropy_coef(cfg: PPOConfig, iteration: int) -> float:
    """Iteration 1..cfg.iterations -> the entropy bonus: cfg.ent_coef, or with cfg.anneal_ent that
    annealed linearly towards 0 at the last iteration, as the learning rate is."""
    return cfg.ent_coef * (1.0 - (iteration - 1) / cfg.iterations) if cfg.anneal_ent else cfg.ent_coef


def learning_rate(cfg: PPOConfig, iteration: int) -> float:
    """Iteration 1..cfg.iterations -> Adam's step size: a linear warm-up over cfg.lr_warmup iterations,
    then constant or annealed linearly to 0 at the last iteration."""
    lr = cfg.lr * (1.0 - (iteration - 1) / cfg.iterations) if cfg.anneal_lr else cfg.lr
    return lr * min(1.0, iteration / cfg.lr_warmup) if cfg.lr_warmup else lr


def log_row(iteration: int, batch_size: int, elapsed: float, lr: float, stats: dict, buf: Rollout,
            returns: torch.Tensor, scores: np.ndarray, game_returns: np.ndarray) -> dict:
    """One iteration's metrics: samples so far, speed, the update's stats, the critic's explained
    variance, and the finished games' win rate and mean true return."""
    var_returns = returns.var().item()
    explained_var = float("nan") if var_returns == 0 else 1 - (returns - buf.values).var().item() / var_returns
    return dict(iteration=iteration, samples=iteration * batch_size, samples_per_s=batch_size / elapsed, lr=lr,
                **stats, explained_var=explained_var, games=len(scores),
                mean_return=float(game_returns.mean()) if game_returns.size else float("nan"),
                win_rate=float(scores.mean()) if scores.size else float("nan"))


IterationHook = Callable[[dict, nn.Module, torch.optim.Optimizer], bool]


def check_seats(n_players: int, seats: list[int], opponents: list[Agent]) -> None:
    """The learner's seats and the opponents' seats must split the game's seats, the same in every game."""
    opponent_seats = sorted(int(s) for agent in opponents for s in agent.seat_array[0])
    if (sorted(seats + opponent_seats) != list(range(n_players))
            or any((agent.seat_array != agent.seat_array[0]).any() for agent in opponents)):
        raise ValueError(f"learner seats {seats} and opponent seats {opponent_seats} must cover "
                         f"each of the {n_players} seats exactly once, the same in every game")


def make_optimizer(net: nn.Module, cfg: PPOConfig, optimizer_state: dict | None
                   ) -> tuple[torch.optim.Optimizer, list[float], set[int]]:
    """Adam over ``net`` -> (optimizer, each parameter group's learning-rate multiple, the ids of the
    critic's own parameters)."""
    critic = value_parameters(net)
    value_only = {id(p) for p in critic}
    if (cfg.critic_warmup or cfg.value_lr_scale != 1.0) and not value_only:
        raise ValueError(f"critic_warmup and value_lr_scale need value-only layers (named value* or critic*) in "
                         f"{type(net).__name__}")
    # the critic's own layers get a parameter group of their own only when their step size differs,
    # so the optimizer states saved by runs without one still load
    groups, lr_scales = [list(net.parameters())], [1.0]
    if cfg.value_lr_scale != 1.0:
        groups = [[p for p in net.parameters() if id(p) not in value_only], critic]
        lr_scales = [1.0, cfg.value_lr_scale]
    optimizer = torch.optim.Adam([dict(params=g) for g in groups], lr=cfg.lr, eps=1e-5)
    if optimizer_state is not None:
        optimizer.load_state_dict(optimizer_state)
    return optimizer, lr_scales, value_only


def start_rollout(env, net: nn.Module, reference: nn.Module | None, cfg: PPOConfig, seats: list[int],
                  start_iteration: int) -> tuple[Carry, Rollout]:
    """Reset ``env`` (seed cfg.seed + start_iteration) -> (what carries over from one rollout to the
    next, the empty rollout buffer)."""
    device = torch.device(cfg.device)
    N = env.n_envs * len(seats)
    recurrent = memory_size(net) > 0
    if (N if recurrent else cfg.n_steps * N) < cfg.n_minibatches:
        raise ValueError(f"rollout of {N if recurrent else cfg.n_steps * N} {'games' if recurrent else 'samples'} "
                         f"cannot fill {cfg.n_minibatches} minibatches")
    obs_np, info = env.reset(seed=cfg.seed + start_iteration)
    buf = Rollout.empty(cfg.n_steps, N, torch.as_tensor(obs_np[:, seats], device=device),
                        info["action_mask"].shape[-1], with_reference=bool(cfg.kl_coef))
    carry = Carry(obs=obs_np, info=info, starts=torch.ones(N, dtype=torch.bool, device=device),
                  memory=torch.zeros(N, memory_size(net), device=device) if recurrent else None,
                  ref_memory=torch.zeros(N, memory_size(reference), device=device) if memory_size(reference) else None,
                  game_return=np.zeros((env.n_envs, len(seats))))
    return carry, buf


def compiled(net: nn.Module) -> nn.Module:
    """``torch.compile(net)``: the compiled module shares net's parameters (the optimizer, the EMA and
    checkpoints see net); it compiles once per batch shape (rollout step, minibatch), static shapes
    being the faster code."""
    import torch._inductor.config as inductor_config  # compile in the command's own threads (and CPU time)
    inductor_config.compile_threads = min(inductor_config.compile_threads or 1, torch.get_num_threads())
    return torch.compile(net, dynamic=False)


def train(env, net: nn.Module, cfg: PPOConfig, learner_seats: Sequence[int] = (0,),
          opponents: Sequence[Agent] = (), reward_fn: RewardFn | None = None,
          reference: nn.Module | None = None, log_path: str | Path | None = None, desc: str = "ppo",
          progress: bool = True, start_iteration: int = 0, optimizer_state: dict | None = None,
          ema_net: nn.Module | None = None, on_iteration: IterationHook | None = None) -> list[dict]:
    """Train ``net`` in place with PPO and return one metrics dict per iteration.

    Each iteration, in CleanRL's order: ``collect_rollout``, ``rollout_advantages``, ``update``, ``log_row``.
    The learner plays ``learner_seats`` (both seats = self-play; every seat's trajectory is
    training data, all in one forward pass); ``opponents`` are Agents built for ``env.n_envs``
    games that play the other seats.
    ``reward_fn(env, reward, terminated, truncated, info) -> reward`` reshapes the
    (n_envs, n_players) reward the learner trains on (achievement bonuses, per-tick
    penalty); win rates and returns in the metrics always use the env's own reward.
    ``reference``: a frozen policy (e.g. the behavioural clone) that the loss keeps the learner
    near, ``cfg.kl_coef * KL(policy || reference)`` per sample, so fine-tuning does not unlearn
    what the reference knew; its log-probabilities are computed once per rollout step.
    ``cfg.value_lr_scale``: the critic's own layers step at that multiple of the learning rate.
    ``cfg.critic_warmup``: in the first iterations only the critic's own layers learn (a cloned
    policy's critic starts knowing nothing, and advantages it has not fitted are noise that
    would move the policy away from the clone).
    ``log_path``: CSV of the metrics, rewritten atomically every iteration.
    Resuming: ``start_iteration`` iterations are already done (the learning-rate schedule goes on
    from there; the env restarts from seed cfg.seed + start_iteration), ``optimizer_state`` is
    Adam's saved state. ``ema_net`` (a copy of ``net``) becomes an exponential moving average of
    its weights, decay cfg.ema_decay per optimizer step. ``on_iteration(row, net, optimizer)`` runs
    after each iteration; True stops training there.
    ``cfg.compile``: the forward passes run through ``torch.compile(net)`` (a recurrent network's
    ``step`` and ``sequence`` are not compiled).
    A recurrent ``net`` (ConvPolicy(core="gru")) carries its memory through the rollout; the
    update replays each minibatch's games over the whole rollout from the memory they had at
    its start (minibatches are sets of games, not of ticks).
    """
    opponents, seats = list(opponents), list(learner_seats)
    check_seats(env.n_players, seats, opponents)
    if cfg.kl_coef and reference is None:
        raise ValueError("kl_coef > 0 needs a reference policy: train(..., reference=net)")
    if cfg.ema_decay and ema_net is None:
        raise ValueError("ema_decay > 0 needs the average's network: train(..., ema_net=copy.deepcopy(net))")
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed + start_iteration)
    net.to(device).train()
    if reference is not None:
        reference = reference.to(device).eval()
    optimizer, lr_scales, value_only = make_optimizer(net, cfg, optimizer_state)
    N = env.n_envs * len(seats)  # learner samples per step: env-major, seat-minor
    carry, buf = start_rollout(env, net, reference, cfg, seats, start_iteration)
    model = compiled(net) if cfg.compile else net
    history = []
    progress_bar = tqdm(range(start_iteration + 1, cfg.iterations + 1), desc=desc, disable=not progress, leave=False)
    for iteration in progress_bar:
        start = time.perf_counter()
        lr = learning_rate(cfg, iteration)
        for group, scale in zip(optimizer.param_groups, lr_scales):
            group["lr"] = lr * scale
        scores, game_returns = collect_rollout(env, model, cfg, seats, opponents, reward_fn, reference, carry, buf)
        advantages, returns = rollout_advantages(model, cfg, seats, carry, buf)
        step_cfg = dataclasses.replace(cfg, ent_coef=entropy_coef(cfg, iteration)) if cfg.anneal_ent else cfg
        stats = update(model, optimizer, step_cfg, buf, advantages, returns, iteration <= cfg.critic_warmup,
                       value_only, ema_net)
        row = log_row(iteration, cfg.n_steps * N, time.perf_counter() - start, lr, stats, buf, returns, scores,
                      game_returns)
        history.append(row)
        progress_bar.set_postfix(win=f"{row['win_rate']:.2f}", ent=f"{row['entropy']:.2f}")
        if log_path is not None:
            write_csv(log_path, history)
        if on_iteration is not None and on_iteration(row, net, optimizer):
            break
    return history


# --------------------------------------------------------------------------- behavioural cloning


def game_streams(sequences: torch.Tensor, idx: torch.Tensor, lanes: int, window: int,
                 generator: torch.Generator | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Lay the games of samples ``idx`` out for a recurrent network, as truncated backpropagation
    through time does for text: the games (``sequences`` ids, samples of one game in time order),
    shuffled by ``generator`` when given, are concatenated into ``lanes`` streams of about equal
    length, which are cut into windows of ``window`` ticks. Returns per window (index (W, lanes)
    long sample indices, -1 past a stream's end; starts (W, lanes) bool, a game's first tick);
    a memory carried from window to window sees every game whole, from its start."""
    ids = sequences[idx]
    order = torch.argsort(ids, stable=True)  # each game contiguous, its ticks kept in time order
    idx, ids = idx[order], ids[order]
    games = list(torch.split(idx, torch.unique_consecutive(ids, return_counts=True)[1].tolist()))
    if generator is not None:
        games = [games[i] for i in torch.randperm(len(games), generator=generator)]
    streams, lengths = [[] for _ in range(lanes)], [0] * lanes
    for game in games:
        lane = lengths.index(min(lengths))
        streams[lane].append(game)
        lengths[lane] += len(game)
    T = max(lengths)
    index = torch.full((T, lanes), -1, dtype=torch.long)
    starts = torch.zeros((T, lanes), dtype=torch.bool)
    for lane, stream in enumerate(streams):
        t = 0
        for game in stream:
            index[t:t + len(game), lane], starts[t, lane] = game, True
            t += len(game)
    return list(zip(index.split(window), starts.split(window)))


def held_out_split(M: int, val_fraction: float, groups: torch.Tensor | None, generator: torch.Generator
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(training indices, held-out indices) of M samples: a random ``val_fraction`` of them, or with
    ``groups`` (M,) that fraction of the groups (at least one group held out when there are two or more)."""
    if groups is None:
        order = torch.randperm(M, generator=generator)
        n_val = int(M * val_fraction)
        return order[n_val:], order[:n_val]
    names = torch.unique(groups)
    n_held = max(1, int(len(names) * val_fraction)) if len(names) > 1 else 0  # early stopping needs one
    held = names[torch.randperm(len(names), generator=generator)[:n_held]]
    is_val = torch.isin(groups, held)
    return torch.nonzero(~is_val).squeeze(1), torch.nonzero(is_val).squeeze(1)


def imitate(net: nn.Module, obs: torch.Tensor, action_mask: torch.Tensor, actions: torch.Tensor, *,
            value_targets: torch.Tensor | None = None, vf_coef: float = 0.5,
            epochs: int = 10, batch_size: int = 256, lr: float = 1e-3, val_fraction: float = 0.1,
            groups: torch.Tensor | None = None, sequences: torch.Tensor | None = None, window: int = 32,
            patience: int | None = None, seed: int = 0, device: str = "cpu", precision: str = "fp32",
            desc: str = "imitate", progress: bool = True) -> dict:
    """Behavioural cloning: minimise cross-entropy of the masked policy on expert actions.

    obs (M, *obs_shape), action_mask (M, A) bool, actions (M,) long (each legal under its mask).
    With ``value_targets`` (M,) (the expert's discounted returns), the value head is fitted to
    them too (``vf_coef`` x mean squared error), so that PPO starts from the clone with a critic
    that already knows the game instead of advantages that are pure noise.
    A seeded ``val_fraction`` of the samples is held out, or with ``groups`` (M,) (e.g. the game of
    each sample, whose consecutive states look alike) that fraction of the groups. With
    ``patience``, the held-out loss is measured after every epoch, training stops once it has not
    improved for ``patience`` epochs, and the best epoch's weights are kept (early stopping).
    A recurrent ``net`` needs ``sequences`` (M,): the id of the game (as one seat saw it) each
    sample belongs to, its samples in time order; it learns on ``game_streams`` of
    batch_size // window games side by side, ``window`` ticks at a time, its memory carried
    through every game (the held-out games too). Held-out groups are then whole sequences.
    Returns dict(train_loss, val_loss, val_accuracy, val_value_mse, epochs, best_epoch), the
    held-out figures of the weights returned (NaN when nothing is held out).
    """
    M = len(actions)
    if not (len(obs) == len(action_mask) == M) or M == 0:
        raise ValueError(f"imitate needs equally many observations, masks and actions, got "
                         f"{len(obs)}, {len(action_mask)}, {M}")
    if value_targets is not None and value_targets.shape != (M,):
        raise ValueError(f"imitate: value_targets must have shape ({M},), got {tuple(value_targets.shape)}")
    recurrent = memory_size(net) > 0
    if recurrent and (sequences is None or sequences.shape != (M,)):
        raise ValueError(f"imitate: a recurrent network needs sequences of shape ({M},) (the game of each "
                         f"sample, in time order), got {None if sequences is None else tuple(sequences.shape)}")
    if not action_mask.gather(1, actions.long()[:, None]).all():
        raise ValueError("imitate: some expert actions are illegal under their action mask")
    generator = torch.Generator().manual_seed(seed)
    train_idx, val_idx = held_out_split(M, val_fraction, sequences if groups is None and recurrent else groups,
                                        generator)
    n_val = len(val_idx)
    torch.manual_seed(seed)
    net.to(device).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    lanes = max(1, batch_size // window)

    def batches(idx: torch.Tensor, shuffle: bool):
        """Yields (sample indices (n,), a function of the memory giving (logits (n, A), value (n,),
        memory)): shuffled minibatches of samples, or for a recurrent net its windows in order."""
        if not recurrent:
            for mb in (idx[torch.randperm(len(idx), generator=generator)] if shuffle else idx).split(batch_size):
                yield mb, lambda memory, mb=mb: (*net(obs[mb].to(device)), None)
            return
        for index, starts in game_streams(sequences, idx, lanes, window, generator if shuffle else None):
            valid = index >= 0
            def forward(memory, index=index, starts=starts, valid=valid):
                o = obs[index.clamp(min=0)].to(device)
                memory = torch.zeros(lanes, net.memory_size, device=device) if memory is None else memory
                logits, value, memory = net.sequence(o, memory, starts.to(device))
                return logits[valid.to(device)], value[valid.to(device)], memory
            yield index[valid], forward

    def losses(mb: torch.Tensor, forward, memory):
        """Summed cross-entropy, correct predictions, summed squared value error over mb, memory after."""
        m, a = action_mask[mb].to(device), actions[mb].to(device).long()
        with autocast(precision, device):
            logits, value, memory = forward(memory)
        log_probs = masked_log_probs(logits, m)
        value_se = (torch.zeros((), device=device) if value_targets is None
                    else ((value - value_targets[mb].to(device)) ** 2).sum())
        return F.nll_loss(log_probs, a, reduction="sum"), (log_probs.argmax(-1) == a).sum(), value_se, memory

    def held_out() -> dict:
        nan = float("nan")
        if not n_val:
            return dict(val_loss=nan, val_accuracy=nan, val_value_mse=nan)
        net.eval()
        sums, memory = [], None
        with torch.no_grad():
            for mb, forward in batches(val_idx, shuffle=False):
                *s, memory = losses(mb, forward, memory)
                sums.append(s)
        net.train()
        return dict(val_loss=sum(s[0].item() for s in sums) / n_val, val_accuracy=sum(s[1].item() for s in sums) / n_val,
                    val_value_mse=nan if value_targets is None else sum(s[2].item() for s in sums) / n_val)

    train_loss, best, epoch = float("nan"), None, 0
    for epoch in tqdm(range(1, epochs + 1), desc=desc, disable=not progress, leave=False):
        total, memory = 0.0, None
        for mb, forward in batches(train_idx, shuffle=True):
            loss, _, value_se, memory = losses(mb, forward, memory)
            optimizer.zero_grad()
            ((loss + vf_coef * value_se) / max(len(mb), 1)).backward()
            optimizer.step()
            memory = None if memory is None else memory.detach()  # truncated backpropagation through time
            total += loss.item()
        train_loss = total / max(len(train_idx), 1)
        if patience is not None and n_val:
            scores = held_out()
            if best is None or scores["val_loss"] < best[1]["val_loss"]:
                best = (epoch, dict(scores, train_loss=train_loss), copy.deepcopy(net.state_dict()))
            elif epoch - best[0] > patience:
                break
    if best is not None:
        net.load_state_dict(best[2])
        return dict(best[1], epochs=epoch, best_epoch=best[0])
    return dict(train_loss=train_loss, **held_out(), epochs=epoch, best_epoch=epoch)


# --------------------------------------------------------------------------- files and checkpoints

CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint file that exists but cannot be used; the message names file and problem."""


def atomic_write(path: str | Path, write: Callable[[io.BufferedWriter], None]) -> None:
    """Write via a temp file in the same folder, then os.replace: readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private; results are for sharing
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_bytes_if_changed(path: str | Path, data: bytes) -> bool:
    """Write ``data`` atomically unless the file already holds exactly these bytes; True if written."""
    path = Path(path)
    if path.is_file() and path.read_bytes() == data:
        return False
    atomic_write(path, lambda f: f.write(data))
    return True


def write_csv(path: str | Path, rows: list[dict]) -> None:
    """Rows of equal keys -> CSV file, atomically."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(path, lambda f: f.write(text.getvalue().encode()))


def save_checkpoint(path: str | Path, net: nn.Module, metadata: dict) -> None:
    """Save ``net`` (a registered class with ``.kwargs``) and plain-data ``metadata``
    (config, seed, iterations, metrics) so load_checkpoint can rebuild it anywhere."""
    name = type(net).__name__
    if NETWORKS.get(name) is not type(net):
        raise ValueError(f"{name} is not a registered network class; decorate it with @register_network")
    state = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    checkpoint = dict(format_version=CHECKPOINT_FORMAT, network_class=name, network_kwargs=dict(net.kwargs),
                      state_dict=state, metadata=metadata)
    atomic_write(path, lambda f: torch.save(checkpoint, f))


def load_error_reason(error: Exception) -> str:
    """What torch.load found, without its advice: for a file the safe unpickler refuses, torch
    suggests retrying with weights_only=False, which would run the file's code."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    kept = [line for line in lines if "weights_only" not in line and "documentation" not in line]
    return " ".join(kept or lines[:1] or [type(error).__name__]).replace("WeightsUnpickler error: ", "")


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex): names exactly which checkpoint a result was made from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def remove_stale_temp_files(folder: str | Path, older_than: float = 300.0) -> list[Path]:
    """Delete the temp files that a killed atomic_write left in ``folder`` (and its subfolders): those
    untouched for ``older_than`` seconds, so that another command's write in progress is left alone."""
    now = time.time()
    stale = [p for p in Path(folder).rglob(".*.tmp") if p.is_file() and now - p.stat().st_mtime > older_than] \
        if Path(folder).is_dir() else []
    for p in stale:
        p.unlink()
    return stale


def load_checkpoint(path: str | Path, expected_class: str | None = None,
                    device: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild the network saved at ``path``; returns (net, metadata).

    Raises FileNotFoundError when the file is missing and CheckpointError when it is not
    a readable checkpoint, has another format version, names an unknown or unexpected
    class, or its weights do not fit the class built from its kwargs.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint ({load_error_reason(e)})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format_version") != CHECKPOINT_FORMAT:
        found = checkpoint.get("format_version") if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise CheckpointError(f"checkpoint {path} has format version {found!r}, expected {CHECKPOINT_FORMAT}")
    name = checkpoint.get("network_class")
    if name not in NETWORKS:
        raise CheckpointError(f"checkpoint {path} holds unknown network class {name!r} "
                              f"(known: {sorted(NETWORKS)})")
    if expected_class is not None and name != expected_class:
        raise CheckpointError(f"checkpoint {path} holds a {name}, expected a {expected_class}")
    try:
        net = NETWORKS[name](**checkpoint["network_kwargs"])
        net.load_state_dict(checkpoint["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path} does not fit {name}: {e}") from None
    return net.to(device), checkpoint.get("metadata", {})


def load_plain(path: str | Path, what: str) -> dict:
    """A plain dict of tensors and numbers saved with torch.save (never code: weights_only), or a
    CheckpointError naming ``what`` the file should have been."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path} is corrupt or not a {what} ({load_error_reason(e)})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} is not a {what}")
    return data


# --------------------------------------------------------------------------- command line helpers


def config_parser(config_cls, description: str, parser: argparse.ArgumentParser | None = None,
                  only_given: bool = False, help_groups: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """An argparse parser with one ``--flag-name`` per field of the dataclass ``config_cls``
    (bools as --flag / --no-flag, Optional[x] as x), help from each field's metadata, grouped
    by its ``group`` metadata. ``only_given``: the parsed namespace holds only the flags given
    (so a preset such as --quick can fill in the rest without overriding them). ``help_groups``:
    --help lists only the flags of these groups (the others are still accepted)."""
    parser = parser or argparse.ArgumentParser(description=description)
    hints = typing.get_type_hints(config_cls)
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in dataclasses.fields(config_cls):
        kind = hints[f.name]
        args = typing.get_args(kind)
        if type(None) in args:  # Optional[x]
            kind = next(a for a in args if a is not type(None))
        group_name = f.metadata.get("group")
        shown = help_groups is None or group_name in help_groups
        target = parser if group_name is None or not shown else groups.setdefault(
            group_name, parser.add_argument_group(group_name))
        flag = "--" + f.name.replace("_", "-")
        extra = dict(choices=f.metadata["choices"]) if "choices" in f.metadata else {}
        if "alone" in f.metadata:  # the flag may be given without a value: then it is alone()'s
            extra.update(nargs="?", const=f.metadata["alone"]())
        default = argparse.SUPPRESS if only_given else f.default
        help_text = f.metadata.get("help", "")
        if "(default:" not in help_text:  # a help text may say what its default means in its own words
            help_text += f" (default: {f.default})"
        help_text = help_text if shown else argparse.SUPPRESS
        if kind is bool:
            target.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        else:
            metavar = None if "choices" in extra else kind.__name__.upper()
            target.add_argument(flag, type=kind, default=default, help=help_text, metavar=metavar, **extra)
    return parser


def parse_config(config_cls, argv: Sequence[str] | None, description: str = ""):
    """Parse ``argv`` into a ``config_cls`` instance (argparse exits with a message on bad flags)."""
    return config_cls(**vars(config_parser(config_cls, description).parse_args(argv)))


def check_device(device: str) -> torch.device:
    """The torch device named by ``--device``, or a ValueError that says why it cannot be used."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {device!r} is not a torch device; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available "
                         f"({'this torch build is CPU-only' if torch.version.cuda is None else 'no GPU found'})")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) found")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {device}: only cpu and cuda are supported")
    return dev


# --------------------------------------------------------------------------- benchmark


@dataclass
class BenchConfig:
    n_envs: int = field(default=64, metadata={"help": "parallel 12x12 self-play games"})
    n_steps: int = field(default=32, metadata={"help": "steps per env per rollout"})
    iterations: int = field(default=4, metadata={"help": "timed PPO iterations (after one warm-up)"})
    channels: int = field(default=32, metadata={"help": "ConvPolicy width"})
    n_head: int = field(default=1, metadata={"help": "ConvPolicy's head depth: conv layers of each head (the "
                                                    "pipeline's clone has 2)"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})
    seed: int = field(default=1, metadata={"help": "seed"})
    precision: str = field(default="both", metadata={"help": "fp32, bf16, or both in turn",
                                                      "choices": [*PRECISIONS, "both"]})
    memory: bool = field(default=False, metadata={"help": "observations with the memory planes (31 instead of 18)"})
    core: str = field(default="none", metadata={"help": "ConvPolicy's core: none, or gru (a memory through the game)",
                                                "choices": list(CORES)})
    compile: bool = field(default=False, metadata={"help": "torch.compile the network (inductor) in both loops"})


def flops_per_sample(net: nn.Module, obs: torch.Tensor) -> float:
    """Multiply-adds x 2 of one forward pass per board, counted over every Conv2d and Linear layer
    of ``net`` on ``obs`` (B, C, H, W): (output elements) x (inputs per output) x 2, divided by B.
    A PPO update costs about 3x this per sample and pass (forward, and backward's two products)."""
    total = [0.0]

    def count(module, inputs, output):
        if isinstance(module, nn.Conv2d):
            per_output = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
        else:
            per_output = module.in_features
        total[0] += 2.0 * output.numel() * per_output

    hooks = [m.register_forward_hook(count) for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    try:
        with torch.no_grad():
            policy_step(net, obs)
    finally:
        for h in hooks:
            h.remove()
    return total[0] / len(obs)


def matmul_peak(precision: str, device: str | torch.device, n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of an n x n matmul in ``precision`` on this device and thread count: the measured
    peak the network's passes are compared against."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    times = []
    for _ in range(repeats + 1):
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        a @ b
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return 2.0 * n ** 3 / float(np.median(times[1:]))


def bench(cfg: BenchConfig, precision: str = "fp32") -> dict:
    """End-to-end PPO self-play samples/s on 12x12 generals beside the network-only bound:
    the same network's rollout forward passes and update forward+backward passes on the
    same batch sizes and real observations. The two are timed alternately, one PPO
    iteration then one bound iteration, so load from other processes hits both alike;
    medians after one warm-up round of each."""
    import generals_env  # the benchmark is about the generals loop; RPS is too small to matter

    def timed(fn) -> float:
        if cfg.device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if cfg.device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - start

    device = torch.device(cfg.device)
    env = generals_env.GeneralsEnv(cfg.n_envs, height=12, width=12, n_players=2, seed=cfg.seed, memory=cfg.memory)
    torch.manual_seed(cfg.seed)
    model = ConvPolicy(env.n_channels, channels=cfg.channels, n_head=cfg.n_head, core=cfg.core).to(device)
    net = compiled(model) if cfg.compile else model  # the first call of each batch shape compiles
    ppo_cfg = PPOConfig(seed=cfg.seed, device=cfg.device, iterations=1, n_steps=cfg.n_steps, precision=precision)
    samples = cfg.n_steps * cfg.n_envs * 2
    minibatch = samples // ppo_cfg.n_minibatches

    obs, info = env.reset(seed=cfg.seed)
    for _ in range(20):  # a few ticks in, so the planes are not all empty
        obs, _, _, _, info = env.step(np.full((cfg.n_envs, 2), generals_env.pass_action(12, 12)))
    step_obs = torch.as_tensor(obs, device=device).flatten(0, 1)
    step_mask = torch.as_tensor(info["action_mask"], device=device).flatten(0, 1)
    reps = -(-minibatch // len(step_obs))
    mb_obs, mb_mask = step_obs.repeat(reps, 1, 1, 1)[:minibatch], step_mask.repeat(reps, 1)[:minibatch]
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-4)

    def network_only():
        memory = None
        with torch.no_grad():
            for _ in range(cfg.n_steps):
                with autocast(precision, device):
                    logits, _, memory = policy_step(net, step_obs, memory)
                sample_actions(masked_log_probs(logits, step_mask))
        for _ in range(ppo_cfg.update_epochs * ppo_cfg.n_minibatches):
            with autocast(precision, device):
                if memory_size(net):  # the same boards replayed as (ticks, games), as the update does
                    games = len(mb_obs) // cfg.n_steps
                    logits, value, _ = net.sequence(mb_obs[:games * cfg.n_steps].view(cfg.n_steps, games, *obs.shape[2:]),
                                                    torch.zeros(games, memory_size(net), device=device),
                                                    torch.zeros(cfg.n_steps, games, dtype=torch.bool, device=device))
                    logits, value = logits.flatten(0, 1), value.flatten()
                    mask = mb_mask[:games * cfg.n_steps]
                else:
                    logits, value = net(mb_obs)
                    mask = mb_mask
            loss = masked_log_probs(logits, mask).mean() + value.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

    ppo_times, bound_times = [], []
    for _ in tqdm(range(cfg.iterations + 1), desc=f"bench {precision}: PPO iteration, then the bound"):
        ppo_times.append(timed(lambda: train(env, net, ppo_cfg, learner_seats=(0, 1), progress=False)))
        bound_times.append(timed(network_only))
    end_to_end = samples / float(np.median(ppo_times[1:]))
    bound = samples / float(np.median(bound_times[1:]))
    # per sample: one rollout forward pass, and update_epochs passes of forward + backward (3x)
    flops = flops_per_sample(model, step_obs[:8]) * (1 + 3 * ppo_cfg.update_epochs)
    peak = matmul_peak(precision, device)
    return dict(end_to_end_samples_per_s=end_to_end, network_bound_samples_per_s=bound,
                fraction_of_bound=end_to_end / bound, flops_per_sample=flops,
                network_flops_per_s=flops * bound, matmul_peak_flops_per_s=peak,
                n_envs=cfg.n_envs, n_steps=cfg.n_steps,
                batch=samples, minibatch=minibatch, device=cfg.device, threads=torch.get_num_threads(),
                precision=precision)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "bench":
        print("usage: python ppo.py bench [flags]   (ppo.py is a library; csp.py and hasp.py train)")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    cfg = parse_config(BenchConfig, argv[1:], "Time PPO self-play on 12x12 generals against the network-only bound.")
    try:
        check_device(cfg.device)
        precisions = PRECISIONS if cfg.precision == "both" else (cfg.precision,)
        chosen = [resolve_precision(p, cfg.device) for p in precisions]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for precision in dict.fromkeys(chosen):
        result = bench(cfg, precision)
        print(f"{precision}{', compiled' if cfg.compile else ''}, {'memory' if cfg.memory else 'classic'} planes, "
              f"width {cfg.channels}, head depth {cfg.n_head}, core {cfg.core}: end to end "
              f"{result['end_to_end_samples_per_s']:.0f} samples/s, network-only bound "
              f"{result['network_bound_samples_per_s']:.0f} samples/s, ratio {result['fraction_of_bound']:.0%} "
              f"(batch {result['batch']}, minibatch {result['minibatch']}, {result['device']}, "
              f"{result['threads']} threads); {result['flops_per_sample'] / 1e6:.1f} MFLOP per sample, the network "
              f"passes at {result['network_flops_per_s'] / 1e9:.1f} GFLOP/s against a {precision} matmul's "
              f"{result['matmul_peak_flops_per_s'] / 1e9:.0f} GFLOP/s "
              f"({result['network_flops_per_s'] / result['matmul_peak_flops_per_s']:.1%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
