"""The HASP high-level policy (paper section 3.3) and the evaluation of every agent.

    python hasp.py --game rps        # after python csp.py --game rps
    python hasp.py --game generals   # after python csp.py --game generals
    python hasp.py                   # both games in turn, RPS first

RPS: the high-level policy is computed once, as the paper does for this game: the exact
payoff matrix between the Counter Self-Play sub-policies, then its Nash mixture by
linear programming. HASP plays that mixture (one sub-policy drawn per game), Random
draws the sub-policy uniformly; both are evaluated through their equivalent
behavioural tables, exactly, against the scripted test players, as is each self-play
seed. ``results.json`` in the run directory holds the tables, win rates,
exploitabilities, the mixture and the payoff matrix.

Generals: the high-level policy is a small network that picks one of the frozen CSP
sub-policies every tick from the same observation; it is trained by PPO in self-play (both
seats play it) with the paper's reward, 3 seeds (``hasp_<k>.pt``). HASP, Random-Ens (a uniformly
random sub-policy every tick) and the self-play baseline are then evaluated against the
held-out agents and FloBot on the same seeded maps (Table 4), with HASP's choice frequencies
(Table 5); ``--eval-only`` re-evaluates saved checkpoints.
"""
from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from scipy.optimize import linprog

import csp
import flobot
import generals_env
import ppo
import rps_env


def solve_nash(payoff: np.ndarray) -> tuple[np.ndarray, float]:
    """Maximin mixed strategy of the row player of a zero-sum matrix game.

    payoff (n, m): row player's reward. Solves max_x min_j (x^T payoff)_j over the simplex
    with scipy's HiGHS LP; returns (x (n,), game value).
    """
    payoff = np.asarray(payoff, dtype=np.float64)
    if payoff.ndim != 2 or 0 in payoff.shape or not np.isfinite(payoff).all():
        raise ValueError(f"payoff must be a finite non-empty 2-D matrix, got shape {payoff.shape}")
    n, m = payoff.shape
    # variables (x_1..x_n, v): minimise -v subject to v <= (x^T payoff)_j, sum x = 1, x >= 0
    result = linprog(c=np.r_[np.zeros(n), -1.0],
                     A_ub=np.c_[-payoff.T, np.ones(m)], b_ub=np.zeros(m),
                     A_eq=np.r_[np.ones(n), 0.0][None], b_eq=[1.0],
                     bounds=[(0, None)] * n + [(None, None)], method="highs")
    if not result.success:
        raise ValueError(f"the Nash LP failed: {result.message}")
    x = result.x[:n].clip(min=0)
    return x / x.sum(), float(result.x[-1])


@dataclass
class RPSConfig:
    run_dir: str = field(default="runs/rps", metadata={"help": "where csp.py --game rps saved its checkpoints"})


def load_tables(run_dir: Path, prefix: str) -> dict[int, rps_env.PolicyTable]:
    """{index: exact table} of every ``<prefix>_<index>.pt`` in run_dir, by index."""
    found = {int(m.group(1)): p for p in run_dir.glob(f"{prefix}_*.pt")
             if (m := re.fullmatch(rf"{prefix}_(\d+)\.pt", p.name))}
    return {i: rps_env.network_table(ppo.load_checkpoint(found[i])[0]) for i in sorted(found)}


def evaluate(table: rps_env.PolicyTable) -> dict:
    """Exact win rate against each test player of Table 2, and exact exploitability."""
    return {"policy_table": table.to_json(),
            "winrate": {name: rps_env.win_rate(table, rps_env.scripted_table(player))
                        for name, player in rps_env.TEST_OPPONENTS.items()},
            "exploitability": rps_env.exploitability(table)}


def run_rps(argv: list[str]) -> None:
    cfg = ppo.parse_config(RPSConfig, argv, "Nash mixture of the RPS sub-policies and the Table 2 evaluation.")
    run_dir = Path(cfg.run_dir)
    subpolicies = load_tables(run_dir, "csp")
    if not subpolicies:
        raise FileNotFoundError(f"no sub-policies csp_<i>.pt in {run_dir}; run python csp.py --game rps first")
    if list(subpolicies) != list(range(len(subpolicies))):
        raise ValueError(f"sub-policies in {run_dir} are not numbered 0..n-1: {list(subpolicies)}")
    tables = list(subpolicies.values())
    payoff = rps_env.payoff_matrix(tables)
    mixture, value = solve_nash(payoff)

    agents = {"HASP": evaluate(rps_env.mixture_table(tables, mixture)),
              "Random": evaluate(rps_env.mixture_table(tables, np.full(len(tables), 1 / len(tables))))}
    for seed, table in load_tables(run_dir, "selfplay").items():
        agents[f"Self-Play seed {seed}"] = evaluate(table)
    results = {"agents": agents, "mixture": mixture.tolist(), "payoff": payoff.tolist()}
    ppo.atomic_write(run_dir / "results.json", lambda f: f.write(json.dumps(results, indent=1).encode()))

    print(f"Nash mixture over {len(tables)} sub-policies (game value {value:+.4f}): "
          + " ".join(f"{w:.2f}" for w in mixture))
    for name, r in agents.items():
        wins = " ".join(f"{k}={v:.0%}" for k, v in r["winrate"].items())
        print(f"{name:>18}: {wins}  min={min(r['winrate'].values()):.0%}  exploitability={r['exploitability']:.3f}")
    print(f"wrote {run_dir / 'results.json'} (exact evaluation, no sampling)")


