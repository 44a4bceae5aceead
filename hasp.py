"""The HASP high-level policy (paper section 3.3, Algorithm 1 lines 10-14) and the evaluation of
Tables 2, 4 and 5.

    python hasp.py --game rps        # after python csp.py --game rps
    python hasp.py --game generals   # after python csp.py --game generals
    python hasp.py                   # both games in turn, RPS first

RPS: the high-level policy is computed once, as the paper does for this game: the exact payoff
matrix between the run's Counter Self-Play sub-policies, then its Nash mixture by linear
programming. HASP plays that mixture (one sub-policy drawn per game), Random draws the
sub-policy uniformly; both are evaluated exactly, through their equivalent behavioural tables,
against the scripted test players, as is each self-play seed (Table 2).

Generals: the high-level policy is a small network that picks one of the frozen CSP
sub-policies from the same observation, trained by PPO with the paper's reward, one run per
seed (``hasp_<k>.pt``; the checkpoint names its sub-policies and their digests, so
``evaluate.py match runs/generals/hasp_0.pt flobot`` plays it). Ours (the HASP benchmark's
pick, ``python hasp.py bench``) picks every 16 ticks and trains against a pool of the frozen
sub-policies and its own latest self; the paper's (``hasp_paper_<k>.pt``, Table 4's paper row)
picks every tick and trains in self-play (both seats play it, Algorithm 1). Both, Random-Ens (a
uniformly random sub-policy every tick) and the self-play baseline are then evaluated against
the held-out agents and FloBot on the same seeded maps (Table 4), with HASP's choice frequencies
(Table 5) and one captioned game against FloBot as a GIF. ``--eval-only`` trains nothing.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

import evaluate
import generals_env
import nets
import options
import pipeline
import ppo
import rewards
import rps_env
from pipeline import Run


def run_rps(run: Run) -> None:
    """Algorithm 1's lines 10-14 replaced by linear programming, then Table 2."""
    subs = run.members("sub_policies", "python csp.py --game rps")
    tables = [nets.network_table(nets.load_checkpoint(run.path(f))[0]) for f in subs]
    payoff = rps_env.payoff_matrix(tables)
    mixture, value = evaluate.solve_nash(payoff)
    agents = {"HASP": evaluate.rps_scores(rps_env.mixture_table(tables, mixture)),
              "Random": evaluate.rps_scores(rps_env.mixture_table(tables, np.full(len(tables), 1 / len(tables))))}
    for f in run.members("selfplay", "python csp.py --game rps"):
        agents[f"Self-Play seed {f.removeprefix('selfplay_').removesuffix('.pt')}"] = evaluate.rps_scores(
            nets.network_table(nets.load_checkpoint(run.path(f))[0]))
    sub_policies = [dict(name=f.removesuffix(".pt"), policy_table=t.to_json(),
                         nearest_scripted=evaluate.nearest_scripted(t)) for f, t in zip(subs, tables)]
    pipeline.write_json(run.path("results.json"), {"agents": agents, "mixture": mixture.tolist(),
                                                   "payoff": payoff.tolist(), "sub_policies": sub_policies},
                        pipeline.RESULTS_TOLERANCE)
    print(f"Nash mixture over {len(tables)} sub-policies (game value {value:+.4f}): "
          + " ".join(f"{w:.2f}" for w in mixture))
    for name, r in agents.items():
        wins = " ".join(f"{k}={v:.0%}" for k, v in r["winrate"].items())
        print(f"{name:>18}: {wins}  min={min(r['winrate'].values()):.0%}  exploitability={r['exploitability']:.3f}")
    print(f"{run.report('results.json')} (exact evaluation, no sampling; rewritten only when a value moved by "
          f"more than {pipeline.RESULTS_TOLERANCE:g})")


# =========================================================================== generals.io


