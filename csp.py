"""Counter Self-Play (paper section 3.2, Algorithm 1 lines 1-9) and the conventional self-play baseline.

    python csp.py --game rps        # iterated RPS, section 4.2 (about a minute on 2 CPU cores)
    python csp.py --game generals   # generals.io 12x12, section 4.3 (hours; see README)
    python csp.py                   # both games in turn, RPS first
    python csp.py --quick           # both games at tiny budgets, in runs/quick/<game>

RPS: sub-policy 0 is the scripted ``repeat``; sub-policy i is a freshly initialised network
trained with PPO only against the frozen sub-policy i-1 for a fixed number of iterations, so
sub-policies differ in style, not strength. The self-play baseline trains one network in both
seats with the same budget, once per seed.

Generals: FloBot demonstrations and behavioural cloning (``bc.pt``, the imitation warm start);
the seed sub-policy, trained by self-play with an achievement reward for land on the top half
(``csp_0.pt``); Counter Self-Play, each generation from the BC weights against the frozen
previous one with the paper's reward only (``csp_1.pt`` ...); held-out test agents with other
achievement rewards (``heldout_*.pt``); the diversity test of Table 3 (``vs_csp123.pt``); the
self-play baseline (``selfplay_<seed>.pt``, one checkpoint per round); and the inputs of the
sub-policies' t-SNE (``tsne_inputs.npz``).

Every stage is recorded in the run's ``manifest.json`` and skipped while it is up to date (see
``pipeline.Run``); evaluations go to ``evaluations.json`` and the derived tables to
``results.json``.
"""
from __future__ import annotations

import copy
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

import evaluate
import flobot
import generals_env
import nets
import pipeline
import ppo
import rewards
import rps_env
from pipeline import GeneralsConfig, RPSConfig, Run

# =========================================================================== iterated RPS


def train_rps_policy(cfg: RPSConfig, seed: int, opponent: nn.Module | None, log_path: Path,
                     desc: str) -> tuple[nn.Module, dict]:
    """A freshly initialised network trained by PPO against the frozen ``opponent`` (None: self-play)."""
    torch.manual_seed(seed)
    net = (nets.SymmetricPolicy(cfg.hidden) if cfg.network == "symmetric"
           else nets.MLPPolicy(rps_env.OBS_DIM, rps_env.N_ACTIONS, cfg.hidden))
    ppo_cfg = ppo.config_of(cfg, seed=seed)   # the stage's flags tagged ppo=, this policy's seed
    seats, opponents = ((0, 1), []) if opponent is None else (
        (0,), [nets.PolicyAgent(opponent, cfg.n_envs, 1, cfg.device)])
    started = time.perf_counter()
    history = ppo.train(rps_env.RPSEnv(cfg.n_envs), net, ppo_cfg, learner_seats=seats, opponents=opponents,
                        log_path=log_path, desc=desc, progress=cfg.progress)
    metadata = dict(config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed,
                    iterations=cfg.iterations, seconds=time.perf_counter() - started, samples=history[-1]["samples"],
                    metrics=history[-1])
    return net.cpu(), metadata


def save_stage(run: Run, name: str, net: nn.Module, metadata: dict) -> dict:
    """Save a stage's checkpoint; the facts its manifest record keeps."""
    nets.save_checkpoint(run.path(name), net, metadata)
    return dict(files=[name], seconds=metadata.get("seconds", 0.0), samples=metadata.get("samples", 0))


def run_rps(run: Run) -> None:
    cfg, key = run.cfg, pipeline.stage_key(run.cfg, "policy")
    repeat = nets.TablePolicy.of(rps_env.scripted_table("repeat"))
    wins, exploitability = [], []  # said once per group, after it: a rerun of the whole run stays a few lines
    with run.group("sub-policies (csp_0: the scripted repeat)"):
        run.stage("csp_0", {}, [], lambda: save_stage(run, "csp_0.pt", repeat, dict(config=dataclasses.asdict(cfg),
                                                                                      scripted="repeat")))
        for i in range(1, cfg.n_subpolicies):
            against = nets.load_checkpoint(run.path(f"csp_{i - 1}.pt"))[0]
            run.stage(f"csp_{i}", key, [f"csp_{i - 1}.pt"], lambda: save_stage(run, f"csp_{i}.pt", *train_rps_policy(
                cfg, cfg.seed + i, against, run.path(f"logs/csp_{i}.csv"), f"csp_{i} vs csp_{i - 1}")))
            net = nets.load_checkpoint(run.path(f"csp_{i}.pt"))[0]
            wins.append(rps_env.win_rate(nets.network_table(net), nets.network_table(against)))
    print(f"  csp_1 .. csp_{cfg.n_subpolicies - 1}: win rate against the previous one (exact) "
          + " ".join(f"{w:.1%}" for w in wins))
    with run.group("self-play seeds"):
        for k in range(cfg.selfplay_seeds):
            seed = cfg.seed + k
            run.stage(f"selfplay_{seed}", key, [], lambda: save_stage(run, f"selfplay_{seed}.pt", *train_rps_policy(
                cfg, seed, None, run.path(f"logs/selfplay_{seed}.csv"), f"self-play seed {seed}")))
            net = nets.load_checkpoint(run.path(f"selfplay_{seed}.pt"))[0]
            exploitability.append(rps_env.exploitability(nets.network_table(net)))
    if exploitability:
        print("  self-play seeds: exploitability (exact) " + " ".join(f"{e:.3f}" for e in exploitability))
    run.set_members(sub_policies=[f"csp_{i}.pt" for i in range(cfg.n_subpolicies)],
                    selfplay=[f"selfplay_{cfg.seed + k}.pt" for k in range(cfg.selfplay_seeds)])
    print(run.report("manifest.json"))