# =========================================================================== generals.io

@ppo.register_network
class MetaPolicy(nn.Module):
    """HASP's high-level policy for generals: which sub-policy plays this tick.

    A small conv net over the same observation planes, pooled globally, so it works on any
    board size. forward(obs (B, C, H, W) int16) -> logits (B, n_options), value (B,).
    """

    def __init__(self, in_channels: int, n_options: int, channels: int = 16, n_layers: int = 2):
        super().__init__()
        self.kwargs = dict(in_channels=in_channels, n_options=n_options, channels=channels, n_layers=n_layers)
        layers = []
        for i in range(n_layers):
            layers += [ppo.layer_init(nn.Conv2d(in_channels if i == 0 else channels, channels, 3, padding=1)), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        self.policy = ppo.layer_init(nn.Linear(2 * channels, n_options), std=0.01)
        self.value = nn.Sequential(ppo.layer_init(nn.Linear(2 * channels, channels)), nn.ReLU(),
                                   ppo.layer_init(nn.Linear(channels, 1), std=1.0))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(torch.log1p(obs.float().clamp(min=0)))
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1)
        return self.policy(pooled), self.value(pooled).squeeze(-1)


class SubPolicyBank:
    """The frozen sub-policies. act() runs each sub-policy only on the samples that chose it,
    so a HASP tick costs one sub-policy forward pass per sample, not one per sub-policy."""

    def __init__(self, nets: list[nn.Module], device: str = "cpu"):
        self.nets = [net.to(device).eval().requires_grad_(False) for net in nets]
        self.device = device

    @torch.no_grad()
    def act(self, obs: np.ndarray, action_mask: np.ndarray, choice: np.ndarray) -> np.ndarray:
        """obs (B, C, H, W), action_mask (B, A), choice (B,) sub-policy index -> actions (B,)."""
        actions = np.empty(len(choice), dtype=np.int64)
        for k, net in enumerate(self.nets):
            rows = np.flatnonzero(choice == k)
            if len(rows):
                logits = net(torch.as_tensor(obs[rows], device=self.device))[0]
                mask = torch.as_tensor(action_mask[rows], device=self.device)
                actions[rows] = ppo.sample_actions(ppo.masked_log_probs(logits, mask)).cpu().numpy()
        return actions


class HASPEnv:
    """Generals as the high-level policy sees it: a player's action picks a sub-policy, which
    then plays that tick from the same observation. Same batched interface as GeneralsEnv
    (actions (n_envs, n_players) in 0..K-1, all always legal), so ppo.train trains the
    high-level policy by self-play unchanged."""

    def __init__(self, env: generals_env.GeneralsEnv, bank: SubPolicyBank):
        self.env, self.bank = env, bank
        self.n_envs, self.n_players, self.n_options = env.n_envs, env.n_players, len(bank.nets)
        self.last = None

    def _meta_info(self, info: dict) -> dict:
        return {**info, "action_mask": np.ones((self.n_envs, self.n_players, self.n_options), dtype=bool)}

    def reset(self, seed=None):
        self.last = self.env.reset(seed=seed)
        return self.last[0], self._meta_info(self.last[1])

    def step(self, choices):
        choices = np.asarray(choices)
        if choices.shape != (self.n_envs, self.n_players) or choices.min() < 0 or choices.max() >= self.n_options:
            raise ValueError(f"HASP actions must be sub-policy indices 0..{self.n_options - 1} of shape "
                             f"{(self.n_envs, self.n_players)}")
        obs, info = self.last
        flat = self.bank.act(obs.reshape(-1, *obs.shape[2:]), info["action_mask"].reshape(self.n_envs * self.n_players, -1),
                             choices.reshape(-1))
        obs, reward, terminated, truncated, info = self.env.step(flat.reshape(self.n_envs, self.n_players))
        self.last = (obs, info)
        return obs, reward, terminated, truncated, self._meta_info(info)


