"""Counter Self-Play (paper section 3.2) and the conventional self-play baseline.

    python csp.py --game rps        # iterated RPS, section 4.2 (about a minute on 2 CPU cores)
    python csp.py --game generals   # generals.io 12x12, section 4.3 (see GeneralsConfig)
    python csp.py                   # both games in turn, RPS first

RPS: sub-policy 0 is the scripted ``repeat``; sub-policy i is a freshly initialised
MLPPolicy trained with PPO only against the frozen sub-policy i-1 for a fixed number of
iterations, so sub-policies differ in style, not strength. The self-play baseline trains
one network in both seats with the same budget, once per seed. Checkpoints
``csp_<i>.pt`` and ``selfplay_<seed>.pt`` go to the run directory with per-iteration CSV
logs under ``logs/``; a rerun keeps every checkpoint whose stored config matches.

Generals: FloBot demonstrations, behavioural cloning into ConvPolicy (``bc.pt``), the seed
sub-policy trained by self-play with an achievement reward for land on the top half
(``csp_0.pt``), Counter Self-Play from the BC weights each time with the paper's reward only
(``csp_1.pt`` ...), held-out test agents with other achievement rewards (``heldout_*.pt``),
the self-play baseline (``selfplay_<seed>.pt``) and the diversity test of Table 3. Every stage
is skipped when its file holds a result of the same training config (``--force`` retrains).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

import flobot
import generals_env
import ppo
import rps_env


@dataclass
class RPSConfig:
    run_dir: str = field(default="runs/rps", metadata={"help": "where checkpoints and logs go"})
    seed: int = field(default=0, metadata={"help": "sub-policy i trains with seed+i, self-play seed k with seed+k"})
    n_subpolicies: int = field(default=10, metadata={"help": "sub-policies, counting the scripted repeat as 0"})
    selfplay_seeds: int = field(default=3, metadata={"help": "self-play baseline runs"})
    iterations: int = field(default=150, metadata={"help": "PPO iterations per policy (the same for every policy)"})
    n_envs: int = field(default=128, metadata={"help": "games per rollout step"})
    n_steps: int = field(default=2, metadata={"help": "rollout steps per env (one game = 2 steps)"})
    lr: float = field(default=5e-3, metadata={"help": "Adam learning rate, annealed linearly"})
    ent_coef: float = field(default=0.01, metadata={"help": "entropy bonus"})
    network: str = field(default="symmetric", metadata={
        "help": "symmetric: rps_env.SymmetricPolicy; mlp: plain ppo.MLPPolicy", "choices": ["symmetric", "mlp"]})
    hidden: int = field(default=64, metadata={"help": "hidden width of the policy MLP"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})
    threads: int = field(default=1, metadata={"help": "torch CPU threads (1 is fastest for these tiny nets)"})
    force: bool = field(default=False, metadata={"help": "retrain even when a matching checkpoint exists"})
    progress: bool = field(default=True, metadata={"help": "show tqdm progress bars"})

    def training_key(self) -> dict:
        """The fields that decide what a checkpoint contains (not where or how fast it was made)."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if k not in ("run_dir", "device", "threads", "force", "progress")}


def cached_stage(path: Path, key: dict, force: bool, build: Callable[[], tuple[nn.Module, dict]]) -> tuple[nn.Module, bool]:
    """Load ``path`` if it holds a checkpoint made with ``key``, else build() and save it.

    build() -> (net, metadata). Returns (net, rebuilt). A checkpoint that is corrupt or was
    made with another config is retrained, with a note saying why.
    """
    if not force and path.exists():
        try:
            net, metadata = ppo.load_checkpoint(path)
            if metadata.get("key") == key:
                return net, False
            print(f"{path}: made with another config, retraining")
        except ppo.CheckpointError as e:
            print(f"{e}; retraining")
    net, metadata = build()
    ppo.save_checkpoint(path, net, {**metadata, "key": key})
    return net, True


def rps_ppo_config(cfg: RPSConfig, seed: int) -> ppo.PPOConfig:
    return ppo.PPOConfig(seed=seed, device=cfg.device, iterations=cfg.iterations, n_steps=cfg.n_steps,
                         lr=cfg.lr, ent_coef=cfg.ent_coef)


def train_rps_policy(cfg: RPSConfig, seed: int, opponent: nn.Module | None, log_path: Path,
                     desc: str) -> tuple[nn.Module, dict]:
    """A freshly initialised network trained by PPO against the frozen ``opponent`` (None: self-play)."""
    torch.manual_seed(seed)
    net = (rps_env.SymmetricPolicy(cfg.hidden) if cfg.network == "symmetric"
           else ppo.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, cfg.hidden))
    ppo_cfg = rps_ppo_config(cfg, seed)
    if opponent is None:
        seats, opponents = (0, 1), {}
    else:
        seats, opponents = (0,), {1: ppo.PolicyAgent(opponent, cfg.device)}
    history = ppo.train(rps_env.RPSEnv(cfg.n_envs), net, ppo_cfg, learner_seats=seats, opponents=opponents,
                        log_path=log_path, desc=desc, progress=cfg.progress)
    metadata = dict(config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed,
                    iterations=cfg.iterations, metrics=history[-1])
    return net.cpu(), metadata