# =========================================================================== demonstrations and BC

def discounted_returns(ticks_left: np.ndarray, last_reward: np.ndarray, step_penalty: float,
                       gamma: float) -> np.ndarray:
    """The paper's discounted return from a tick with ``ticks_left`` rewards still to come:
    -step_penalty on each but the last, ``last_reward`` (+-1 at a capture, else -step_penalty)
    on the last. Arrays broadcast."""
    n = ticks_left.astype(np.float64)
    return -step_penalty * (1 - gamma ** (n - 1)) / (1 - gamma) + gamma ** (n - 1) * last_reward


def record_games(cfg: GeneralsConfig, env, players: list, recorded: np.ndarray, first_game: int,
                 labeler=None) -> dict[str, np.ndarray]:
    """Play env's games (autoreset off) to their end and keep one sample per tick and recorded seat
    ((n, 2) bool): the seat's observation (M, C, H, W) int16, action mask (M, A), label (M,) (the
    action the seat executed, or ``labeler(env, obs, info, actions, active)`` -> (n, 2)'s), tick
    (M,), game (M,) (first_game + slot), seat (M,), and the seat's discounted return from that
    tick on (M,) float32 (the paper's reward, ``cfg.gamma``), and the seat's potential Phi there
    (M,) float32 (``rewards.potential``; with the return, the value targets). The samples of one
    game and seat come in time order."""
    parts = {k: [] for k in ("obs", "mask", "actions", "tick", "game", "seat", "potential")}

    def record(env, obs, info, actions, active):
        games, seats = np.nonzero(active[:, None] & recorded)
        labels = actions if labeler is None else labeler(env, obs, info, actions, active)
        for key, value in (("obs", obs), ("mask", info["action_mask"]), ("actions", labels)):
            parts[key].append(value[games, seats])
        parts["tick"].append(env.tick[games].copy())
        parts["game"].append(games)
        parts["seat"].append(seats)
        parts["potential"].append(rewards.potential(env)[games, seats].astype(np.float32))

    out = evaluate.play(env, players, cfg.step_penalty, on_step=record)
    samples = {k: np.concatenate(v) for k, v in parts.items()}
    games, seats = samples.pop("game"), samples["seat"]
    last_reward = np.where(out["terminated"][games], np.where(out["winner"][games] == seats, 1.0, -1.0),
                           -cfg.step_penalty)
    samples["returns"] = discounted_returns(out["ticks"][games] - samples["tick"], last_reward, cfg.step_penalty,
                                            cfg.gamma).astype(np.float32)
    samples["game"] = games + first_game
    return samples


def as_tensors(batches: list[dict]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.concatenate([b[k] for b in batches])) for k in batches[0]}


def collect_demonstrations(cfg: GeneralsConfig) -> dict[str, torch.Tensor]:
    """FloBot's games as training samples (see record_games; ``cfg.observation``'s planes), one per
    tick and FloBot seat: FloBot vs FloBot gives both seats, FloBot vs the random mover FloBot's
    seat, which alternates between games."""
    batches, plan = [], [("flobot", cfg.budget("demo_games")), ("random", cfg.budget("demo_random_games"))]
    bar = evaluate.tqdm(total=sum(n for _, n in plan), desc="demonstrations", disable=not cfg.progress, leave=False)
    for opponent, n_games in plan:
        for first in range(0, n_games, 64):
            n = min(64, n_games - first)
            first_game = first + (0 if opponent == "flobot" else 10 ** 6)
            env = generals_env.GeneralsEnv(n, max_ticks=cfg.max_ticks, autoreset=False,
                                           memory=cfg.observation == "memory", seed=cfg.seed * 7919 + first_game)
            if opponent == "flobot":
                players, expert = [flobot.FloBotAgent(n, (0, 1))], np.ones((n, 2), dtype=bool)
            else:
                flo_seat = np.arange(n) % 2
                players = [flobot.FloBotAgent(n, flo_seat[:, None]),
                           flobot.RandomAgent(n, (1 - flo_seat)[:, None], seed=cfg.seed + first)]
                expert = np.stack([flo_seat == 0, flo_seat == 1], axis=1)
            batches.append(record_games(cfg, env, players, expert, first_game))
            bar.update(n)
    bar.close()
    return as_tensors(batches)