class HASPPlayer(flobot.ScriptedAgent):
    """HASP (meta network) or Random-Ens (meta None: a uniformly random sub-policy each tick)
    playing seats of batched games, with the scripted agents' API. ``choices`` counts how often
    each sub-policy was picked (Table 5)."""

    def __init__(self, meta: nn.Module | None, bank: SubPolicyBank, n_envs: int, seats, device: str = "cpu",
                 seed: int = 0):
        super().__init__(n_envs, seats)
        self.meta = None if meta is None else meta.to(device).eval()
        self.bank, self.device = bank, device
        self.rng = np.random.default_rng(seed)
        self.choices = np.zeros(len(bank.nets), dtype=np.int64)

    @torch.no_grad()
    def act(self, env, obs=None, action_mask=None, active=None):
        games = np.arange(self.n_envs) if active is None else np.flatnonzero(active)
        out = np.full((self.n_envs, 1), env.pass_action, dtype=np.int64)
        if len(games):
            seat = self._seat_arr[games, 0]
            o, m = obs[games, seat], action_mask[games, seat]
            if self.meta is None:
                choice = self.rng.integers(len(self.bank.nets), size=len(games))
            else:
                logits = self.meta(torch.as_tensor(o, device=self.device))[0]
                choice = ppo.sample_actions(torch.log_softmax(logits, dim=-1)).cpu().numpy()
            self.choices += np.bincount(choice, minlength=len(self.bank.nets))
            out[games, 0] = self.bank.act(o, m, choice)
        return out


@dataclass
class GeneralsConfig:
    run_dir: str = field(default="runs/generals", metadata={"help": "where csp.py --game generals saved its checkpoints"})
    seed: int = field(default=0, metadata={"help": "HASP seed k trains with seed+k; evaluation maps use seed"})
    quick: bool = field(default=False, metadata={"help": "tiny budgets for a smoke test (use with csp.py --quick artefacts)"})
    hasp_seeds: int = field(default=3, metadata={"help": "HASP training runs"})
    iterations: int = field(default=30, metadata={"help": "PPO iterations per HASP run"})
    n_envs: int = field(default=32, metadata={"help": "games per PPO rollout step"})
    n_steps: int = field(default=64, metadata={"help": "PPO rollout steps per game"})
    lr: float = field(default=3e-4, metadata={"help": "PPO Adam learning rate, annealed linearly"})
    ent_coef: float = field(default=0.01, metadata={"help": "entropy bonus on the choice of sub-policy"})
    meta_channels: int = field(default=16, metadata={"help": "width of the high-level network"})
    eval_games: int = field(default=500, metadata={"help": "games per evaluated pair (seats alternated, same maps for all)"})
    curve_games: int = field(default=200, metadata={
        "help": "games against FloBot per point of the budget curve (BC, then self-play seed 0 after each round)"})
    eval_only: bool = field(default=False, metadata={"help": "only re-evaluate the saved checkpoints"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})
    threads: int = field(default=2, metadata={"help": "torch CPU threads"})
    force: bool = field(default=False, metadata={"help": "retrain even when a matching checkpoint exists"})
    progress: bool = field(default=True, metadata={"help": "show tqdm progress bars"})

    def resolved(self) -> "GeneralsConfig":
        if not self.quick:
            return self
        # one torch thread: these nets are tiny, and spare threads only spin
        return dataclasses.replace(self, hasp_seeds=1, iterations=2, n_envs=8, n_steps=16, eval_games=8,
                                   curve_games=4, threads=1)


HELD_OUT = ("expand_left", "expand_right", "expand_more")


def load_generals_artefacts(run_dir: Path) -> tuple[list[nn.Module], dict, dict]:
    """(sub-policies csp_0.., held-out agents by name, the csp.py config) from a run directory."""
    found = sorted((int(m.group(1)), p) for p in run_dir.glob("csp_*.pt")
                   if (m := re.fullmatch(r"csp_(\d+)\.pt", p.name)))
    if not found:
        raise FileNotFoundError(f"no sub-policies csp_<i>.pt in {run_dir}; run python csp.py --game generals first")
    if [i for i, _ in found] != list(range(len(found))):
        raise ValueError(f"sub-policies in {run_dir} are not numbered 0..n-1: {[i for i, _ in found]}")
    subs = [ppo.load_checkpoint(p, expected_class="ConvPolicy")[0] for _, p in found]
    heldout = {name: ppo.load_checkpoint(run_dir / f"heldout_{name}.pt", expected_class="ConvPolicy")[0]
               for name in HELD_OUT}
    csp_config = ppo.load_checkpoint(found[0][1])[1]["config"]
    return subs, heldout, csp_config