class HASPEnv:
    """Generals as the high-level policy sees it, with the same batched interface as GeneralsEnv
    (actions (n_envs, n_players) in 0..K-1, all always legal), so ppo.train trains the high-level
    policy unchanged.

    An action picks a sub-policy for each seat HASP plays; the pick then plays ``interval`` ticks
    from the observations of those ticks (a semi-MDP step: train with gamma ** interval). A step
    ends early for a game that ends in it; that game's slot has started its next game, which
    plays the step's remaining ticks with the same pick, unrewarded, before its own first pick.
    ``reward_fn`` (per tick, as in ppo.train) gives each tick's reward; a step's reward is their
    sum discounted by ``gamma`` per tick. ``opponent``: an Agent that plays seat 1 on every tick,
    and the env shows HASP's seat 0 alone (n_players 1); None: HASP plays both seats (self-play,
    Algorithm 1). info["winner"] and info["episode_ticks"] are those of the games that ended."""

    def __init__(self, env: generals_env.GeneralsEnv, bank: nets.SubPolicyBank, interval: int = 1,
                 opponent: ppo.Agent | None = None, reward_fn=None, gamma: float = 1.0):
        if interval < 1:
            raise ValueError(f"a HASP training step lasts at least one tick, not {interval}")
        self.env, self.bank, self.interval, self.opponent = env, bank, interval, opponent
        self.reward_fn, self.gamma = reward_fn, gamma
        self.seats = [0] if opponent is not None else list(range(env.n_players))
        self.n_envs, self.n_players, self.n_options = env.n_envs, len(self.seats), len(bank.nets)
        self.last = None
        self.memories = bank.new_memories(self.n_envs * self.n_players)  # recurrent sub-policies', per (game, seat)

    def _meta_info(self, info: dict) -> dict:
        return {**info, "action_mask": np.ones((self.n_envs, self.n_players, self.n_options), dtype=bool)}

    def reset(self, seed=None):
        self.memories = self.bank.new_memories(self.n_envs * self.n_players)
        if self.opponent is not None:
            self.opponent.reset()
        obs, info = self.last = self.env.reset(seed=seed)
        return obs[:, self.seats], self._meta_info(info)

    def _tick(self, choices: np.ndarray):
        """One engine tick with the held picks -> what env.step returns, reward after reward_fn."""
        obs, info = self.last
        rows = self.n_envs * self.n_players
        actions = np.full((self.n_envs, self.env.n_players), self.env.pass_action, dtype=np.int64)
        actions[:, self.seats] = self.bank.act(
            obs[:, self.seats].reshape(rows, *obs.shape[2:]), info["action_mask"][:, self.seats].reshape(rows, -1),
            choices.reshape(-1), self.memories, np.arange(rows)).reshape(self.n_envs, self.n_players)
        if self.opponent is not None:
            self.opponent.place(self.opponent.act(self.env, obs, info["action_mask"]), actions)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self.last = (obs, info)
        ended = terminated | truncated  # the env has started the next game of those that ended
        for memory in self.memories:
            nets.forget(memory, np.repeat(ended, self.n_players))
        if self.opponent is not None:
            if isinstance(self.opponent, HardestFirstPool):  # before the next games' opponents are drawn
                self.opponent.record(ended, info["winner"])
            self.opponent.games_ended(ended)
        if self.reward_fn is not None:
            reward = self.reward_fn(self.env, reward, terminated, truncated, info)
        return obs, reward, terminated, truncated, info

    def step(self, choices):
        choices = np.asarray(choices)
        if choices.shape != (self.n_envs, self.n_players) or choices.min() < 0 or choices.max() >= self.n_options:
            raise ValueError(f"HASP actions must be sub-policy indices 0..{self.n_options - 1} of shape "
                             f"{(self.n_envs, self.n_players)}")
        total = np.zeros((self.n_envs, self.n_players), dtype=np.float32)
        done = np.zeros(self.n_envs, dtype=bool)
        terminated, truncated = done.copy(), done.copy()
        winner, episode_ticks = np.full(self.n_envs, -1), np.zeros(self.n_envs, dtype=np.int64)
        for j in range(self.interval):
            obs, reward, term, trunc, info = self._tick(choices)
            live = ~done
            total += np.where(live[:, None], self.gamma ** j * np.asarray(reward)[:, self.seats], 0.0)
            first_end = (term | trunc) & live
            terminated |= term & live
            truncated |= trunc & live
            winner[first_end], episode_ticks[first_end] = info["winner"][first_end], info["episode_ticks"][first_end]
            done |= first_end
            if done.all():
                break
        info = self._meta_info({**info, "winner": winner, "episode_ticks": episode_ticks})
        return obs[:, self.seats], total, terminated, truncated, info


class HardestFirstPool(nets.PoolAgent):
    """The pool of --hasp-opponent hardest, in seat 1: each game's member drawn with weight
    proportional to (1 - s)^2, s being HASP's running score against it (1 a win, 0.5 a draw, 0 a
    loss; an average over about its last 1 / rate games, 0.5 before any), mixed with a uniform
    draw of weight ``uniform`` so that no member is forgotten. Training goes where HASP scores
    least, the pool's minimum, as Table 4's min reward asks of the test opponents (AlphaStar's
    prioritized fictitious self-play, its "hard" weighting)."""

    def __init__(self, members, n_envs: int, seed: int = 0, rate: float = 0.02, uniform: float = 0.1):
        super().__init__(members, [1 / len(members)] * len(members), n_envs, 1, seed=seed)
        self.score, self.rate, self.uniform = np.full(len(members), 0.5), rate, uniform

    def record(self, ended: np.ndarray, winner: np.ndarray) -> None:
        """Scores the (n_envs,) games that ended (``winner``: the engine's, 0 is HASP's seat) for
        their members and reweights the pool; games_ended then draws the next games with it."""
        for member, result in zip(self.assignment[ended], np.where(winner[ended] == 0, 1.0,
                                                                   np.where(winner[ended] == 1, 0.0, 0.5))):
            self.score[member] += self.rate * (result - self.score[member])
        hard = (1 - self.score) ** 2
        self.weights = (1 - self.uniform) * hard / hard.sum() + self.uniform / len(hard)


def opponent_pool(bank: nets.SubPolicyBank, meta: torch.nn.Module, n_envs: int, interval: int, seed: int,
                  device: str, hardest_first: bool = False) -> tuple[nets.PoolAgent, torch.nn.Module]:
    """HASP's training opponents in seat 1 (--hasp-opponent pool or hardest): each game one of the
    frozen sub-policies or HASP's own latest self (a copy of ``meta``, which the caller keeps in
    step), drawn uniformly or, with ``hardest_first``, by a HardestFirstPool -> (the pool, the copy)."""
    latest = copy.deepcopy(meta).requires_grad_(False)
    members = [nets.PolicyAgent(net, n_envs, 1, device, precision=bank.precision) for net in bank.nets]
    members.append(nets.HASPAgent(latest, bank, n_envs, 1, device, seed=seed, interval=interval))
    if hardest_first:
        return HardestFirstPool(members, n_envs, seed=seed), latest
    return nets.PoolAgent(members, [1 / len(members)] * len(members), n_envs, 1, seed=seed), latest