def run_rps(argv: list[str]) -> None:
    cfg = ppo.parse_config(RPSConfig, argv, "Counter Self-Play and self-play on iterated RPS.")
    if cfg.n_subpolicies < 2 or cfg.selfplay_seeds < 0 or cfg.iterations < 1:
        raise ValueError("need --n-subpolicies >= 2, --selfplay-seeds >= 0 and --iterations >= 1")
    torch.set_num_threads(cfg.threads)
    run_dir, key = Path(cfg.run_dir), cfg.training_key()

    repeat = rps_env.TablePolicy.of(rps_env.scripted_table("repeat"))
    previous, rebuilt = cached_stage(run_dir / "csp_0.pt", key, cfg.force,
                                     lambda: (repeat, dict(config=dataclasses.asdict(cfg), scripted="repeat")))
    print("csp_0: scripted repeat")
    for i in range(1, cfg.n_subpolicies):
        against = previous
        # a retrained predecessor invalidates everything trained against it
        net, rebuilt = cached_stage(run_dir / f"csp_{i}.pt", key, cfg.force or rebuilt, lambda: train_rps_policy(
            cfg, cfg.seed + i, against, run_dir / "logs" / f"csp_{i}.csv", f"csp_{i} vs csp_{i - 1}"))
        win = rps_env.win_rate(rps_env.network_table(net), rps_env.network_table(against))
        print(f"csp_{i}: win rate {win:.1%} against csp_{i - 1} (exact){'' if rebuilt else ', kept from last run'}")
        previous = net

    for k in range(cfg.selfplay_seeds):
        seed = cfg.seed + k
        net, rebuilt = cached_stage(run_dir / f"selfplay_{seed}.pt", key, cfg.force, lambda: train_rps_policy(
            cfg, seed, None, run_dir / "logs" / f"selfplay_{seed}.csv", f"self-play seed {seed}"))
        exploit = rps_env.exploitability(rps_env.network_table(net))
        print(f"selfplay_{seed}: exploitability {exploit:.3f} (exact){'' if rebuilt else ', kept from last run'}")


# =========================================================================== generals.io

@dataclass
class GeneralsConfig:
    run_dir: str = field(default="runs/generals", metadata={"help": "where checkpoints, logs and results go"})
    seed: int = field(default=0, metadata={"help": "seeds maps, demonstrations, networks and evaluation"})
    quick: bool = field(default=False, metadata={"help": "tiny budgets: every stage end to end in minutes (a smoke test)"})
    scale: float = field(default=1.0, metadata={"help": "multiplies every training budget (iterations, demonstration games)"})
    max_ticks: int = field(default=400, metadata={"help": "game length cap in ticks; a game still running is a draw"})
    channels: int = field(default=32, metadata={"help": "ConvPolicy width"})
    n_shared: int = field(default=3, metadata={"help": "conv layers shared by policy and value (the paper: 3)"})
    n_head: int = field(default=2, metadata={"help": "conv layers of each head"})
    demo_games: int = field(default=300, metadata={"help": "FloBot vs FloBot demonstration games (both seats recorded)"})
    demo_random_games: int = field(default=100, metadata={
        "help": "FloBot vs random-mover demonstration games (FloBot's seat recorded)"})
    bc_epochs: int = field(default=4, metadata={"help": "behavioural cloning epochs"})
    bc_lr: float = field(default=1e-3, metadata={"help": "behavioural cloning learning rate"})
    bc_value_coef: float = field(default=0.0, metadata={
        "help": "weight of fitting the value head to FloBot's returns during BC (0: policy only)"})
    n_envs: int = field(default=32, metadata={"help": "games per PPO rollout step"})
    n_steps: int = field(default=64, metadata={"help": "PPO rollout steps per game"})
    iterations: int = field(default=80, metadata={"help": "PPO iterations per policy (every policy gets the same)"})
    update_epochs: int = field(default=2, metadata={
        "help": "PPO passes over each rollout (on a CPU, 2 run at 1.7x the samples/s of 4)"})
    lr: float = field(default=3e-4, metadata={"help": "PPO Adam learning rate, annealed linearly"})
    ent_coef: float = field(default=0.003, metadata={"help": "PPO entropy bonus"})
    n_subpolicies: int = field(default=6, metadata={"help": "CSP generations after the seed sub-policy (the paper: 6)"})
    step_penalty: float = field(default=0.005, metadata={"help": "the paper's reward per tick that ends no game"})
    gamma: float = field(default=0.995, metadata={"help": "discount (PPO, and the value targets of the BC warm start)"})
    achievement_coef: float = field(default=0.1, metadata={"help": "achievement bonus per tile gained in the rewarded area"})
    selfplay_seeds: int = field(default=3, metadata={"help": "self-play baseline runs"})
    selfplay_bc_weight: float = field(default=0.2, metadata={"help": "share of self-play games against the FloBot imitator"})
    curve_rounds: int = field(default=0, metadata={
        "help": "extra self-play rounds for seed 0 beyond the baseline's, which extend hasp.py's budget curve "
                "against FloBot (the baseline checkpoints keep their budget)"})
    eval_games: int = field(default=200, metadata={"help": "games per evaluated pair (seats alternated)"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})
    threads: int = field(default=2, metadata={"help": "torch CPU threads"})
    force: bool = field(default=False, metadata={"help": "retrain even when a matching checkpoint exists"})
    progress: bool = field(default=True, metadata={"help": "show tqdm progress bars"})

    def resolved(self) -> "GeneralsConfig":
        """The budgets actually used: --quick replaces them by tiny ones (and one torch thread: the
        nets are tiny, and spare threads only spin), --scale multiplies them."""
        cfg = dataclasses.replace(self)
        if cfg.quick:
            cfg = dataclasses.replace(cfg, max_ticks=150, channels=8, n_head=1, demo_games=4, demo_random_games=2,
                                      bc_epochs=1, n_envs=8, n_steps=16, iterations=2, n_subpolicies=3,
                                      selfplay_seeds=1, eval_games=8, threads=1)
        if cfg.scale != 1.0:
            cfg = dataclasses.replace(cfg, iterations=max(1, round(cfg.iterations * cfg.scale)),
                                      demo_games=max(1, round(cfg.demo_games * cfg.scale)),
                                      demo_random_games=round(cfg.demo_random_games * cfg.scale))
        return cfg

    def stage_key(self, fields: tuple) -> dict:
        """The config fields a stage's result depends on: a stored result with the same key is kept."""
        return {name: getattr(self, name) for name in fields}