def flobot_budget_curve(run_dir: Path, csp_cfg: csp.GeneralsConfig, games: int, seed: int) -> list[dict]:
    """Strength against FloBot as a function of training budget: the BC warm start (0 PPO samples),
    then self-play seed 0 after each of its rounds (``selfplay_0_round<r>.pt``), each played
    ``games`` times against FloBot. Returns one dict per point: samples (cumulative PPO samples),
    the policy's file name, and play_games' results without the per-game lists."""
    rounds = sorted(run_dir.glob("selfplay_0_round*.pt"), key=lambda p: int(p.stem.rsplit("round", 1)[1]))
    curve, samples = [], 0
    for path in [run_dir / "bc.pt"] + rounds:
        net, metadata = ppo.load_checkpoint(path, expected_class="ConvPolicy")
        samples += metadata["samples"] if path in rounds else 0  # BC's samples are demonstrations, not PPO's
        result = csp.play_games(csp.agent_factory("net", net, csp_cfg.device), csp.agent_factory("flobot"), games,
                                csp_cfg, seed=seed, desc=f"{path.stem} vs FloBot")
        result.pop("rewards"), result.pop("ticks")
        curve.append(dict(samples=samples, policy=path.stem, **result))
        print(f"{path.stem:>20} ({samples:>8} samples) vs FloBot: {csp.describe(result)}")
    return curve