def new_meta_policy(cfg, n_channels: int, n_options: int, clone: Path) -> nets.MetaPolicy:
    """A fresh high-level network with cfg's size and core, on the FloBot clone's shared layers with --meta-trunk clone."""
    if cfg.meta_trunk == "clone":
        return nets.MetaPolicy.from_clone(nets.load_checkpoint(clone, "ConvPolicy")[0], n_options, cfg.meta_channels,
                                         cfg.meta_layers, cfg.meta_summary, cfg.meta_core)
    return nets.MetaPolicy(n_channels, n_options, channels=cfg.meta_channels, n_layers=cfg.meta_layers,
                          summary=cfg.meta_summary, core=cfg.meta_core)


def hasp_ppo_config(cfg, seed: int, iterations: int) -> ppo.PPOConfig:
    """The high-level policy's PPO settings: the fields of ``cfg`` (a GeneralsConfig or
    pipeline.HASPBenchConfig) tagged hasp_ppo=, the discount of one pick (gamma ** interval), its
    seed and budget; every other PPO setting at PPOConfig's default (NOT_HASP_PPO: refused as flags)."""
    return ppo.config_of(cfg, "hasp", seed=seed, iterations=iterations, gamma=cfg.gamma ** cfg.hasp_interval,
                         compile=cfg.compile == "on")


def hasp_training(cfg, subs: list[Path], clone: Path, seed: int, iterations: int, log_desc: str,
                  state: dict | None = None, on_iteration=None) -> tuple[torch.nn.Module, ppo.PPOConfig, list[dict]]:
    """A fresh high-level policy trained by PPO over the frozen sub-policies ``subs`` (paths; ``clone``:
    the run's FloBot clone, whose shared layers it starts on with --meta-trunk clone),
    with the settings of ``cfg`` (a GeneralsConfig or pipeline.HASPBenchConfig): against itself in both
    seats (Algorithm 1) or a pool, a pick every ``hasp_interval`` ticks. ``state``: a resume
    state (net, optimizer, history) to go on from; ``on_iteration(history, net, optimizer)`` runs
    after each iteration (True stops). -> (the policy, its PPOConfig, the metrics of every iteration)."""
    bank = nets.SubPolicyBank([nets.load_checkpoint(f, "ConvPolicy")[0] for f in subs], cfg.device, cfg.precision)
    torch.manual_seed(seed)
    engine = generals_env.GeneralsEnv(cfg.n_envs, max_ticks=cfg.max_ticks, seed=seed,
                                      memory=cfg.observation == "memory")
    meta = new_meta_policy(cfg, engine.n_channels, len(subs), clone)
    history, optimizer_state = [], None
    if state is not None:
        meta.load_state_dict(state["net"])
        history, optimizer_state = list(state["history"]), state["optimizer"]
    opponent, latest = None, None
    if cfg.hasp_opponent != "self":
        opponent, latest = opponent_pool(bank, meta, cfg.n_envs, cfg.hasp_interval, seed, cfg.device,
                                         hardest_first=cfg.hasp_opponent == "hardest")
    env = HASPEnv(engine, bank, cfg.hasp_interval, opponent, rewards.GeneralsReward(cfg.step_penalty), cfg.gamma)
    ppo_cfg = hasp_ppo_config(cfg, seed, iterations)

    def after_iteration(row, net, optimizer) -> bool:
        history.append(row)
        if latest is not None:
            latest.load_state_dict(net.state_dict())  # the pool's latest self plays as HASP does now
        return bool(on_iteration and on_iteration(history, net, optimizer))
    ppo.train(env, meta, ppo_cfg, learner_seats=env.seats if opponent is None else (0,), desc=log_desc,
              progress=cfg.progress, start_iteration=len(history), optimizer_state=optimizer_state,
              on_iteration=after_iteration)
    return meta.cpu(), ppo_cfg, history


def train_hasp(run: Run, cfg: pipeline.GeneralsConfig, name: str, seed: int, subs: list[str]) -> dict:
    """Algorithm 1, lines 11-14: a fresh high-level policy over the run's frozen sub-policies with
    the settings of ``cfg``, saved as <name>.pt, resumable part-way as the PPO stages of csp.py are."""
    state, started = run.load_resume(), time.perf_counter()
    done_seconds = 0.0 if state is None else state["seconds"]
    meta, ppo_cfg, history = hasp_training(
        cfg, [run.path(f) for f in subs], run.path("bc.pt"), seed, cfg.hasp_iterations, name, state,
        lambda history, net, optimizer: run.save_progress(run.path(f"logs/{name}.csv"), history, net, optimizer,
                                                          cfg.hasp_iterations,
                                                          done_seconds + time.perf_counter() - started))
    seconds, samples = done_seconds + time.perf_counter() - started, history[-1]["samples"]
    nets.save_checkpoint(run.path(f"{name}.pt"), meta, dict(
        config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed,
        iterations=cfg.hasp_iterations, seconds=seconds, samples=samples, metrics=history[-1],
        interval=cfg.hasp_interval, sub_policies=list(subs),
        sub_policy_sha256=[nets.file_digest(run.path(f)) for f in subs]))
    run.resume_path().unlink(missing_ok=True)
    return dict(files=[f"{name}.pt"], seconds=seconds, samples=samples)