# What each stage depends on: a rerun with other values of the other fields keeps that stage.
DEMO_FIELDS = ("seed", "max_ticks", "demo_games", "demo_random_games", "step_penalty", "gamma")
BC_FIELDS = DEMO_FIELDS + ("channels", "n_shared", "n_head", "bc_epochs", "bc_lr", "bc_value_coef")
PPO_FIELDS = BC_FIELDS + ("n_envs", "n_steps", "iterations", "update_epochs", "lr", "ent_coef", "achievement_coef")
SELFPLAY_FIELDS = PPO_FIELDS + ("n_subpolicies", "selfplay_bc_weight")


# --------------------------------------------------------------------------- rewards

REGIONS = ("top", "left", "right", "all")


def region_mask(region: str, height: int, width: int) -> np.ndarray:
    """(H, W) bool: the tiles an achievement reward counts."""
    rows, cols = np.indices((height, width))
    masks = {"top": rows < height // 2, "left": cols < width // 2, "right": cols >= width - width // 2,
             "all": np.ones((height, width), dtype=bool)}
    if region not in masks:
        raise ValueError(f"unknown achievement region {region!r}; choose from {', '.join(REGIONS)}")
    return masks[region]


class GeneralsReward:
    """The paper's reward (+1 win, -1 loss, -step_penalty on every tick that ends no game),
    plus, with ``region``, an achievement bonus of ``coef`` per own tile gained in that region
    (and -coef per tile lost there): shaping on the land held there, paid as it changes.

    Called by ppo.train as reward_fn(env, reward, terminated, truncated, info) -> (n_envs, n_players).
    """

    def __init__(self, step_penalty: float, region: str | None = None, coef: float = 0.0):
        self.step_penalty, self.region, self.coef = step_penalty, region, coef
        self.previous = None  # (n_envs, n_players) land in the region after the last step

    def land_in_region(self, env) -> np.ndarray:
        area = region_mask(self.region, env.height, env.width)
        return np.stack([((env.owner == p) & area).sum(axis=(1, 2)) for p in range(env.n_players)], axis=1)

    def __call__(self, env, reward, terminated, truncated, info) -> np.ndarray:
        shaped = np.where(terminated[:, None], reward, reward - self.step_penalty).astype(np.float32)
        if self.region is None:
            return shaped
        land = self.land_in_region(env)
        if self.previous is not None:
            ended = terminated | truncated  # those slots already hold a new game: no bonus across games
            shaped += np.where(ended[:, None], 0.0, self.coef * (land - self.previous)).astype(np.float32)
        self.previous = land
        return shaped


# --------------------------------------------------------------------------- agents and games

class PolicyPlayer(flobot.ScriptedAgent):
    """A network playing seats of batched generals games, with the scripted agents' API
    (``act(env, obs, action_mask, active) -> (n_envs, 1)``). Samples from its masked policy."""

    def __init__(self, net: nn.Module, n_envs: int, seats, device: str = "cpu"):
        super().__init__(n_envs, seats)
        if self.k != 1:
            raise ValueError("PolicyPlayer plays one seat per game")
        self.net, self.device = net.to(device).eval(), device

    @torch.no_grad()
    def act(self, env, obs=None, action_mask=None, active=None):
        games = np.arange(self.n_envs) if active is None else np.flatnonzero(active)
        out = np.full((self.n_envs, 1), env.pass_action, dtype=np.int64)
        if len(games):
            seat = self._seat_arr[games, 0]
            o = torch.as_tensor(obs[games, seat], device=self.device)
            m = torch.as_tensor(action_mask[games, seat], device=self.device)
            logits = self.net(o)[0]
            out[games, 0] = ppo.sample_actions(ppo.masked_log_probs(logits, m)).cpu().numpy()
        return out


