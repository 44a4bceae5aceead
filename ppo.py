"""PPO on batched multi-player environments, shared by iterated RPS and generals.

Read top to bottom, this file is the whole algorithm, in the order CleanRL's ``ppo.py`` tells
it: PPOConfig (and ``config_of``, the one place a stage's flags become one), the rollout (the
learner's seats, the frozen opponents in the others), GAE, the clipped-surrogate loss and the
update, then ``train``, the loop that runs them; then behavioural cloning (``imitate``), the
warm start every generals policy starts from. The networks, the masked categorical they sample
from, the agents and checkpoints are nets.py's; nothing runs at import; ``python
bench/ppo_speed.py`` times the generals training loop against its network-only bound. Imports
the environments, nets.py and options.py: never the pipeline or a stage.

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

import copy
import dataclasses
import math
import time
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from generals_env import Agent
from nets import (PRECISIONS, autocast, entropy, kl_divergence, masked_log_probs, memory_size, policy_step,
                  sample_actions, write_csv)
from options import option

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


PPO_ROLES = {"ppo": "ppo", "hasp": "hasp_ppo"}  # whose PPO -> the option() tag a stage's field names its setting by


def config_of(cfg, role: str = "ppo", **derived) -> PPOConfig:
    """The one place a stage's PPOConfig is built. Each field of the stage's config ``cfg`` declares
    the PPO setting it feeds with a tag of its option(): ``ppo="lr"`` for the policies a stage trains,
    ``hasp_ppo="lr"`` for HASP's high-level policy (``role="hasp"``); the other settings keep
    PPOConfig's defaults. ``derived``: what the stage computes (the seed, the budget after --scale,
    whether it compiles), over the tagged values. A ``target_kl`` of 0 is no early stop (None)."""
    tag = PPO_ROLES[role]
    given = {f.metadata[tag]: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if tag in f.metadata}
    given.update(derived)
    unknown = sorted(set(given) - {f.name for f in dataclasses.fields(PPOConfig)})
    if unknown:
        raise TypeError(f"{type(cfg).__name__} names PPO settings PPOConfig does not have: {', '.join(unknown)}")
    if given.get("target_kl") == 0:
        given["target_kl"] = None
    return PPOConfig(**given)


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