def hasp_policies(run: Run, subs: list[str]) -> tuple[list[str], list[str]]:
    """Ours (hasp_<k>.pt, the run's settings) and the paper's (hasp_paper_<k>.pt, paper_config),
    trained unless --eval-only -> (ours, the paper's)."""
    cfg, paper = run.cfg, pipeline.paper_config(run.cfg)
    runs = [(cfg, f"hasp_{k}", cfg.seed + k) for k in range(cfg.hasp_seeds)]
    runs += [(paper, f"hasp_paper_{k}", cfg.seed + k) for k in range(cfg.paper_hasp_seeds)]
    if cfg.eval_only:
        for _, name, _ in runs:
            if name not in run.manifest["stages"] or not run.path(f"{name}.pt").is_file():
                raise FileNotFoundError(f"--eval-only: {run.path(name + '.pt')} is not in the run; "
                                        f"train it without --eval-only")
    else:  # the seeds need nothing of each other: with --ray they train side by side

        def stage(settings, name: str, seed: int):
            inputs = [*subs, *(["bc.pt"] if settings.meta_trunk == "clone" else [])]  # the clone's layers, if used
            run.stage(name, pipeline.generals_stage_key(cfg, name), inputs,
                      lambda: train_hasp(run, settings, name, seed, subs), remote=True)
        run.side_by_side(*[lambda r=r: stage(*r) for r in runs])
    ours = [f"{name}.pt" for _, name, _ in runs[:cfg.hasp_seeds]]
    papers = [f"{name}.pt" for _, name, _ in runs[cfg.hasp_seeds:]]
    run.set_members(hasp=ours, hasp_paper=papers)
    return ours, papers


def member_labels(run_dir: Path, members: list[str]) -> list[str]:
    """Each member's name in a pool's tables (``members``: paths relative to ``run_dir``): its
    file's stem, or folder/stem where two members share a stem (csp_1.pt of two runs)."""
    stems = [Path(m).stem for m in members]
    folder = [Path(os.path.normpath(Path(run_dir, m))).parent.name for m in members]
    return [f"{f}/{stem}" if stems.count(stem) > 1 else stem for f, stem in zip(folder, stems)]


def score_matrix(run: Run, members: list[str], games: int, seed: int) -> np.ndarray:
    """(n, n): the score of row against column (win 1, draw 1/2) between ``members`` (checkpoint specs
    of the run) over ``games`` games a pair on the maps of ``seed``, seats alternated; 1/2 on the
    diagonal, by symmetry; score[j, i] = 1 - score[i, j]."""
    n, labels = len(members), member_labels(run.dir, members)
    score = np.full((n, n), 0.5)
    for i in range(n):
        for j in range(i + 1, n):
            result = evaluate.cached(run, f"{labels[i]} vs {labels[j]}", members[i], members[j], games, seed)
            score[i, j], score[j, i] = result["score"], 1 - result["score"]
    return score


def nash_mixture(run: Run, members: list[str], stage: str = "hasp_nash") -> tuple[str, np.ndarray, list[float]]:
    """The LP route of section 3.3 on generals: the empirical payoff matrix between ``members``
    (the sub-policies, and for the variant the self-play seeds too; 2 * score - 1 of row against
    column on the evaluation maps: antisymmetric, zero-sum), its Nash mixture by solve_nash, saved as
    <stage>.pt: a MixturePolicy that draws one of them per game.
    -> (<stage>.pt, the payoff matrix, the mixture's weights in the order of ``members``)."""
    cfg = run.cfg
    payoff = 2 * score_matrix(run, members, cfg.nash_games, cfg.eval_maps) - 1
    mixture, value = evaluate.solve_nash(payoff)
    name = f"{stage}.pt"

    def build() -> dict:
        nets.save_checkpoint(run.path(name), nets.MixturePolicy(mixture.tolist()), dict(
            interval=0, payoff=payoff.tolist(), game_value=value, games_per_pair=cfg.nash_games,
            sub_policies=list(members), sub_policy_sha256=[nets.file_digest(run.path(f)) for f in members]))
        return dict(files=[name], mixture=mixture.tolist(), game_value=value)
    record = run.stage(stage, dict(games_per_pair=cfg.nash_games, seed=cfg.eval_maps), members, build)
    print(f"  Nash mixture over {', '.join(f.removesuffix('.pt') for f in members)}: "
          + " ".join(f"{w:.2f}" for w in record["mixture"]) + f" (game value {record['game_value']:+.3f})")
    return name, payoff, record["mixture"]


def pool_report(pool: dict) -> str:
    """A pool's diversity (pool_diversity) in a few lines."""
    names, criteria = pool["members"], pool["criteria"]
    lines = [f"  {name}: " + " ".join(f"{100 * s:5.1f}" if i != j else "    -" for j, s in enumerate(row))
             + f"   Nash {w:.2f}" for i, (name, row, w) in enumerate(zip(names, pool["score"], pool["nash"]))]
    lines += [f"  dominant: {', '.join(pool['dominant']) or 'none'}; Nash support {', '.join(pool['nash_support'])}; "
              f"effective diversity {pool['effective_diversity']:.3f}",
              f"  best-response gain {pool['gain']:.1f} points over {pool['best_single']} (worst case), "
              f"{pool['gain_mean']:.1f} over {pool['best_single_mean']} (mean); 3-cycles >= "
              f"{evaluate.POOL_CRITERIA['cycle_score']:.0%}: {len(pool['cycles'])}",
              "  criteria: " + ", ".join(f"{k} {'met' if v else 'not met'}" for k, v in criteria.items())]
    return "\n".join(lines)