def agent_factory(kind: str, net: nn.Module | None = None, device: str = "cpu", seed: int = 0):
    """A callable (n_envs, seats) -> agent for play_games: a network, 'flobot', 'random' or 'idle'."""
    if kind == "net":
        return lambda n_envs, seats: PolicyPlayer(net, n_envs, seats, device)
    scripted = {"flobot": flobot.FloBotAgent, "idle": flobot.IdleAgent,
                "random": lambda n, s: flobot.RandomAgent(n, s, seed=seed)}
    if kind not in scripted:
        raise ValueError(f"unknown opponent {kind!r}; choose a network, flobot, random or idle")
    return scripted[kind]


def play_games(make_a, make_b, n_games: int, cfg: GeneralsConfig, seed: int, batch: int = 500,
               desc: str | None = None) -> dict:
    """Play n_games of A against B on seeded 12x12 maps, A in seat 0 in even-numbered games.

    The maps depend only on ``seed``, so every pair evaluated with the same seed meets the same
    maps. Returns A's results: wins, draws, losses, score = (wins + draws/2)/games with a 95%
    interval, mean reward (the paper's reward: +-1 at the end, -step_penalty per other tick)
    with a 95% interval, mean game length, and per game (in game order) A's reward and the length.
    """
    torch.manual_seed(seed)
    rewards, scores, lengths = np.zeros(n_games), np.zeros(n_games), np.zeros(n_games, dtype=np.int64)
    bar = tqdm(total=n_games, desc=desc, disable=not (cfg.progress and desc), leave=False)
    for first in range(0, n_games, batch):
        n = min(batch, n_games - first)
        games = np.arange(first, first + n)
        env = generals_env.GeneralsEnv(n, max_ticks=cfg.max_ticks, seed=seed * 100003 + first, autoreset=False)
        seat_a = games % 2
        a, b = make_a(n, seat_a[:, None]), make_b(n, (1 - seat_a)[:, None])
        obs, info = env.reset()
        while info["active"].any():
            active = info["active"]
            actions = np.full((n, 2), env.pass_action, dtype=np.int64)
            a.place(a.act(env, obs, info["action_mask"], active), actions)
            b.place(b.act(env, obs, info["action_mask"], active), actions)
            obs, reward, terminated, truncated, info = env.step(actions)
            mine = reward[np.arange(n), seat_a]
            rewards[games] += np.where(active, np.where(terminated, mine, -cfg.step_penalty), 0.0)
            ended = terminated | truncated
            winner = info["winner"]
            scores[games[ended]] = np.where(winner == seat_a, 1.0, np.where(winner < 0, 0.5, 0.0))[ended]
            lengths[games[ended]] = info["episode_ticks"][ended]
            bar.update(int(ended.sum()))
    bar.close()
    half_width = lambda x: float(1.96 * x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")
    return dict(games=n_games, wins=int((scores == 1).sum()), draws=int((scores == 0.5).sum()),
                losses=int((scores == 0).sum()), score=float(scores.mean()), score_ci=half_width(scores),
                mean_reward=float(rewards.mean()), reward_ci=half_width(rewards),
                mean_ticks=float(lengths.mean()), rewards=rewards.round(4).tolist(), ticks=lengths.tolist())


def land_shares(make_player, n_games: int, cfg: GeneralsConfig, seed: int, batch: int = 500) -> dict:
    """Where an agent expands: the share of its land in each half of the board (left, right,
    top, bottom), averaged over every tick of self-play games (the agent in both seats)."""
    totals, land_ticks = dict.fromkeys(("left", "right", "top", "bottom"), 0.0), 0.0
    torch.manual_seed(seed)
    for first in range(0, n_games, batch):
        n = min(batch, n_games - first)
        env = generals_env.GeneralsEnv(n, max_ticks=cfg.max_ticks, seed=seed * 100003 + first, autoreset=False)
        H, W = env.height, env.width
        halves = {"left": region_mask("left", H, W), "right": region_mask("right", H, W),
                  "top": region_mask("top", H, W), "bottom": ~region_mask("top", H, W)}
        players = [make_player(n, np.full((n, 1), seat)) for seat in (0, 1)]
        obs, info = env.reset()
        while info["active"].any():
            active = info["active"]
            actions = np.full((n, 2), env.pass_action, dtype=np.int64)
            for player in players:
                player.place(player.act(env, obs, info["action_mask"], active), actions)
            obs, _, _, _, info = env.step(actions)
            owned = env.owner[active] >= 0   # both seats are the agent: all owned land is its land
            land_ticks += owned.sum()
            for name, mask in halves.items():
                totals[name] += (owned & mask).sum()
    return {name: float(total / land_ticks) for name, total in totals.items()}


def describe(result: dict) -> str:
    return (f"score {result['score']:.1%} +- {result['score_ci']:.1%} "
            f"(W/D/L {result['wins']}/{result['draws']}/{result['losses']}), "
            f"reward {result['mean_reward']:+.3f} +- {result['reward_ci']:.3f}, {result['mean_ticks']:.0f} ticks")


# --------------------------------------------------------------------------- demonstrations and BC

DEMO_KEYS = ("kind", "owner", "army", "tick", "actions", "expert", "returns")


def discounted_returns(ticks_left: np.ndarray, last_reward: np.ndarray, step_penalty: float,
                       gamma: float) -> np.ndarray:
    """The paper's discounted return from a tick with ``ticks_left`` rewards still to come:
    -step_penalty on each but the last, ``last_reward`` (+-1 at a capture, else -step_penalty)
    on the last. Arrays broadcast."""
    n = ticks_left.astype(np.float64)
    return -step_penalty * (1 - gamma ** (n - 1)) / (1 - gamma) + gamma ** (n - 1) * last_reward


def collect_demonstrations(cfg: GeneralsConfig) -> dict:
    """FloBot's games, one record per tick of every running game: the state before the tick
    (kind, owner, army (M, H, W), tick (M,)), both seats' executed actions (M, 2) (pass included),
    which seats FloBot played (M, 2) bool, and each seat's discounted return from that tick on
    (M, 2) float32 (the paper's reward, ``cfg.gamma``), the value targets of the warm start.
    FloBot vs FloBot records both seats; FloBot vs the random mover records FloBot's seat, which
    alternates between games."""
    parts = {k: [] for k in DEMO_KEYS}
    plan = [("flobot", cfg.demo_games), ("random", cfg.demo_random_games)]
    bar = tqdm(total=sum(n for _, n in plan), desc="demonstrations", disable=not cfg.progress, leave=False)
    for opponent, n_games in plan:
        for first in range(0, n_games, 64):
            n = min(64, n_games - first)
            env = generals_env.GeneralsEnv(n, max_ticks=cfg.max_ticks, autoreset=False,
                                           seed=cfg.seed * 7919 + first + (0 if opponent == "flobot" else 10 ** 6))
            if opponent == "flobot":
                players, expert = [flobot.FloBotAgent(n, (0, 1))], np.ones((n, 2), dtype=bool)
            else:
                flo_seat = np.arange(n) % 2
                players = [flobot.FloBotAgent(n, flo_seat[:, None]),
                           flobot.RandomAgent(n, (1 - flo_seat)[:, None], seed=cfg.seed + first)]
                expert = np.stack([flo_seat == 0, flo_seat == 1], axis=1)
            obs, info = env.reset()
            game_of_record, length, last_reward = [], np.zeros(n, dtype=np.int64), np.zeros((n, 2))
            while info["active"].any():
                active = info["active"]
                actions = np.full((n, 2), env.pass_action, dtype=np.int64)
                for player in players:
                    player.place(player.act(env, obs, info["action_mask"], active), actions)
                games = np.flatnonzero(active)
                for key, value in (("kind", env.kind), ("owner", env.owner), ("army", env.army),
                                   ("tick", env.tick), ("actions", actions), ("expert", expert)):
                    parts[key].append(np.array(value[games]))
                game_of_record.append(games)
                obs, reward, terminated, truncated, info = env.step(actions)
                ended = terminated | truncated
                length[ended] = info["episode_ticks"][ended]
                last_reward[ended] = np.where(terminated[ended, None], reward[ended], -cfg.step_penalty)
                bar.update(int(ended.sum()))
            game = np.concatenate(game_of_record)
            ticks_left = (length[game] - np.concatenate(parts["tick"][-len(game_of_record):]))[:, None]
            parts["returns"].append(discounted_returns(ticks_left, last_reward[game], cfg.step_penalty,
                                                       cfg.gamma).astype(np.float32))
    bar.close()
    return {k: torch.from_numpy(np.concatenate(v)) for k, v in parts.items()}


def save_demonstrations(path: Path, demos: dict, key: dict) -> None:
    ppo.atomic_write(path, lambda f: torch.save({**demos, "key": json.dumps(key, sort_keys=True)}, f))


def load_demonstrations(path: Path) -> tuple[dict, dict]:
    """(demos, key) from a demonstrations file; errors name the file and the problem."""
    try:
        data = torch.load(path, weights_only=True)
        demos, key = {k: data[k] for k in DEMO_KEYS}, json.loads(data["key"])
    except FileNotFoundError:
        raise
    except Exception as e:
        raise ppo.CheckpointError(f"demonstrations file {path} is corrupt or not a demonstrations file: {e}") from None
    lengths = {len(v) for v in demos.values()}
    if len(lengths) != 1 or demos["actions"].shape[1:] != (2,):
        raise ppo.CheckpointError(f"demonstrations file {path} has inconsistent arrays")
    return demos, key


def expert_samples(demos: dict, chunk: int = 512) -> tuple[torch.Tensor, ...]:
    """The observations (M, C, H, W) int16, masks (M, A), actions (M,) and returns (M,) of every
    FloBot seat, observations rebuilt from the recorded states by the engine (so the dataset
    file stays compact)."""
    kind, owner, army, tick = (demos[k].numpy() for k in ("kind", "owner", "army", "tick"))
    H, W = kind.shape[1:]
    obs_parts, mask_parts = [], []
    for start in range(0, len(kind), chunk):
        stop = min(start + chunk, len(kind))
        env = generals_env.GeneralsEnv(stop - start, height=H, width=W)
        obs, info = env.set_state(kind[start:stop], owner[start:stop], army[start:stop], tick[start:stop])
        expert = demos["expert"][start:stop].numpy()
        obs_parts.append(obs[expert])
        mask_parts.append(info["action_mask"][expert])
    expert = demos["expert"]
    return (torch.from_numpy(np.concatenate(obs_parts)), torch.from_numpy(np.concatenate(mask_parts)),
            demos["actions"][expert], demos["returns"][expert])


def new_conv_policy(cfg: GeneralsConfig, seed: int) -> ppo.ConvPolicy:
    torch.manual_seed(seed)
    return ppo.ConvPolicy(generals_env.N_CHANNELS, channels=cfg.channels, n_shared=cfg.n_shared, n_head=cfg.n_head)


# --------------------------------------------------------------------------- PPO stages

def train_generals_policy(cfg: GeneralsConfig, start: nn.Module, seed: int, desc: str, log_path: Path,
                          opponent: ppo.Agent | None = None, region: str | None = None,
                          iterations: int | None = None) -> tuple[nn.Module, dict]:
    """PPO from a copy of ``start``: self-play in both seats when ``opponent`` is None, else seat 0
    against ``opponent``; the paper's reward, plus the achievement bonus for ``region``."""
    net = copy.deepcopy(start)
    iterations = iterations or cfg.iterations
    ppo_cfg = ppo.PPOConfig(seed=seed, device=cfg.device, iterations=iterations, n_steps=cfg.n_steps,
                            update_epochs=cfg.update_epochs, lr=cfg.lr, ent_coef=cfg.ent_coef, gamma=cfg.gamma)
    env = generals_env.GeneralsEnv(cfg.n_envs, max_ticks=cfg.max_ticks, seed=seed)
    seats, opponents = ((0, 1), {}) if opponent is None else ((0,), {1: opponent})
    reward_fn = GeneralsReward(cfg.step_penalty, region, cfg.achievement_coef if region else 0.0)
    start_time = time.perf_counter()
    history = ppo.train(env, net, ppo_cfg, learner_seats=seats, opponents=opponents, reward_fn=reward_fn,
                        log_path=log_path, desc=desc, progress=cfg.progress)
    metadata = dict(config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed,
                    iterations=iterations, achievement_region=region, seconds=time.perf_counter() - start_time,
                    samples=history[-1]["samples"], metrics=history[-1])
    return net.cpu(), metadata


def frozen(net: nn.Module, cfg: GeneralsConfig) -> ppo.PolicyAgent:
    return ppo.PolicyAgent(copy.deepcopy(net), cfg.device)


def run_generals(argv: list[str]) -> None:
    cfg = ppo.parse_config(GeneralsConfig, argv, "Counter Self-Play on 12x12 generals.io (paper section 4.3).")
    cfg = cfg.resolved()
    if (cfg.n_subpolicies < 3 or cfg.iterations < 1 or cfg.eval_games < 2 or cfg.demo_games < 1
            or cfg.curve_rounds < 0):
        raise ValueError("need --n-subpolicies >= 3 (Table 3 uses sub-policies 1-3), --iterations >= 1, "
                         "--eval-games >= 2, --demo-games >= 1 and --curve-rounds >= 0")
    torch.set_num_threads(cfg.threads)
    run_dir, key = Path(cfg.run_dir), cfg.stage_key(PPO_FIELDS)
    logs = run_dir / "logs"
    results_path = run_dir / "csp_results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() and not cfg.force else {}
    results["config"] = dataclasses.asdict(cfg)

    def save_results():
        ppo.atomic_write(results_path, lambda f: f.write(json.dumps(results, indent=1).encode()))

    def evaluate(name: str, make_a, make_b, label: str) -> dict:
        result = play_games(make_a, make_b, cfg.eval_games, cfg, seed=cfg.seed + 1, desc=f"eval {label}")
        results.setdefault("evaluations", {})[name] = result
        save_results()
        print(f"  {label}: {describe(result)}")
        return result

    # 1. demonstrations
    demo_path, demo_key = run_dir / "demos.pt", cfg.stage_key(DEMO_FIELDS)
    demos = None
    if demo_path.exists() and not cfg.force:
        demos, stored = load_demonstrations(demo_path)
        if stored != demo_key:
            print(f"{demo_path}: made with another config, collecting again")
            demos = None
    if demos is None:
        t0 = time.perf_counter()
        demos = collect_demonstrations(cfg)
        save_demonstrations(demo_path, demos, demo_key)
        results["demonstrations"] = dict(records=len(demos["tick"]), expert_samples=int(demos["expert"].sum()),
                                         seconds=time.perf_counter() - t0)
        save_results()
    print(f"demonstrations: {int(demos['expert'].sum())} FloBot samples from "
          f"{cfg.demo_games} FloBot-vs-FloBot and {cfg.demo_random_games} FloBot-vs-random games")

    # 2. behavioural cloning
    def build_bc():
        obs, mask, actions, returns = expert_samples(demos)
        net = new_conv_policy(cfg, cfg.seed)
        t0 = time.perf_counter()
        metrics = ppo.imitate(net, obs, mask, actions, value_targets=returns if cfg.bc_value_coef else None,
                              vf_coef=cfg.bc_value_coef, epochs=cfg.bc_epochs, lr=cfg.bc_lr, seed=cfg.seed,
                              device=cfg.device, desc="behavioural cloning", progress=cfg.progress)
        pass_share = float((actions == generals_env.pass_action(*obs.shape[2:])).float().mean())
        return net.cpu(), dict(config=dataclasses.asdict(cfg), seed=cfg.seed, samples=len(actions),
                               pass_share=pass_share, seconds=time.perf_counter() - t0, metrics=metrics)
    bc, bc_rebuilt = cached_stage(run_dir / "bc.pt", cfg.stage_key(BC_FIELDS), cfg.force, build_bc)
    bc_meta = ppo.load_checkpoint(run_dir / "bc.pt")[1]
    print(f"bc: held-out action accuracy {bc_meta['metrics']['val_accuracy']:.1%} on {bc_meta['samples']} "
          f"samples ({bc_meta['pass_share']:.0%} of FloBot's actions are passes)")
    results["bc"] = dict(bc_meta["metrics"], samples=bc_meta["samples"], pass_share=bc_meta["pass_share"])
    if bc_rebuilt or "bc_vs_flobot" not in results.get("evaluations", {}):
        evaluate("bc_vs_flobot", agent_factory("net", bc, cfg.device), agent_factory("flobot"), "bc vs FloBot")
        evaluate("bc_vs_random", agent_factory("net", bc, cfg.device), agent_factory("random", seed=cfg.seed),
                 "bc vs random mover")

    # 3-4. the seed sub-policy, then Counter Self-Play
    # every later stage starts from the BC weights, so a new BC invalidates all of them
    previous, chain_rebuilt = cached_stage(run_dir / "csp_0.pt", key, cfg.force or bc_rebuilt, lambda: train_generals_policy(
        cfg, bc, cfg.seed, "csp_0: self-play + top-half achievement", logs / "csp_0.csv", region="top"))
    for i in range(1, cfg.n_subpolicies + 1):
        against = previous
        net, chain_rebuilt = cached_stage(run_dir / f"csp_{i}.pt", key, cfg.force or chain_rebuilt,
                                          lambda: train_generals_policy(cfg, bc, cfg.seed + i, f"csp_{i} vs csp_{i - 1}",
                                                                        logs / f"csp_{i}.csv", opponent=frozen(against, cfg)))
        if chain_rebuilt or f"csp_{i}_vs_csp_{i - 1}" not in results.get("evaluations", {}):
            evaluate(f"csp_{i}_vs_csp_{i - 1}", agent_factory("net", net, cfg.device),
                     agent_factory("net", against, cfg.device), f"csp_{i} vs csp_{i - 1}")
        # where the generation started: the BC weights against the same opponent on the same maps,
        # so the chain table shows what training gained beside what the restart gave away
        if chain_rebuilt or f"bc_vs_csp_{i - 1}" not in results.get("evaluations", {}):
            evaluate(f"bc_vs_csp_{i - 1}", agent_factory("net", bc, cfg.device),
                     agent_factory("net", against, cfg.device), f"bc vs csp_{i - 1}")
        previous = net

    # 5. held-out test agents, and where each expands
    heldout_rebuilt = False
    for name, region in (("expand_left", "left"), ("expand_right", "right"), ("expand_more", "all")):
        heldout_rebuilt |= cached_stage(
            run_dir / f"heldout_{name}.pt", key, cfg.force or bc_rebuilt, lambda: train_generals_policy(
                cfg, bc, cfg.seed + 100 + REGIONS.index(region), f"{name}: self-play + achievement",
                logs / f"heldout_{name}.csv", region=region))[1]
    if heldout_rebuilt or "heldout_land" not in results:
        results["heldout_land"] = {name: land_shares(agent_factory("net", ppo.load_checkpoint(
            run_dir / f"heldout_{name}.pt")[0], cfg.device), cfg.eval_games, cfg, seed=cfg.seed + 1)
            for name in ("expand_left", "expand_right", "expand_more")}
        results["heldout_land"]["bc"] = land_shares(agent_factory("net", bc, cfg.device), cfg.eval_games, cfg,
                                                    seed=cfg.seed + 1)
        save_results()
    for name, shares in results["heldout_land"].items():
        print(f"  {name}: land " + ", ".join(f"{half} {share:.0%}" for half, share in shares.items()))

    # 6. Table 3: one agent trained against sub-policies 1-3 together
    subs = {i: ppo.load_checkpoint(run_dir / f"csp_{i}.pt")[0] for i in range(cfg.n_subpolicies + 1)}
    pool_123 = ppo.PoolAgent([frozen(subs[j], cfg) for j in (1, 2, 3)], [1 / 3] * 3, cfg.n_envs, seed=cfg.seed + 300)
    trained_vs_all, rebuilt_t3 = cached_stage(run_dir / "vs_csp123.pt", key, cfg.force or chain_rebuilt,
                                              lambda: train_generals_policy(cfg, bc, cfg.seed + 300,
                                                                            "trained vs sub-policies 1-3",
                                                                            logs / "vs_csp123.csv", opponent=pool_123))
    if rebuilt_t3 or "table3" not in results:
        table3 = {}
        for j in (1, 2, 3):
            opponent = agent_factory("net", subs[j], cfg.device)
            trained = evaluate(f"vs_csp123_vs_csp_{j}", agent_factory("net", trained_vs_all, cfg.device), opponent,
                               f"trained-vs-all vs csp_{j}")
            best = {i: evaluate(f"csp_{i}_vs_csp_{j}", agent_factory("net", subs[i], cfg.device), opponent,
                                f"csp_{i} vs csp_{j}")["mean_reward"] for i in subs if i != j}
            best_i = max(best, key=best.get)
            table3[str(j)] = dict(trained_vs_all=trained["mean_reward"], best_subpolicy=best[best_i],
                                  best_subpolicy_index=best_i)
        results["table3"] = table3
        save_results()

    # 7. conventional self-play, with the FloBot imitator in the opponent pool (last: the longest stage).
    # Each round is its own checkpoint (selfplay_<k>_round<r>.pt): a killed run loses one round, and
    # the rounds give the baseline's strength as a function of its training budget (hasp.py).
    # Seed 0 may go on for --curve-rounds more rounds: they only extend the budget curve.
    rounds = cfg.n_subpolicies + 1  # as many samples as the seed and CSP sub-policies together
    for k in range(cfg.selfplay_seeds):
        seed, net, round_rebuilt, total, seconds = cfg.seed + 200 + k, bc, bc_rebuilt, 0, 0.0
        all_rounds = rounds + (cfg.curve_rounds if k == 0 else 0)
        for r in range(all_rounds):
            latest = net
            pool = ppo.PoolAgent([frozen(latest, cfg), frozen(bc, cfg)],
                                 [1 - cfg.selfplay_bc_weight, cfg.selfplay_bc_weight], cfg.n_envs, seed=seed + r)
            round_path = run_dir / f"selfplay_{k}_round{r}.pt"
            net, round_rebuilt = cached_stage(
                round_path, {**cfg.stage_key(SELFPLAY_FIELDS), "round": r}, cfg.force or round_rebuilt,
                lambda: train_generals_policy(cfg, latest, seed + 1000 * r, f"selfplay_{k} round {r + 1}/{all_rounds}",
                                              logs / f"selfplay_{k}_round{r}.csv", opponent=pool))
            if r < rounds:
                metadata = ppo.load_checkpoint(round_path)[1]
                total, seconds = total + metadata["samples"], seconds + metadata["seconds"]
            if r == rounds - 1:
                baseline, final = net, dict(metadata, rounds=rounds, samples=total, seconds=seconds)
                cached_stage(run_dir / f"selfplay_{k}.pt", cfg.stage_key(SELFPLAY_FIELDS), cfg.force or round_rebuilt,
                             lambda: (baseline, final))
                print(f"selfplay_{k}: {rounds} rounds, {total} samples")
        # Rounds past these on disk (from an earlier, longer --curve-rounds) continued the chain
        # that was just retrained: they would put another run's points on the budget curve.
        stale = all_rounds
        while round_rebuilt and (run_dir / f"selfplay_{k}_round{stale}.pt").exists():
            (run_dir / f"selfplay_{k}_round{stale}.pt").unlink()
            (logs / f"selfplay_{k}_round{stale}.csv").unlink(missing_ok=True)
            print(f"removed selfplay_{k}_round{stale}.pt: it continued an earlier run of the rounds before it")
            stale += 1

    # Each stage's training time as its checkpoint recorded it, whichever invocation trained it
    # (selfplay_<k> is the sum of its rounds).
    results.pop("csp_seconds", None)  # written by earlier versions: invocations' wall time, summed
    stages = [path for pattern in ("bc", "csp_*", "heldout_*", "vs_csp123", "selfplay_*")
              for path in sorted(run_dir.glob(pattern + ".pt"))]
    results["stage_seconds"] = {path.stem: ppo.load_checkpoint(path)[1]["seconds"] for path in stages}
    save_results()
    print(f"wrote {results_path}")


def main(argv: list[str] | None = None) -> int:
    return ppo.run_games(argv, {"rps": run_rps, "generals": run_generals},
                         "Counter Self-Play sub-policies and the self-play baseline.")


if __name__ == "__main__":
    sys.exit(main())
