"""The networks of the project, the agents that play them, and their checkpoints.

Owns: the generals ConvPolicy (its trunks and recurrent core), HASP's MetaPolicy and
MixturePolicy, the RPS networks (MLPPolicy, TablePolicy, SymmetricPolicy), the masked
categorical every policy samples from, precision and compilation choices, the agents that play
a seat of ``generals_env`` from a network (PolicyAgent, PoolAgent, HASPAgent), and checkpoints:
plain dicts saved atomically, loaded with ``torch.load(weights_only=True)``, checked.

Imports only the environments: never ppo.py, the pipeline or a stage.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn as nn

import rps_env
from generals_env import MEMORY_PLANES, N_CHANNELS, OBS_PLANES, Agent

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


def write_if_changed(path: str | Path, data: bytes) -> bool:
    """Write ``data`` to ``path`` atomically unless the file already holds exactly it (its
    timestamp then stays, so "unchanged" means untouched); True if written."""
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
                      state_dict=state, metadata=metadata, tensor_sha256=tensor_digest(state))
    atomic_write(path, lambda f: torch.save(checkpoint, f))


def tensor_digest(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of a state dict's names, dtypes, shapes and bytes: what a checkpoint's weights must
    still hash to when it is loaded (a flipped byte inside a tensor unzips and loads without it)."""
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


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
    recorded = checkpoint.get("tensor_sha256")   # checkpoints saved before it carry none
    if recorded is not None and recorded != tensor_digest(checkpoint.get("state_dict", {})):
        raise CheckpointError(f"checkpoint {path} is corrupt: its weights do not hash to the digest they were saved "
                              f"with")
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