def best_per_opponent(evaluations: dict, agents: list[str], opponents: list[str]) -> dict:
    """What a perfect per-game pick among ``agents`` would get: for each opponent the agent with
    the highest mean reward against it, and the min over opponents of those rewards."""
    rows = {}
    for o in opponents:
        best = max(agents, key=lambda a: evaluations[a][o]["mean_reward"])
        rows[o] = dict(agent=best, reward=evaluations[best][o]["mean_reward"], score=evaluations[best][o]["score"])
    rows["min"] = dict(reward=min(rows[o]["reward"] for o in opponents))
    return rows


def evaluate_table4(run: Run, hasp: list[str], subs: list[str], paper: list[str] = ()) -> dict:
    """Every agent of Table 4 (``hasp``: ours, ``paper``: the paper's HASP seeds) against every
    held-out agent and FloBot, on the same seeded maps;
    with --references also each sub-policy alone, the best of them per opponent, Random-Ens with one
    pick per game and the LP route (HASP-Nash; with the self-play seeds among its candidates too)."""
    cfg = run.cfg
    opponents = {**run.members("heldout", "python csp.py --game generals"), "FloBot": "flobot"}

    def against_all(agents: dict) -> dict:
        return {agent: {o: evaluate.cached(run, f"{agent} vs {o}", spec, opponent, cfg.hasp_eval_games, cfg.eval_maps)
                        for o, opponent in opponents.items()} for agent, spec in agents.items()}
    agents = {**{f"HASP seed {k}": name for k, name in enumerate(hasp)},
              **{f"{pipeline.PAPER_HASP} seed {k}": name for k, name in enumerate(paper)}, "Random-Ens": "random-ens"}
    evaluations = against_all(agents)
    references = cfg.references or "references" in run.results().get("hasp", {})  # once asked for, kept
    if references:
        alone = {f.removesuffix(".pt"): f for f in subs}
        nash, payoff, _ = nash_mixture(run, subs)
        extra = {**alone, "Random-Ens per game": "random-ens-game", "HASP-Nash": nash}
        evaluations.update(against_all(extra))
    # the self-play seeds last: another command may still be training them (csp.py --only selfplay),
    # and everything above is kept in evaluations.json meanwhile
    selfplay = {f"Self-Play seed {k}": name
                for k, name in enumerate(run.members("selfplay", "python csp.py --game generals"))}
    evaluations.update(against_all(selfplay))
    methods = {"HASP": [a for a in agents if a.startswith("HASP seed")],
               **({pipeline.PAPER_HASP: [a for a in agents if a.startswith(pipeline.PAPER_HASP)]} if paper else {}),
               "Random-Ens": ["Random-Ens"], "Self-Play": list(selfplay)}
    table5 = {o: np.mean([evaluations[a][o]["choices"] for a in methods["HASP"]], axis=0).tolist() for o in opponents}
    out = dict(table4=evaluate.table4(evaluations, methods), table5=table5)
    if references:
        # the variant: the self-play seeds join the candidates, so the LP can prefer them
        nash_sp, payoff_sp, mixture_sp = nash_mixture(run, [*subs, *selfplay.values()], "hasp_nash_selfplay")
        extra["HASP-Nash with Self-Play"] = nash_sp
        evaluations.update(against_all({"HASP-Nash with Self-Play": nash_sp}))
        out["references"] = evaluate.table4(evaluations, {name: [name] for name in extra})
        out["best_sub_policy"] = best_per_opponent(evaluations, list(alone), list(opponents))
        out["nash_choices"] = {o: evaluations["HASP-Nash"][o]["choices"] for o in opponents}
        out["sub_policy_payoff"] = payoff.tolist()   # what a selector facing the pool could gain by telling them apart
        out["nash_selfplay"] = dict(members=[*alone, *(f.removesuffix(".pt") for f in selfplay.values())],
                                    payoff=payoff_sp.tolist(), mixture=mixture_sp)
    return out


def gif_game(run: Run, hasp_file: str, subs: list[str]) -> dict:
    """One seeded game of HASP (red) against FloBot (blue) as a captioned GIF."""
    cfg = run.cfg

    def build():
        game = evaluate.match(str(run.path(hasp_file)), "flobot", 1, cfg.seed, min(cfg.max_ticks, cfg.gif_ticks),
                              cfg.step_penalty, cfg.device, gif=run.path("hasp_vs_flobot.gif"), precision=cfg.precision)
        outcome = "won" if game["wins"] else "drew" if game["draws"] else "lost"
        return dict(files=["hasp_vs_flobot.gif"], outcome=outcome)
    key = dict(seed=cfg.seed, gif_ticks=cfg.gif_ticks, max_ticks=cfg.max_ticks)
    return run.stage("gif", key, [hasp_file, *subs], build, remote=True)


def run_generals(run: Run) -> None:
    subs = run.members("sub_policies", "python csp.py --game generals")
    with run.group("HASP seeds"):  # their up-to-date stages in one line
        hasp, paper = hasp_policies(run, subs)
    results = evaluate_table4(run, hasp, subs, paper)
    stages = run.manifest["stages"]
    # HASP's budget: every sub-policy's PPO samples plus its own (mean over seeds), beside the baseline's
    results["hasp_total_samples"] = (sum(stages[s.removesuffix(".pt")]["samples"] for s in subs)
                                     + float(np.mean([stages[h.removesuffix(".pt")]["samples"] for h in hasp])))
    results["selfplay_samples"] = stages["selfplay_0"]["samples"]
    run.write_results("hasp", results)
    gif = gif_game(run, hasp[0], subs)
    flo = results["table4"]["HASP"]["FloBot"]
    for method, rows in results["table4"].items():
        print(f"{method:>10}: " + "  ".join(f"{o}={r['reward']:+.3f}" for o, r in rows.items()))
    print(f"HASP win rate against FloBot: {flo['win_rate']:.1%} (95% CI {flo['win_ci'][0]:.1%}-{flo['win_ci'][1]:.1%}, "
          f"{flo['games']} games; paper: 77%)")
    print(f"GIF game (seed {run.cfg.seed}): HASP {gif['outcome']}")
    print(run.report("hasp_vs_flobot.gif", "results.json", "evaluations.json", "manifest.json"))