def run_generals(argv: list[str]) -> None:
    cfg = ppo.parse_config(GeneralsConfig, argv, "HASP on 12x12 generals.io and the evaluation of Table 4.").resolved()
    if cfg.hasp_seeds < 1 or cfg.iterations < 1 or cfg.eval_games < 2 or cfg.curve_games < 2:
        raise ValueError("need --hasp-seeds >= 1, --iterations >= 1, --eval-games >= 2 and --curve-games >= 2")
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    subs, heldout, csp_config = load_generals_artefacts(run_dir)
    csp_cfg = dataclasses.replace(csp.GeneralsConfig(**csp_config), eval_games=cfg.eval_games,
                                  device=cfg.device, progress=cfg.progress)
    bank = SubPolicyBank(subs, cfg.device)
    started = time.perf_counter()

    # High-level policies, trained by self-play over the frozen sub-policies (Algorithm 1, lines 11-14).
    key = dict(dataclasses.asdict(cfg), sub_policies=len(subs), max_ticks=csp_cfg.max_ticks,
               step_penalty=csp_cfg.step_penalty)
    for name in ("run_dir", "device", "threads", "force", "progress", "eval_games", "eval_only", "quick"):
        key.pop(name)
    metas = {}
    for k in range(cfg.hasp_seeds):
        path, seed = run_dir / f"hasp_{k}.pt", cfg.seed + k
        if cfg.eval_only:
            metas[k] = ppo.load_checkpoint(path, expected_class="MetaPolicy")[0]
            continue

        def build(seed=seed, k=k):
            torch.manual_seed(seed)
            meta = MetaPolicy(generals_env.N_CHANNELS, len(subs), channels=cfg.meta_channels)
            env = HASPEnv(generals_env.GeneralsEnv(cfg.n_envs, max_ticks=csp_cfg.max_ticks, seed=seed), bank)
            ppo_cfg = ppo.PPOConfig(seed=seed, device=cfg.device, iterations=cfg.iterations, n_steps=cfg.n_steps,
                                    lr=cfg.lr, ent_coef=cfg.ent_coef, gamma=0.995)
            t0 = time.perf_counter()
            history = ppo.train(env, meta, ppo_cfg, learner_seats=(0, 1), reward_fn=csp.GeneralsReward(csp_cfg.step_penalty),
                                log_path=run_dir / "logs" / f"hasp_{k}.csv", desc=f"hasp_{k}", progress=cfg.progress)
            return meta.cpu(), dict(config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed,
                                    iterations=cfg.iterations, seconds=time.perf_counter() - t0,
                                    samples=history[-1]["samples"], metrics=history[-1])
        metas[k] = csp.cached_stage(path, key, cfg.force, build)[0]
    selfplay = {int(m.group(1)): ppo.load_checkpoint(p, expected_class="ConvPolicy")[0]
                for p in sorted(run_dir.glob("selfplay_*.pt")) if (m := re.fullmatch(r"selfplay_(\d+)\.pt", p.name))}
    if not selfplay:
        raise FileNotFoundError(f"no self-play baseline selfplay_<k>.pt in {run_dir}; run python csp.py --game generals")

    # Evaluation: every agent against every test opponent on the same seeded maps.
    def hasp_factory(meta, counts, seed):
        def make(n_envs, seats):
            player = HASPPlayer(meta, bank, n_envs, seats, cfg.device, seed=seed)
            counts.append(player)
            return player
        return make

    agents = {f"HASP seed {k}": ("HASP", k, metas[k]) for k in metas}
    agents["Random-Ens"] = ("Random-Ens", 0, None)
    agents.update({f"Self-Play seed {k}": ("Self-Play", k, net) for k, net in selfplay.items()})
    opponents = {name: csp.agent_factory("net", net, cfg.device) for name, net in heldout.items()}
    opponents["FloBot"] = csp.agent_factory("flobot")
    evaluations, choice_counts = {}, {}
    for agent_name, (method, k, net) in agents.items():
        evaluations[agent_name] = {}
        for opponent_name, make_opponent in opponents.items():
            players = []
            make = (csp.agent_factory("net", net, cfg.device) if method == "Self-Play"
                    else hasp_factory(net, players, cfg.seed + 7 * k + 1))
            result = csp.play_games(make, make_opponent, cfg.eval_games, csp_cfg, seed=cfg.seed + 1,
                                    desc=f"{agent_name} vs {opponent_name}")
            result.pop("rewards"), result.pop("ticks")
            evaluations[agent_name][opponent_name] = result
            if method == "HASP":
                counts = np.sum([p.choices for p in players], axis=0)
                choice_counts.setdefault(opponent_name, []).append((counts / counts.sum()).tolist())
            print(f"{agent_name:>18} vs {opponent_name:<12}: {csp.describe(result)}")

    # Table 4: mean reward per method, its spread over seeds, and the min over opponents.
    table4 = {}
    for method in ("HASP", "Random-Ens", "Self-Play"):
        runs = [evaluations[name] for name, (m, _, _) in agents.items() if m == method]
        rows = {}
        for opponent_name in opponents:
            rewards = np.array([r[opponent_name]["mean_reward"] for r in runs])
            wins = sum(r[opponent_name]["wins"] for r in runs)
            games = sum(r[opponent_name]["games"] for r in runs)
            rows[opponent_name] = dict(reward=float(rewards.mean()), reward_spread=float(rewards.std()),
                                       win_rate=wins / games, win_ci=list(flobot.wilson(wins, games)), games=games)
        per_run_min = [min(r[o]["mean_reward"] for o in opponents) for r in runs]
        rows["min"] = dict(reward=float(np.mean(per_run_min)), reward_spread=float(np.std(per_run_min)))
        table4[method] = rows
    curve = flobot_budget_curve(run_dir, csp_cfg, cfg.curve_games, seed=cfg.seed + 2)
    # HASP's budget: every sub-policy's PPO samples plus its own (mean over seeds)
    hasp_samples = sum(ppo.load_checkpoint(p)[1]["samples"] for p in run_dir.glob("csp_*.pt"))
    hasp_samples += np.mean([ppo.load_checkpoint(run_dir / f"hasp_{k}.pt")[1]["samples"] for k in metas])
    results = dict(config=dataclasses.asdict(cfg), sub_policies=len(subs), evaluations=evaluations, table4=table4,
                   table5={o: np.mean(c, axis=0).tolist() for o, c in choice_counts.items()},
                   flobot_budget_curve=curve, hasp_total_samples=float(hasp_samples),
                   selfplay_samples=ppo.load_checkpoint(run_dir / "selfplay_0.pt")[1]["samples"],
                   seconds=time.perf_counter() - started)
    path = run_dir / "results.json"
    ppo.atomic_write(path, lambda f: f.write(json.dumps(results, indent=1).encode()))
    for method, rows in table4.items():
        print(f"{method:>10}: " + "  ".join(f"{o}={r['reward']:+.3f}" for o, r in rows.items()))
    print(f"HASP win rate against FloBot: {table4['HASP']['FloBot']['win_rate']:.1%} "
          f"(95% CI {table4['HASP']['FloBot']['win_ci'][0]:.1%}-{table4['HASP']['FloBot']['win_ci'][1]:.1%}, "
          f"{table4['HASP']['FloBot']['games']} games; paper: 77%)")
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    return ppo.run_games(argv, {"rps": run_rps, "generals": run_generals},
                         "HASP high-level policy and evaluation against the test players.")


if __name__ == "__main__":
    sys.exit(main())