def shadow_labels(cfg: GeneralsConfig, make_player, n_games: int, seed: int,
                  first_game: int = 2 * 10 ** 6) -> dict[str, torch.Tensor]:
    """DAgger's data: ``make_player`` (an agent factory: the clone) plays FloBot, seats alternated,
    while a shadow FloBot on the player's seat, fed the same views so that its plans follow the
    player's game, labels every state the player met with the move FloBot would execute there
    (see record_games for the samples)."""
    batches = []
    for first in range(0, n_games, 64):
        n = min(64, n_games - first)
        env = generals_env.GeneralsEnv(n, max_ticks=cfg.max_ticks, autoreset=False, seed=seed * 7919 + first,
                                       memory=cfg.observation == "memory")
        seat = (np.arange(n) % 2)[:, None]
        shadow = flobot.FloBotAgent(n, seat)

        def labeler(env, obs, info, actions, active):
            return shadow.place(shadow.act(env, obs, info["action_mask"], active), actions.copy())
        batches.append(record_games(cfg, env, [make_player(n, seat), flobot.FloBotAgent(n, 1 - seat)],
                                    np.concatenate([seat == 0, seat == 1], axis=1), first_game + first, labeler))
    return as_tensors(batches)


def value_targets(data: dict, cfg: GeneralsConfig) -> torch.Tensor:
    """What PPO's critic will estimate, from the demonstrations (M,): the discounted return of the
    reward PPO trains on. Potential-based shaping adds ``shaping * (gamma Phi(s') - Phi(s))`` per
    tick with Phi = 0 at a game's end (and at its symmetric start), so from tick t on it sums to
    ``-shaping * Phi(s_t)``: the shaped return is the paper's return minus ``shaping * Phi(s_t)``."""
    return data["returns"] - cfg.shaping * data["potential"]


def build_bc(run: Run) -> dict:
    """The imitation warm start: behavioural cloning of FloBot into a fresh ConvPolicy (with
    --bc-patience, early stopping on held-out games), then --dagger-rounds rounds of DAgger, each
    fitting the clone on all samples so far plus those its own games met, labelled by FloBot."""
    cfg, started = run.cfg, time.perf_counter()
    data = collect_demonstrations(cfg)  # cheap (FloBot plays about 15,000 ticks/s): never cached
    expert_samples = len(data["actions"])
    pass_share = float((data["actions"] == generals_env.pass_action(*data["obs"].shape[2:])).float().mean())
    torch.manual_seed(cfg.seed)
    net = nets.ConvPolicy(data["obs"].shape[1], channels=cfg.channels, n_shared=cfg.n_shared, n_head=cfg.n_head,
                         trunk=cfg.trunk, core=cfg.core)

    def fit(epochs: int, desc: str) -> dict:
        # held out: whole games when early stopping (consecutive states look alike), else samples
        return ppo.imitate(net, data["obs"], data["mask"], data["actions"],
                           groups=data["game"] if cfg.bc_patience else None,
                           sequences=data["game"] * 2 + data["seat"], window=cfg.bc_window,
                           value_targets=value_targets(data, cfg) if cfg.bc_value_coef else None,
                           vf_coef=cfg.bc_value_coef,
                           epochs=epochs, lr=cfg.bc_lr, patience=cfg.bc_patience or None, seed=cfg.seed,
                           device=cfg.device, precision=cfg.precision, desc=desc, progress=cfg.progress)
    metrics = fit(cfg.bc_epochs, "behavioural cloning")
    for r in range(cfg.dagger_rounds):
        labelled = shadow_labels(cfg, frozen(net, cfg), cfg.dagger_games, cfg.seed + pipeline.DAGGER_SEEDS + r,
                                 first_game=(2 + r) * 10 ** 6)  # game ids unique across rounds
        data = {k: torch.cat([data[k], labelled[k]]) for k in data}
        metrics = fit(cfg.dagger_epochs, f"DAgger round {r + 1}/{cfg.dagger_rounds}")
    facts = save_stage(run, "bc.pt", net.cpu(), dict(config=dataclasses.asdict(cfg), seed=cfg.seed,
                                                    samples=len(data["actions"]), pass_share=pass_share,
                                                    seconds=time.perf_counter() - started, metrics=metrics))
    return dict(facts, samples=0, demonstration_samples=expert_samples, pass_share=pass_share, metrics=metrics,
                dagger_samples=len(data["actions"]) - expert_samples)


# =========================================================================== generals.io: PPO stages