def pool_member(run: Run, checkpoint: str) -> str:
    """A checkpoint named on the command line (a path, or a name in the run directory) as a spec of
    the run: its path relative to the run directory, so that the records name no folder of this machine."""
    if Path(checkpoint).is_file():
        return os.path.relpath(checkpoint, run.dir)
    if run.path(checkpoint).is_file():
        return checkpoint
    raise FileNotFoundError(f"no checkpoint {checkpoint} (nor {run.path(checkpoint)})")


def member_style(run: Run, member: str, label: str, games: int) -> dict:
    """evaluate.style_stats of a pool member (a spec of the run: kept as a stage record, so a rerun
    plays nothing) on the evaluation maps."""
    cfg = run.cfg

    def measure() -> dict:
        return evaluate.style_stats(str(run.path(member)), games, cfg.eval_maps, cfg.max_ticks, cfg.device,
                                    precision=cfg.precision)
    key = dict(games=games, seed=cfg.eval_maps, max_ticks=cfg.max_ticks)
    return run.stage(f"style {label}", key, [member], lambda: dict(files=[], style=measure()),
                     at_least="games")["style"]


def pool_main(argv: list[str]) -> int:
    """python hasp.py pool: the diversity of a pool (pool_diversity) before any high-level policy is
    trained over it, kept in the run's results.json (section pool) for plots.py's tables.md."""
    parser = argparse.ArgumentParser(prog="hasp.py pool", description=(
        "The diversity of a pool of generals checkpoints (by default the run's sub-policies): their score "
        "matrix on the run's evaluation maps, dominant members, the Nash mixture, the effective diversity, "
        "the best-response gain and the 3-cycles, against the criteria a pool must meet before HASP is "
        "trained over it; with --style-games, how each member plays (land by half, cities, first contact) "
        "beside the run's FloBot clone. Kept in results.json; python plots.py puts it in tables.md."))
    parser.add_argument("checkpoints", nargs="*", help="the members (paths, or names in the run directory); "
                                                       "default: the run's sub-policies")
    parser.add_argument("--run-dir", default="runs/generals", help="the generals run whose maps, settings and "
                                                                   "evaluation cache are used (default %(default)s)")
    parser.add_argument("--name", help="the pool's name in results.json (default: sub_policies, or the members' "
                                       "names joined by commas)")
    parser.add_argument("--games", type=int, help="games per pair, seats alternated (default: the run's "
                                                  "--nash-games)")
    parser.add_argument("--style-games", type=int, default=100, help="self-play games of each member for its "
                                                                     "style statistics (0: none; default %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (default %(default)s)")
    args = parser.parse_args(argv)
    for name, least in dict(games=2, style_games=0, threads=1).items():
        if getattr(args, name) is not None and getattr(args, name) < least:
            parser.error(f"--{name.replace('_', '-')} must be at least {least}, got {getattr(args, name)}")

    def body() -> None:
        run = Run.open(pipeline.GeneralsConfig, "generals", dict(run_dir=args.run_dir, threads=args.threads),
                       existing=True)
        members = ([pool_member(run, c) for c in args.checkpoints] if args.checkpoints
                   else run.members("sub_policies", "python csp.py --game generals"))
        if len(members) < 2 or len(set(members)) < len(members):
            raise ValueError(f"a pool needs at least two different members, got {', '.join(members) or 'none'}")
        labels = member_labels(run.dir, members)
        name = args.name or ("sub_policies" if not args.checkpoints else ",".join(labels))
        games = args.games or run.cfg.nash_games
        score = score_matrix(run, members, games, run.cfg.eval_maps)
        pool = dict(members=labels, files=members, games=games, seed=run.cfg.eval_maps,
                    score=score.tolist())
        if args.style_games:
            clone = ["bc.pt"] if run.path("bc.pt").is_file() else []
            pool["style"] = {label: member_style(run, m, label, args.style_games)
                             for m, label in zip([*clone, *members], member_labels(run.dir, [*clone, *members]))}
        print(f"pool {name} ({games} games a pair, the maps of seed {run.cfg.eval_maps}):")
        print(pool_report(evaluate.pool_diversity(score, pool["members"])))
        run.write_results("pool", {name: pool}, merge=True)
        print(run.report("results.json", "evaluations.json", "manifest.json"))
    return pipeline.guarded(body, "the games played so far are kept in evaluations.json; rerun to go on")


# =========================================================================== the HASP benchmark
#
# The high-level policy trained over a finished run's frozen sub-policies with given settings,
# scored at sample milestones against the run's held-out agents and FloBot on the run's Table 4
# maps (python hasp.py bench). Table 4's reference rows of that run (hasp.py --references) are
# the bar: each sub-policy alone, the best per opponent, Random-Ens, the LP route, Self-Play.