def frozen(net: nn.Module, cfg: GeneralsConfig):
    """(n_envs, seats) -> a PolicyAgent on a frozen copy of ``net``."""
    copied = copy.deepcopy(net)
    return lambda n, seats: nets.PolicyAgent(copied, n, seats, cfg.device, precision=cfg.precision)


def pool(members: list[nn.Module], weights: list[float], cfg: GeneralsConfig, seed: int):
    """(n_envs, seats) -> a PoolAgent of frozen copies: one member per game, drawn with ``weights``."""
    makers = [frozen(m, cfg) for m in members]
    return lambda n, seats: nets.PoolAgent([make(n, seats) for make in makers], weights, n, seats, seed=seed)


def style_coef(cfg: GeneralsConfig, done: int, iterations: int) -> float:
    """--csp-styles' bonus after ``done`` of ``iterations``: --achievement-coef, annealed linearly to 0 over
    the first third of the iterations, then the paper's reward alone."""
    return cfg.achievement_coef * max(0.0, 1.0 - done / max(1.0, iterations / 3))


def milestone_score(run: Run, net: nn.Module, name: str, against: str) -> float:
    """The score of ``net`` (being trained as ``name``) against checkpoint ``against`` of the run, over
    --milestone-games on the maps of seed + MILESTONE_MAPS: what --csp-margin stops on. The copy it plays
    from is removed after the games."""
    cfg, path = run.cfg, run.path(f"logs/{Path(name).stem}_milestone.pt")
    nets.save_checkpoint(path, copy.deepcopy(net).cpu(), dict(milestone_of=name))
    try:
        result = evaluate.match(str(path), str(run.path(against)), cfg.milestone_games, cfg.seed + pipeline.MILESTONE_MAPS,
                                cfg.max_ticks, cfg.step_penalty, cfg.device, precision=cfg.precision)
    finally:
        path.unlink(missing_ok=True)
    return result["score"]


def generals_ppo_config(cfg: GeneralsConfig, seed: int, iterations: int) -> ppo.PPOConfig:
    """The PPO settings of a generals policy: the stage's flags (tagged ppo=), this policy's seed and
    budget, compiled with --compile on (the run resolves auto)."""
    return ppo.config_of(cfg, seed=seed, iterations=iterations, compile=cfg.compile == "on")


def train_generals_policy(run: Run, name: str, start: str, seed: int, desc: str, opponent=None,
                          style: str | None = None, anneal_style: bool = False, margin_against: str | None = None) -> dict:
    """PPO from the weights of checkpoint ``start``, saved as ``name``: self-play in both seats when
    ``opponent`` (an agent factory) is None, else seat 0 against it; the paper's reward, plus the
    achievement bonus of ``style`` (a region or another of rewards.STYLES; with ``anneal_style``
    annealed to 0 over the first third of the iterations, style_coef) and the potential-based
    shaping of --shaping; with --kl-coef, kept near the FloBot imitator (bc.pt). With
    ``margin_against`` (a checkpoint of the run), every --milestone-iterations it plays that
    checkpoint and stops once it scores at least --csp-margin (the iterations are then a cap)."""
    cfg = run.cfg
    net = nets.load_checkpoint(run.path(start), expected_class="ConvPolicy")[0]
    iterations, seed = cfg.budget("iterations"), seed + cfg.ppo_seed
    ppo_cfg = generals_ppo_config(cfg, seed, iterations)
    env = generals_env.GeneralsEnv(cfg.n_envs, max_ticks=cfg.max_ticks, seed=seed, memory=cfg.observation == "memory")
    seats, opponents = ((0, 1), []) if opponent is None else ((0,), [opponent(cfg.n_envs, 1)])
    reward_fn = rewards.GeneralsReward(cfg.step_penalty, style, cfg.achievement_coef if style else 0.0,
                                       shaping=cfg.shaping, gamma=cfg.gamma)
    # a long stage saves its state every pipeline.RESUME_EVERY iterations: a killed run goes on from there
    state, log_path = run.load_resume(), run.path(f"logs/{Path(name).stem}.csv")
    history, optimizer_state, done_seconds, milestones = [], None, 0.0, []
    if state is not None:
        net.load_state_dict(state["net"])
        history, optimizer_state, done_seconds = state["history"], state["optimizer"], state["seconds"]
        milestones = state.get("milestones", [])
        print(f"  {desc}: resuming at iteration {len(history)} of {iterations}")
    if anneal_style:
        reward_fn.coef = style_coef(cfg, len(history), iterations)
    started = time.perf_counter()

    def after_iteration(row: dict, net: nn.Module, optimizer: torch.optim.Optimizer) -> bool:
        if anneal_style:   # the bonus this iteration's rollout was paid; the next one's
            row["achievement_coef"] = reward_fn.coef
            reward_fn.coef = style_coef(cfg, len(history) + 1, iterations)
        history.append(row)
        milestone = margin_against and len(history) % cfg.milestone_iterations == 0 and len(history) < iterations
        if milestone:
            score = milestone_score(run, net, name, margin_against)
            milestones.append(dict(iteration=len(history), samples=row["samples"], score=score))
            print(f"  {desc}: {score:.1%} against {Path(margin_against).stem} after {row['samples']:,} samples")
        run.save_progress(log_path, history, net, optimizer, iterations, done_seconds + time.perf_counter() - started,
                          extra=dict(milestones=milestones) if margin_against else None, now=bool(milestone))
        return bool(milestone) and milestones[-1]["score"] >= cfg.csp_margin
    stopped = milestones and milestones[-1]["iteration"] == len(history) and milestones[-1]["score"] >= cfg.csp_margin
    if not stopped:   # (stopped: a run killed after its stopping milestone, whose state was saved there)
        ppo.train(env, net, ppo_cfg, learner_seats=seats, opponents=opponents, reward_fn=reward_fn,
                  reference=load(run, "bc.pt") if cfg.kl_coef else None, desc=desc, progress=cfg.progress,
                  start_iteration=len(history), optimizer_state=optimizer_state, on_iteration=after_iteration)
    margin = dict(milestones=milestones, stopped_early=len(history) < iterations) if margin_against else {}
    record = save_stage(run, name, net.cpu(), dict(
        config=dataclasses.asdict(cfg), ppo_config=dataclasses.asdict(ppo_cfg), seed=seed, iterations=len(history),
        **({"achievement_region": style} if not anneal_style else {"achievement_style": style, "annealed": True}),
        seconds=done_seconds + time.perf_counter() - started, samples=history[-1]["samples"], metrics=history[-1],
        **margin))
    run.resume_path().unlink(missing_ok=True)
    return dict(record, **margin, **({"style": style} if anneal_style else {}))