def sub_run_files(sub_run: Path) -> tuple[list[Path], Path, dict[str, Path]]:
    """A finished run's sub-policies, FloBot clone and held-out agents {name: path}, from its manifest."""
    members = pipeline.read_json(sub_run / "manifest.json", "run manifest").get("members", {})
    if "sub_policies" not in members or "heldout" not in members:
        raise FileNotFoundError(f"--sub-run {sub_run} has no sub-policies or held-out agents; run csp.py first")
    return ([sub_run / f for f in members["sub_policies"]], sub_run / members.get("bc", "bc.pt"),
            {name: sub_run / f for name, f in members["heldout"].items()})


def bench_inputs(cfg: pipeline.HASPBenchConfig) -> list[Path]:
    """Every file an arm of the benchmark reads: its sub-run's manifest, sub-policies, clone and held-out agents."""
    sub_run = Path(pipeline.from_record(cfg).sub_run)
    if not (sub_run / "manifest.json").is_file():
        raise FileNotFoundError(f"--sub-run {sub_run}: no such run directory (no manifest.json)")
    subs, clone, heldout = sub_run_files(sub_run)
    return [sub_run / "manifest.json", *subs, clone, *heldout.values()]


class HASPBench:
    """One folder of the HASP benchmark: bench.json (the settings' key, the scores at each
    milestone, ``final``), resume.pt (the network, Adam's state, the per-iteration history and the
    clock: all a rerun needs to resume; removed once finished), hasp.pt (the latest scored policy,
    playable by evaluate.py) and logs/train.csv."""

    def __init__(self, cfg: pipeline.HASPBenchConfig):
        cfg = pipeline.from_record(cfg)
        self.cfg, self.dir = cfg, Path(cfg.run_dir)
        sub_run = Path(cfg.sub_run)
        if not (sub_run / "manifest.json").is_file():
            raise FileNotFoundError(f"--sub-run {sub_run}: no such run directory (no manifest.json)")
        self.subs, self.clone, heldout = sub_run_files(sub_run)
        self.opponents = {**{name: str(f) for name, f in heldout.items()}, "FloBot": "flobot"}
        self.precision = nets.resolve_precision(cfg.precision, cfg.device)
        self.compiled = nets.resolve_compile(cfg.compile, cfg.device)
        (self.dir / "logs").mkdir(parents=True, exist_ok=True)
        nets.remove_stale_temp_files(self.dir)
        self.record_path, self.state_path = self.dir / "bench.json", self.dir / "resume.pt"
        # what the arm is: not how it runs, and a setting added later left out at the value earlier runs had
        runtime, before = options.runtime_fields(pipeline.HASPBenchConfig), options.later_values(pipeline.HASPBenchConfig)
        self.key = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in runtime and before.get(k, ...) != v}
        self.key["sub_policy_sha256"] = [nets.file_digest(f) for f in self.subs]
        self.record = (pipeline.read_json(self.record_path, "HASP benchmark record") if self.record_path.exists()
                       else dict(key=self.key, points=[]))
        changed = [k for k in self.key if self.record["key"].get(k) != self.key[k]]
        if changed:
            raise ValueError(f"{self.dir} was trained with other settings or sub-policies ({', '.join(changed)}); "
                             f"use another --run-dir")
        self.marks = pipeline.milestones(cfg.eval_samples, "--eval-samples")
        seats = 2 if cfg.hasp_opponent == "self" else 1
        self.ticks_per_iteration = cfg.n_envs * cfg.n_steps * seats * cfg.hasp_interval
        self.iterations = -(-cfg.samples // self.ticks_per_iteration)
        self.state = nets.load_plain(self.state_path, "HASP benchmark state") if self.state_path.exists() else None
        self.clock = pipeline.LearnerClock(*((self.state["train_seconds"], self.state["cpu_seconds"]) if self.state
                                        else (0.0, 0.0)))
        self.scored = {p["ticks"] for p in self.record["points"]}

    def save_policy(self, meta: torch.nn.Module, ticks: int) -> Path:
        """hasp.pt: the policy as a HASP checkpoint, its sub-policies named relative to this folder."""
        path = self.dir / "hasp.pt"
        nets.save_checkpoint(path, meta, dict(
            bench=self.key, ticks=ticks, interval=self.cfg.hasp_interval, cpu_seconds=self.clock.cpu,
            sub_policies=[os.path.relpath(f, self.dir) for f in self.subs],
            sub_policy_sha256=self.key["sub_policy_sha256"]))
        return path

    def score(self, meta: torch.nn.Module, ticks: int) -> None:
        """Save the policy and score it against every held-out agent and FloBot."""
        cfg, path = self.cfg, self.save_policy(meta, ticks)
        against = {}
        for name, spec in self.opponents.items():
            result = evaluate.match(str(path), spec, cfg.eval_games, cfg.eval_seed, cfg.max_ticks, cfg.step_penalty,
                                    cfg.device, precision=self.precision)
            against[name] = {k: result[k] for k in ("games", "wins", "draws", "losses", "score", "score_ci",
                                                    "win_rate", "win_ci", "mean_reward", "reward_ci", "mean_ticks",
                                                    "choices")}
            print(f"  {ticks:>9,} ticks vs {name}: {evaluate.describe(result)}")
        point = dict(ticks=ticks, decisions=ticks // cfg.hasp_interval, train_seconds=self.clock.wall,
                     cpu_seconds=self.clock.cpu, precision=self.precision, against=against,
                     min_reward=min(r["mean_reward"] for r in against.values()),
                     min_score=min(r["score"] for r in against.values()))
        self.record["points"] = sorted([p for p in self.record["points"] if p["ticks"] != ticks] + [point],
                                       key=lambda p: p["ticks"])
        self.scored.add(ticks)
        pipeline.write_json(self.record_path, self.record)

    def after_iteration(self, history: list[dict], net: torch.nn.Module, optimizer: torch.optim.Optimizer) -> bool:
        """hasp_training's hook: log, save the state, score at the milestones. The high-level network
        is small, so its state is saved after every iteration: a killed arm loses one at most."""
        self.clock.tick()
        ticks = len(history) * self.ticks_per_iteration
        nets.write_csv(self.dir / "logs" / "train.csv", [dict(row, ticks=(i + 1) * self.ticks_per_iteration)
                                                         for i, row in enumerate(history)])
        passed = [m for m in self.marks if ticks - self.ticks_per_iteration < m <= ticks]
        if ticks < self.iterations * self.ticks_per_iteration:
            nets.atomic_write(self.state_path, lambda f: torch.save(dict(
                net=net.state_dict(), optimizer=optimizer.state_dict(), history=history,
                train_seconds=self.clock.wall, cpu_seconds=self.clock.cpu), f))
        if passed and ticks not in self.scored:
            self.score(copy.deepcopy(net).cpu(), ticks)
        self.clock.resume()  # the evaluation's time is not training time
        return False

    def run(self) -> dict:
        cfg = self.cfg
        if 0 in self.marks and 0 not in self.scored:
            torch.manual_seed(2000 + cfg.seed)
            engine_channels = generals_env.N_MEMORY_CHANNELS if cfg.observation == "memory" else generals_env.N_CHANNELS
            self.score(new_meta_policy(cfg, engine_channels, len(self.subs), self.clone), 0)
        done = len(self.state["history"]) if self.state else 0
        finished = "final" in self.record and self.record["final"]["ticks"] >= self.iterations * self.ticks_per_iteration
        if not finished and done < self.iterations:
            if self.state:
                print(f"resuming {self.dir} at iteration {done} of {self.iterations}")
            run_cfg = dataclasses.replace(cfg, precision=self.precision, compile="on" if self.compiled else "off")
            self.clock.resume()
            meta, _, history = hasp_training(run_cfg, self.subs, self.clone, 2000 + cfg.seed, self.iterations,
                                             f"hasp bench {self.dir.name}", self.state, self.after_iteration)
            ticks = len(history) * self.ticks_per_iteration
            if ticks not in self.scored:
                self.score(meta, ticks)
        self.record["final"] = self.record["points"][-1]
        pipeline.write_json(self.record_path, self.record)
        self.state_path.unlink(missing_ok=True)  # finished: the resume state has done its job
        return self.record


def bench_summary(cfg: pipeline.HASPBenchConfig) -> str:
    final = HASPBench(cfg).run()["final"]
    return (f"{cfg.run_dir}: {final['ticks']:,} ticks, {final['cpu_seconds'] / 60:.1f} CPU min, min reward "
            f"{final['min_reward']:+.3f}, " + ", ".join(f"{o} {100 * r['score']:.1f}%"
                                                      for o, r in final["against"].items()))


# The sub-policies' PPO flags (csp.py's, tagged ppo=) that the high-level policy's PPO does not read
# (not tagged hasp_ppo=): it has its own (--hasp-iterations, --hasp-update-epochs, --hasp-lr,
# --hasp-ent-coef) and PPOConfig's defaults for the rest; --gamma it reads as the discount of a pick.
# hasp.py refuses them, so that none is given to it in the belief that it applies.
NOT_HASP_PPO = sorted({f.name for f in dataclasses.fields(pipeline.GeneralsConfig)
                       if "ppo" in f.metadata and "hasp_ppo" not in f.metadata} - {"gamma"})


def refused_flags(argv: list[str]) -> list[str]:
    """The flags of ``argv`` that are NOT_HASP_PPO's."""
    flags = {pipeline.flag(name) for name in NOT_HASP_PPO} | {f"--no-{pipeline.flag(name)[2:]}" for name in NOT_HASP_PPO}
    return [a.split("=")[0] for a in argv if a.split("=")[0] in flags]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sweep"]:
        return pipeline.benchmark_sweep(pipeline.HASPBenchConfig, argv[1:], "Arms of the HASP benchmark on several seeds.",
                                        bench_summary, bench_inputs)
    if argv[:1] == ["pool"]:
        return pool_main(argv[1:])
    if argv[:1] == ["bench"]:
        return pipeline.benchmark_main(pipeline.HASPBenchConfig, argv[1:], "The HASP benchmark: the high-level policy "
                                       "trained over a run's frozen sub-policies, scored at tick milestones against "
                                       "the run's held-out agents and FloBot.", bench_summary, subcommand="bench")
    if refused_flags(argv):
        print(f"error: {', '.join(refused_flags(argv))}: the sub-policies' PPO (csp.py); the high-level policy's PPO "
              f"takes --hasp-iterations, --hasp-update-epochs, --hasp-lr and --hasp-ent-coef (python hasp.py --game "
              f"generals --help)", file=sys.stderr)
        return 1
    return pipeline.stage_main(argv, {"rps": run_rps, "generals": run_generals},
                               "HASP high-level policy and the evaluation against the test players "
                               "(python hasp.py bench --help: the HASP benchmark).",
                               help_groups=("run", "game", "hasp", "evaluation", "figures"), existing=True,
                               subcommands={"pool --help": "the diversity of a pool of checkpoints, before HASP is "
                                                           "trained over it",
                                            "bench --help": "the HASP benchmark: the high-level policy over a run's "
                                                            "frozen sub-policies",
                                            "sweep --help": "the HASP benchmark's arms x seeds, with --ray side by side"})


if __name__ == "__main__":
    sys.exit(main())