def load(run: Run, name: str) -> nn.Module:
    return nets.load_checkpoint(run.path(name), expected_class="ConvPolicy")[0]


# =========================================================================== generals.io: the pipeline


def warm_start(run: Run) -> dict:
    """Algorithm 1, line 1 (first half): the FloBot imitator every later policy starts from."""
    cfg = run.cfg
    if cfg.bc_from:
        source = borrowed_bc(run)
        record = run.stage("bc", dict(bc_from=nets.file_digest(source / "bc.pt")), [], lambda: dict(
            copy_file(str(source / "bc.pt"), run.path("bc.pt")), **borrowed_bc_facts(source)))
    else:
        record = run.stage("bc", pipeline.generals_stage_key(cfg, "bc"), [], lambda: build_bc(run), remote=True)
    against = {name: evaluate.cached(run, f"bc vs {label}", "bc.pt", name, cfg.eval_games, cfg.eval_maps)
               for name, label in (("flobot", "FloBot"), ("random", "random mover"))}
    # how well it imitates on FloBot-vs-FloBot games of maps it never trained on (seed + 1000)
    games = max(2, cfg.eval_games // 5)
    imitation = run.stage("bc imitation", dict(games=games, seed=cfg.imitation_maps, max_ticks=cfg.max_ticks),
                          ["bc.pt"], lambda: dict(
        files=[], games=games, **evaluate.imitation(str(run.path("bc.pt")), games, cfg.imitation_maps, cfg.max_ticks,
                                                    cfg.device, precision=cfg.precision)), at_least="games",
                           remote=True)
    against_random = run.stage("bc imitation vs random", dict(games=games, seed=cfg.imitation_maps,
                                                              max_ticks=cfg.max_ticks), ["bc.pt"], lambda: dict(
        files=[], games=games, **evaluate.imitation(str(run.path("bc.pt")), games, cfg.imitation_maps, cfg.max_ticks,
                                                    cfg.device, precision=cfg.precision, against="random")),
        at_least="games", remote=True)
    run.say(f"  bc: held-out action accuracy {record['metrics']['val_accuracy']:.1%} on "
            f"{record['demonstration_samples']} FloBot samples ({record['pass_share']:.0%} of its actions are passes)")
    run.say(f"  bc imitates FloBot on unseen maps: {imitation['accuracy']:.1%} of {imitation['samples']} states, "
            f"its moves {imitation['move_accuracy']:.1%}")
    run.say(f"  and in FloBot-vs-random games: {against_random['accuracy']:.1%} of {against_random['samples']} "
            f"states")
    return dict(record["metrics"], samples=record["demonstration_samples"], pass_share=record["pass_share"],
                vs_flobot=against["flobot"], vs_random=against["random"],
                imitation={k: imitation[k] for k in ("games", "accuracy", "samples", "move_accuracy", "moves")},
                imitation_vs_random={k: against_random[k] for k in ("games", "accuracy", "samples", "move_accuracy",
                                                                    "moves")})


def borrowed_bc(run: Run) -> Path:
    """--bc-from, once it is known to hold a bc.pt made under this run's warm-start key."""
    source = Path(run.cfg.bc_from)
    manifest = source / "manifest.json"
    if not (source / "bc.pt").is_file() or not manifest.is_file():
        raise FileNotFoundError(f"--bc-from {source}: not a generals run directory with a bc.pt")
    record = pipeline.read_json(manifest, "run manifest")["stages"].get("bc", {})
    if record.get("key") != pipeline.generals_stage_key(run.cfg, "bc"):
        raise ValueError(f"--bc-from {source}: its bc.pt was made with other warm-start flags than this run's")
    return source


def borrowed_bc_facts(source: Path) -> dict:
    """What the source run recorded of its warm start (accuracy, samples, time), kept in this run's record."""
    record = pipeline.read_json(source / "manifest.json", "run manifest")["stages"]["bc"]
    facts = {k: v for k, v in record.items() if k not in ("key", "inputs", "files", "precision", "compiled")}
    return dict(facts, copied_from=str(source / "bc.pt"))


def counter_self_play(run: Run) -> list[dict]:
    """Algorithm 1, lines 1-9: the achievement-seeded sub-policy csp_0, then each generation from
    the BC weights (re-initialised), trained only against the frozen previous generation."""
    cfg = run.cfg
    if cfg.seed_policy:
        run.stage("csp_0", dict(seed_policy=nets.file_digest(checked_seed_policy(run))), ["bc.pt"],
                  lambda: copy_file(cfg.seed_policy, run.path("csp_0.pt")))
    else:
        run.stage("csp_0", pipeline.generals_stage_key(cfg, "csp_0"), ["bc.pt"], lambda: train_generals_policy(
            run, "csp_0.pt", "bc.pt", cfg.seed, "csp_0: self-play + top-half achievement", style="top"), remote=True)
    chain, last = [], 1 if cfg.until == "csp_1" else cfg.n_subpolicies
    styles = cfg.csp_styles.split(",") if cfg.csp_styles else []
    for i in range(1, last + 1):
        against = f"csp_{i - 1}.pt" if cfg.csp_opponent == "previous" else "csp_0.pt"
        style = styles[(i - 1) % len(styles)] if styles else None
        run.stage(f"csp_{i}", pipeline.generals_stage_key(cfg, f"csp_{i}"), ["bc.pt", against],
                  lambda: train_generals_policy(
                      run, f"csp_{i}.pt", "bc.pt", cfg.seed + i,
                      f"csp_{i} vs {Path(against).stem}" + (f" + {style} style" if style else ""),
                      opponent=frozen(load(run, against), cfg), style=style, anneal_style=style is not None,
                      margin_against=against if cfg.csp_margin else None), remote=True)
        # where the generation started (the BC weights) against the same opponent on the same maps,
        # so the chain table shows what training gained beside what the restart gave away; and
        # against FloBot, which no generation trains against
        name = Path(against).stem
        chain.append(dict(
            generation=i, vs_predecessor=evaluate.cached(run, f"csp_{i} vs {name}", f"csp_{i}.pt", against,
                                                      cfg.eval_games, cfg.eval_maps),
            start_vs_predecessor=evaluate.cached(run, f"bc vs {name}", "bc.pt", against, cfg.eval_games, cfg.eval_maps),
            vs_flobot=evaluate.cached(run, f"csp_{i} vs FloBot", f"csp_{i}.pt", "flobot", cfg.eval_games, cfg.eval_maps),
            **({k: run.manifest["stages"][f"csp_{i}"].get(k) for k in ("samples", "milestones")}
               if cfg.csp_margin else {}), **({"style": style} if style else {})))
    run.set_members(bc="bc.pt", sub_policies=[f"csp_{i}.pt" for i in range(last + 1)])
    return chain


def copy_file(source: str, target: Path) -> dict:
    """The same bytes (so evaluations cached by digest still apply); no training here."""
    data = Path(source).read_bytes()
    nets.atomic_write(target, lambda f: f.write(data))
    return dict(files=[target.name], copied_from=str(source), seconds=0.0, samples=0)


def checked_seed_policy(run: Run) -> str:
    """--seed-policy, once it is known to be a ConvPolicy of the clone's shape."""
    path, clone = run.cfg.seed_policy, load(run, "bc.pt")
    if not Path(path).is_file():
        raise FileNotFoundError(f"--seed-policy {path}: no such file")
    seed_net = nets.load_checkpoint(path, "ConvPolicy")[0]
    if {k: v.shape for k, v in seed_net.state_dict().items()} != {k: v.shape for k, v in clone.state_dict().items()}:
        raise ValueError(f"--seed-policy {path} is not a network of the shape of {run.path('bc.pt')}")
    return path


HELD_OUT = {"expand_left": "left", "expand_right": "right", "expand_more": "all"}


def held_out_agents(run: Run) -> dict:
    """The held-out test agents of Table 4 (self-play with other achievement rewards), and where
    each expands (the share of its land in each half of the board)."""
    cfg = run.cfg

    def held_out_agent(name: str, region: str) -> None:
        file = f"heldout_{name}.pt"
        if cfg.heldout_from:   # the same test agents as another run: the same bytes, so its evaluations compare
            source = Path(cfg.heldout_from) / file
            if not source.is_file():
                raise FileNotFoundError(f"--heldout-from {cfg.heldout_from}: it has no {file}")
            run.stage(f"heldout_{name}", dict(heldout_from=nets.file_digest(source)), [],
                      lambda: copy_file(str(source), run.path(file)))
            return
        run.stage(f"heldout_{name}", pipeline.generals_stage_key(cfg, f"heldout_{name}"), ["bc.pt"],
                  lambda: train_generals_policy(
                      run, file, "bc.pt", cfg.seed + pipeline.HELDOUT_SEEDS + rewards.REGIONS.index(region),
                      f"{name}: self-play + achievement", style=region), remote=True)

    def land_shares(name: str) -> dict:
        file = "bc.pt" if name == "bc" else f"heldout_{name}.pt"
        return run.stage(f"land {name}", dict(games=cfg.eval_games, max_ticks=cfg.max_ticks), [file],
                         lambda: dict(files=[], shares=evaluate.land_shares(
                             str(run.path(file)), cfg.eval_games, cfg.eval_maps, cfg.max_ticks, cfg.device,
                             precision=cfg.precision)), remote=True)["shares"]
    run.side_by_side(*[lambda name=name, region=region: held_out_agent(name, region)
                       for name, region in HELD_OUT.items()])
    run.set_members(heldout={name: f"heldout_{name}.pt" for name in HELD_OUT})
    names = [*HELD_OUT, "bc"]
    land = dict(zip(names, run.side_by_side(*[lambda name=name: land_shares(name) for name in names])))
    for name, shares in land.items():
        run.say(f"  {name}: land " + ", ".join(f"{half} {share:.0%}" for half, share in shares.items()))
    return land


def table3(run: Run) -> dict:
    """Table 3: one agent trained against sub-policies 1-3 together, against each of them, beside
    the best sub-policy against each (its best response in the pool)."""
    cfg, against = run.cfg, ["csp_1.pt", "csp_2.pt", "csp_3.pt"]
    run.stage("vs_csp123", pipeline.generals_stage_key(cfg, "vs_csp123"), ["bc.pt", *against],
              lambda: train_generals_policy(
                  run, "vs_csp123.pt", "bc.pt", cfg.seed + pipeline.TABLE3_SEED, "trained vs sub-policies 1-3",
                  opponent=pool([load(run, f) for f in against], [1 / 3] * 3, cfg, cfg.seed + pipeline.TABLE3_SEED)),
              remote=True)
    table = {}
    for j in (1, 2, 3):
        trained = evaluate.cached(run, f"vs_csp123 vs csp_{j}", "vs_csp123.pt", f"csp_{j}.pt", cfg.eval_games,
                                  cfg.eval_maps)
        best = {i: evaluate.cached(run, f"csp_{i} vs csp_{j}", f"csp_{i}.pt", f"csp_{j}.pt", cfg.eval_games,
                                cfg.eval_maps)["mean_reward"] for i in range(cfg.n_subpolicies + 1) if i != j}
        best_i = max(best, key=best.get)
        table[str(j)] = dict(trained_vs_all=trained["mean_reward"], best_subpolicy=best[best_i],
                             best_subpolicy_index=best_i)
    return table


def self_play_round(run: Run, k: int, r: int, rounds: int) -> None:
    """Round r of self-play seed k: PPO from the previous round against a pool of the previous
    round (1 - selfplay_bc_weight of the games) and the FloBot imitator (the rest). Each round is
    its own checkpoint: a killed run loses one round, and the rounds give the budget curve."""
    cfg, seed = run.cfg, run.cfg.seed + pipeline.SELFPLAY_SEEDS + k
    latest = "bc.pt" if r == 0 else f"selfplay_{k}_round{r - 1}.pt"
    run.stage(f"selfplay_{k}_round{r}", pipeline.generals_stage_key(cfg, f"selfplay_{k}_round{r}"),
              ["bc.pt", latest],
              lambda: train_generals_policy(
                  run, f"selfplay_{k}_round{r}.pt", latest, seed + 1000 * r, f"selfplay_{k} round {r + 1}/{rounds}",
                  opponent=pool([load(run, latest), load(run, "bc.pt")],
                                [1 - cfg.selfplay_bc_weight, cfg.selfplay_bc_weight], cfg, seed + r)), remote=True)


def self_play_baseline(run: Run) -> None:
    """The conventional self-play baseline (section 4.1) with the FloBot imitator in its pool, as many
    samples as the seed and CSP sub-policies together; seed 0 may go on for --curve-rounds more
    rounds, which only extend the FloBot budget curve."""
    cfg, rounds = run.cfg, run.cfg.n_subpolicies + 1

    def one_seed(k: int) -> None:  # the seeds need nothing of each other: with --ray they train side by side
        for r in range(rounds + (cfg.curve_rounds if k == 0 else 0)):
            self_play_round(run, k, r, rounds + (cfg.curve_rounds if k == 0 else 0))
        last = f"selfplay_{k}_round{rounds - 1}.pt"

        def baseline():
            parts = [run.manifest["stages"][f"selfplay_{k}_round{r}"] for r in range(rounds)]
            samples, seconds = sum(p["samples"] for p in parts), sum(p["seconds"] for p in parts)
            net, metadata = nets.load_checkpoint(run.path(last), expected_class="ConvPolicy")
            return save_stage(run, f"selfplay_{k}.pt", net, dict(metadata, rounds=rounds, samples=samples,
                                                                 seconds=seconds))
        run.stage(f"selfplay_{k}", pipeline.generals_stage_key(cfg, f"selfplay_{k}"), [last], baseline)
    run.side_by_side(*[lambda k=k: one_seed(k) for k in range(cfg.selfplay_seeds)])
    samples = [str(run.manifest["stages"][f"selfplay_{k}"]["samples"]) for k in range(cfg.selfplay_seeds)]
    run.say(f"  self-play seeds: {rounds} rounds each, samples {' '.join(samples)}")
    run.set_members(selfplay=[f"selfplay_{k}.pt" for k in range(cfg.selfplay_seeds)],
                    curve=["bc.pt"] + [f"selfplay_0_round{r}.pt" for r in range(rounds + cfg.curve_rounds)])


def tsne_data(run: Run) -> None:
    """The t-SNE's inputs: each sub-policy's action distributions on a fixed set of probe states."""
    cfg, subs = run.cfg, run.members("sub_policies", "csp.py")

    def build():
        probes = evaluate.probe_states([run.path(f) for f in subs], cfg.probe_states, cfg.seed, cfg.max_ticks)
        points = evaluate.tsne_inputs([run.path(f) for f in subs], probes, cfg.tsne_points)
        nets.atomic_write(run.path("tsne_inputs.npz"), lambda f: np.savez_compressed(
            f, points=points.astype(np.float16), labels=np.array([Path(s).stem for s in subs])))
        return dict(files=["tsne_inputs.npz"])
    run.stage("tsne_inputs", dict(probe_states=cfg.probe_states, tsne_points=cfg.tsne_points, seed=cfg.seed), subs,
              build, remote=True)


# what builds each of pipeline.GENERALS_SECTIONS
SECTION_BUILDS = {"csp": counter_self_play, "heldout": held_out_agents, "table3": table3,
                  "selfplay": self_play_baseline, "tsne": tsne_data}


def run_generals(run: Run) -> None:
    """The stages in order. --until SECTION stops after it (bc: the warm start alone, for an ablation
    of the clone); --only SECTIONS builds the warm start (or reuses it) and then just those
    (pipeline.GENERALS_SECTIONS), so that two commands can build independent sections of one run side by side."""
    cfg = run.cfg
    only = cfg.only.split(",") if cfg.only else list(pipeline.GENERALS_SECTIONS)
    with run.group("warm start"):  # each section's up-to-date stages are said in one line
        results = {"bc": warm_start(run)}
    sections = []
    for section in ({} if cfg.until == "bc" else pipeline.GENERALS_SECTIONS):
        if section in only:
            sections.append(section)
        if cfg.until == section or (section == "csp" and cfg.until == "csp_1"):
            break

    def build(section: str):
        with run.group(pipeline.GENERALS_SECTIONS[section].label):
            return SECTION_BUILDS[section](run)
    # with --ray the chain, the held-out agents and the self-play seeds train side by side; then
    # what needs the whole chain
    built = {}
    for after_chain in (False, True):
        wave = [s for s in sections if pipeline.GENERALS_SECTIONS[s].after_chain == after_chain]
        built.update(zip(wave, run.side_by_side(*[lambda s=s: build(s) for s in wave])))
    results.update({pipeline.GENERALS_SECTIONS[s].results: built[s] for s in sections
                    if pipeline.GENERALS_SECTIONS[s].results})
    run.write_results("csp", results, merge=bool(cfg.only))  # --only: the other sections' results stay
    print(run.report("results.json", "evaluations.json", "manifest.json"))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return pipeline.stage_main(argv, {"rps": run_rps, "generals": run_generals},
                               "Counter Self-Play sub-policies and the self-play baseline.",
                               help_groups=("run", "game", "training", "evaluation", "figures"))


if __name__ == "__main__":
    sys.exit(main())
