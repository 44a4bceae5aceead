"""The paper's evaluation protocol, the run directory every stage shares, and the evaluation CLI.

    python evaluate.py match A B --games N --seed S [--max-ticks T] [--gif PATH] [--json]
    python evaluate.py imitation CKPT --games N --seed S [--json]
    python evaluate.py curve --run-dir RUN_DIR [--games 200] [--json]

An agent spec is ``flobot``, ``random``, ``idle``, the path of any trained generals checkpoint
(a ConvPolicy such as ``runs/generals/csp_3.pt``, or a HASP high-level policy such as
``runs/generals/hasp_0.pt``, which brings the sub-policies it was trained over), or
``random-ens:RUN_DIR`` (a uniformly random sub-policy of that run every tick; ``random-ens-game:RUN_DIR``
draws one per game); ``greedy:PATH`` plays a
ConvPolicy's most likely action instead of sampling it.

``match`` plays N games of A against B on maps seeded by S, A in seat 0 in even-numbered
games, and prints A's side: wins, draws, losses, score = (wins + draws/2) / games, win rate and
mean reward in the paper's reward (+1 win, -1 loss, -0.005 every other tick; a game still
running at the tick cap is a draw); after Ctrl-C, those of the games that had ended, labelled as
partial. ``imitation`` plays N FloBot-vs-FloBot games and reports
how often the checkpoint's most likely action is the one FloBot executed, over both seats.
``curve`` measures the FloBot budget curve of a run (the BC warm start, then self-play seed 0
after each round) and writes it to the run's ``results.json``.

The rest of this file is what the stages share: one config per game (every flag of every
stage, recorded once in the run directory's ``manifest.json``), the ``Run`` that keeps stages
and evaluations up to date and never mixes two runs, the one game loop, and the evaluations
behind Tables 2-5.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

try:
    import fcntl
except ImportError:  # no advisory locks (Windows): there, run one command per run directory at a time
    fcntl = None

import cluster
import flobot
import generals_env
import ppo
import rewards
import rps_env
from ppo import option
from replays import ReplayRecorder  # by name: in match, ``replays`` is the folder the games go to


# =========================================================================== configs


@dataclass
class StageFlags:
    """The flags of every stage that say how a command runs, not what the run is."""
    quick: bool = option(False, "tiny budgets, in runs/quick/<game> unless --run-dir is given (a smoke test)", "run",
                         runtime=True)
    force: bool = option(False, "accept flags that differ from the run's manifest and retrain what they change", "run",
                         runtime=True)
    device: str = option("cpu", "cpu or cuda", "run", runtime=True)
    progress: bool = option(True, "show progress bars", "run", runtime=True)


@dataclass
class RPSConfig(StageFlags):
    """Every flag of the iterated-RPS stages (csp.py, hasp.py, plots.py --game rps)."""
    run_dir: str = option("runs/rps", "run directory: checkpoints, logs, manifest, results", "run", runtime=True)
    threads: int = option(1, "CPU threads of torch and the simulator (1 is fastest for these tiny nets)", "run",
                          minimum=1, runtime=True)
    seed: int = option(0, "sub-policy i trains with seed+i, self-play seed k with seed+k", "training", keys=("policy",))
    n_subpolicies: int = option(10, "sub-policies, counting the scripted repeat as 0", "training", minimum=2)
    selfplay_seeds: int = option(3, "self-play baseline runs", "training", minimum=0)
    iterations: int = option(150, "PPO iterations per policy (the same for every policy)", "training",
                             minimum=1, keys=("policy",))
    n_envs: int = option(128, "games per rollout step", "training", minimum=1, keys=("policy",))
    n_steps: int = option(2, "rollout steps per env (one game = 2 steps)", "training", minimum=1, keys=("policy",))
    lr: float = option(5e-3, "Adam learning rate, annealed linearly", "training", above=0, keys=("policy",))
    ent_coef: float = option(0.01, "entropy bonus", "training", keys=("policy",))
    network: str = option("symmetric", "symmetric: ppo.SymmetricPolicy; mlp: plain ppo.MLPPolicy", "training",
                          choices=["symmetric", "mlp"], keys=("policy",))
    hidden: int = option(64, "hidden width of the policy MLP", "training", minimum=1, keys=("policy",))
    tsne_points: int = option(12, "t-SNE points per sub-policy", "figures", minimum=1, runtime=True)
    tsne_games: int = option(30, "sampled moves per observation behind each t-SNE point", "figures",
                             minimum=1, runtime=True)

    QUICK = dict(n_subpolicies=3, selfplay_seeds=1, iterations=3, n_envs=16)


# The stages of a generals run whose key holds a field (ppo.option's ``keys``). Every PPO stage
# starts from the warm start, so its key holds the warm start's fields (the demonstrations' among
# them), and self-play's holds the PPO stages'; HASP's key is its own.
BC_KEY = ("bc", "ppo", "selfplay")
PPO_KEY, SELFPLAY_KEY = BC_KEY[1:], BC_KEY[2:]


def stage_key(cfg, stage: str, **extra) -> dict:
    """The config fields the key of ``stage`` holds (ppo.key_fields), each added after runs were
    made only where it differs from the value those runs had (``before``), plus ``extra``."""
    fields, before = ppo.key_fields(type(cfg), stage), ppo.later_values(type(cfg))
    if not fields:
        raise ValueError(f"no field of {type(cfg).__name__} is in the key of stage {stage!r}")
    key = {name: getattr(cfg, name) for name in fields if name not in before or getattr(cfg, name) != before[name]}
    return {**key, **extra}


RESUME_EVERY = 25  # PPO iterations between two saves of a training stage's resume state


# csp.py's sections after the warm start, in the order they run (--only names them), and the key
# each fills in results.json's "csp" section (None: its stages' records are its results)
GENERALS_SECTIONS = {"csp": "chain", "heldout": "heldout_land", "table3": "table3", "selfplay": None, "tsne": None}


@dataclass
class GeneralsConfig(StageFlags):
    """Every flag of the generals stages (csp.py, hasp.py, plots.py --game generals)."""
    run_dir: str = option("runs/generals", "run directory: checkpoints, logs, manifest, results", "run", runtime=True)
    threads: int = option(2, "CPU threads of torch and of the simulator's batched kernels", "run",
                          minimum=1, runtime=True)
    seed: int = option(0, "seeds maps, demonstrations, networks and evaluation", "game", keys=(*BC_KEY, "hasp"))
    max_ticks: int = option(400, "game length cap in ticks; a game still running is a draw", "game",
                            minimum=1, keys=(*BC_KEY, "hasp"))
    step_penalty: float = option(0.005, "the paper's reward on every tick that ends no game", "game",
                                 keys=(*BC_KEY, "hasp"))
    gamma: float = option(0.995, "discount (PPO, and the value targets of the BC warm start)", "game",
                          above=0, maximum=1, keys=(*BC_KEY, "hasp"))
    scale: float = option(1.0, "multiplies the sub-policies' training budgets (iterations, demonstration games)",
                          "training", above=0, keys=BC_KEY)
    channels: int = option(32, "ConvPolicy width", "training", minimum=1, keys=BC_KEY)
    trunk: str = option("plain", "ConvPolicy's shared layers: plain 3x3 convs (the paper's); board: residual "
                                 "blocks with dilated convs and a global pooling bias; unet: a small U-Net "
                                 "(12 -> 6 -> 3 and back, with skips); the last two see the whole board",
                        "training", choices=list(ppo.TRUNKS), keys=BC_KEY)
    core: str = option("none", "none: the network decides from the planes alone; gru: it also carries a "
                               "memory through the game (a GRU over its pooled features, tick by tick)",
                       "training", choices=list(ppo.CORES), keys=BC_KEY, before="none")
    n_shared: int = option(3, "conv layers shared by policy and value (the paper: 3)", "training",
                           minimum=1, keys=BC_KEY)
    n_head: int = option(2, "conv layers of each head", "training", minimum=0, keys=BC_KEY)
    demo_games: int = option(1800, "FloBot vs FloBot demonstration games (both seats recorded)", "training",
                             minimum=1, keys=BC_KEY)
    demo_random_games: int = option(600, "FloBot vs random-mover demonstration games (FloBot's seat recorded)",
                                    "training", minimum=0, keys=BC_KEY)
    bc_epochs: int = option(13, "behavioural cloning epochs (at most, with --bc-patience)", "training",
                            minimum=1, keys=BC_KEY)
    bc_lr: float = option(1e-3, "behavioural cloning learning rate", "training", above=0, keys=BC_KEY)
    bc_window: int = option(32, "with --core gru: ticks per stretch of game in a cloning minibatch (batch 256 = "
                                "256/window games side by side); the memory runs through whole games", "training",
                            minimum=1, keys=BC_KEY, before=32)
    bc_patience: int = option(2, "stop cloning once the loss on held-out games has not improved for this many "
                                 "epochs, keeping the best (0: run every --bc-epochs)", "training",
                              minimum=0, keys=BC_KEY)
    dagger_rounds: int = option(0, "DAgger rounds after cloning: the clone plays FloBot, a shadow FloBot labels "
                                   "its states, the clone is fitted on everything so far", "training",
                                minimum=0, keys=BC_KEY)
    dagger_games: int = option(100, "games the clone plays per DAgger round", "training", minimum=1, keys=BC_KEY)
    dagger_epochs: int = option(2, "cloning epochs per DAgger round", "training", minimum=1, keys=BC_KEY)
    bc_value_coef: float = option(0.5, "weight of fitting the value head to FloBot's returns in BC, under the reward "
                                       "PPO trains on (the paper's, with --shaping) (0: policy only, as in the runs "
                                       "committed before this default)", "training", keys=BC_KEY)
    observation: str = option("memory", "the networks' input: classic (the 18 planes of one tick) or memory (plus "
                                         "generals_env.MEMORY_PLANES: timing, own moves, what was seen)", "training",
                              choices=["classic", "memory"], keys=(*BC_KEY, "hasp"))
    precision: str = option("auto", "bf16 autocast for every network pass (about 2x faster on CPUs with AMX / "
                                    "AVX-512 bf16; falls back to fp32 elsewhere), or fp32; auto: bf16 where native. "
                                    "How a command runs, like --device: each stage records what it used", "run",
                            choices=["auto", *ppo.PRECISIONS], runtime=True)
    compile: str = option("auto", "torch.compile the networks' passes in PPO training: on, off, or auto (on where "
                                  "a compiler is at hand, off with --quick); 1.5-2.3x the samples per second in "
                                  "bf16 on a CPU with AMX, 1.3x in fp32, about half a minute of compiling per "
                                  "policy. How a command runs, like --precision: not part of a stage's key", "run",
                          choices=list(ppo.COMPILE_CHOICES), runtime=True)
    n_envs: int = option(32, "games per PPO rollout step", "training", minimum=1, keys=(*PPO_KEY, "hasp"))
    n_steps: int = option(64, "PPO rollout steps per game", "training", minimum=1, keys=(*PPO_KEY, "hasp"))
    iterations: int = option(1464, "PPO iterations per policy (every policy gets the same; 1464 x 32 games x 64 "
                                   "steps: 3M samples, the default run's budget per generation)",
                             "training", minimum=1, keys=PPO_KEY)
    update_epochs: int = option(1, "PPO passes over each rollout (the learner benchmark: 1 pass in 8 minibatches "
                                   "learns as much per sample as 2 in 4, at 1.5x the samples per CPU second)",
                                "training", minimum=1, keys=PPO_KEY)
    n_minibatches: int = option(8, "PPO minibatches per pass over a rollout", "training",
                                minimum=1, keys=PPO_KEY, before=4)
    lr: float = option(3e-4, "PPO Adam learning rate", "training", above=0, keys=(*PPO_KEY, "hasp"))
    anneal_lr: bool = option(True, "anneal PPO's learning rate linearly to 0 over each policy's iterations "
                                   "(--no-anneal-lr: constant)", "training", keys=PPO_KEY)
    ent_coef: float = option(0.003, "PPO entropy bonus", "training", keys=PPO_KEY)
    gae_lambda: float = option(0.95, "PPO's GAE lambda", "training", minimum=0, maximum=1, keys=PPO_KEY)
    critic_warmup: int = option(0, "first PPO iterations of each policy that fit only the critic's own layers "
                                   "(the cloned policy untouched)", "training", minimum=0, keys=PPO_KEY)
    clip_coef: float = option(0.2, "PPO's surrogate (and value) clipping", "training",
                              above=0, keys=PPO_KEY, before=0.2)
    clip_vloss: bool = option(True, "clip PPO's value loss like the policy (--no-clip-vloss: unclipped)", "training",
                              keys=PPO_KEY, before=True)
    vf_coef: float = option(0.5, "PPO's value loss weight", "training", minimum=0, keys=PPO_KEY, before=0.5)
    max_grad_norm: float = option(0.5, "PPO's gradient norm clip", "training", above=0, keys=PPO_KEY, before=0.5)
    target_kl: float = option(0.0, "stop a PPO update's epochs early above this approximate KL (0: never)",
                              "training", minimum=0, keys=PPO_KEY, before=0.0)
    lr_warmup: int = option(0, "PPO iterations of linear learning-rate warm-up (0: none)", "training",
                            minimum=0, keys=PPO_KEY, before=0)
    adv_keep: float = option(1.0, "share of each PPO minibatch, by largest |advantage|, in the policy loss",
                             "training", above=0, maximum=1, keys=PPO_KEY, before=1.0)
    value_lr_scale: float = option(1.0, "learning rate of the critic's own layers as a multiple of --lr (the "
                                        "learner benchmark: 3x learnt no more)", "training",
                                   above=0, keys=PPO_KEY, before=1.0)
    kl_coef: float = option(0.0, "weight of KL(policy || the FloBot imitator) in every PPO loss: fine-tuning "
                                 "that keeps the clone's skills (0: off)", "training", minimum=0, keys=PPO_KEY)
    shaping: float = option(1.0, "weight of potential-based shaping gamma*Phi(s')-Phi(s) on army, land and "
                                 "city balance (GeneralsReward; the optimal policy is unchanged; 0: off)",
                            "training", minimum=0, keys=PPO_KEY)
    ppo_seed: int = option(0, "added to every PPO stage's seed (the demonstrations and the clone keep --seed, "
                              "the evaluation maps too): repeats of the same training on other seeds", "training",
                           minimum=0, keys=PPO_KEY)
    n_subpolicies: int = option(6, "CSP generations after the seed sub-policy (the paper: 6)", "training",
                                minimum=3, why="Table 3 uses sub-policies 1-3", keys=SELFPLAY_KEY)
    achievement_coef: float = option(0.1, "achievement bonus per tile gained in the rewarded area", "training",
                                     keys=PPO_KEY)
    csp_opponent: str = option("previous", "whom CSP generation i trains against: previous (csp_{i-1}, the paper's "
                                           "chain) or first (csp_0 alone; with a Self-Play checkpoint as csp_0, its "
                                           "exploiters, as AlphaStar's main exploiters)", "training",
                               choices=["previous", "first"], keys=PPO_KEY, before="previous")
    csp_styles: str = option("", "achievement styles of the CSP generations, comma-separated, one per generation "
                                 f"in turn ({', '.join(rewards.STYLES)}): each starts with its bonus at "
                                 "--achievement-coef, annealed to 0 over its first third ('': the paper's reward "
                                 "alone)", "training", keys=PPO_KEY, before="")
    csp_margin: float = option(0.0, "stop a CSP generation once it scores at least this against its opponent at a "
                                    "milestone (--iterations is then a cap; 0: every --iterations)", "training",
                               minimum=0, maximum=1, keys=PPO_KEY, before=0.0)
    milestone_iterations: int = option(488, "PPO iterations between two milestones of --csp-margin (488 x 32 games x "
                                            "64 steps: 1M samples)", "training", minimum=1, keys=PPO_KEY, before=488)
    milestone_games: int = option(200, "games of a --csp-margin milestone (seats alternated, maps of seed + 3)",
                                  "training", minimum=2, keys=PPO_KEY, before=200)
    bc_from: str = option("", "take bc.pt (and its record) from this run directory instead of imitating FloBot "
                              "again, when its warm-start flags are this run's: ablations of the later stages share "
                              "one clone ('': imitated here)", "training", before="")
    seed_policy: str = option("runs/generals_1m_value/csp_0.pt", "take csp_0 from this checkpoint instead of "
                                  "training it, so that every arm of an ablation of the later generations meets the "
                                  "same csp_0 (the default run's: the 1M run's csp_0; '': trained)", "training")
    heldout_from: str = option("runs/generals_1m_value", "take the held-out agents from this run directory instead "
                                   "of training them (the same files), so that runs of other budgets meet the same "
                                   "test agents ('': trained)", "training", before="")
    selfplay_seeds: int = option(1, "self-play baseline runs", "training", minimum=1, why="Table 4 compares against it")
    selfplay_bc_weight: float = option(0.2, "share of self-play games against the FloBot imitator", "training",
                                       minimum=0, maximum=1, keys=SELFPLAY_KEY)
    curve_rounds: int = option(0, "extra self-play rounds for seed 0 that only extend the FloBot budget curve "
                                  "(evaluate.py curve); the baseline keeps its budget", "training", minimum=0)
    hasp_seeds: int = option(3, "HASP training runs", "hasp", minimum=1)
    hasp_iterations: int = option(64, "PPO iterations per HASP run (64 x 32 games x 64 picks of 16 ticks: 2M ticks)",
                                  "hasp", minimum=1, keys=("hasp",))
    hasp_update_epochs: int = option(4, "PPO passes over each HASP rollout", "hasp", minimum=1, keys=("hasp",))
    hasp_ent_coef: float = option(0.01, "entropy bonus on the choice of sub-policy", "hasp", keys=("hasp",))
    hasp_lr: float = option(1e-2, "Adam learning rate of the high-level policy, annealed linearly to 0 (the HASP "
                                  "benchmark's best: 1e-2 with a pick every 16 ticks)", "hasp", above=0,
                            keys=("hasp",), before=3e-4)
    hasp_ent_anneal: bool = option(False, "anneal HASP's entropy bonus linearly to 0 over its iterations", "hasp",
                                   keys=("hasp",), before=False)
    meta_channels: int = option(16, "width of the high-level network", "hasp", minimum=1, keys=("hasp",))
    meta_layers: int = option(2, "conv layers of the high-level network before its global pooling", "hasp",
                              minimum=1, keys=("hasp",), before=2)
    meta_trunk: str = option("none", "the high-level network's first layers: none (its own convs alone) or clone "
                                     "(below them the FloBot clone's shared layers, copied from the run's bc.pt and "
                                     "trained on)", "hasp", choices=["none", "clone"], keys=("hasp",), before="none")
    meta_summary: bool = option(False, "HASP's heads also read where each side's land lies and the public scores "
                                       "(ppo.opponent_summary)", "hasp", keys=("hasp",), before=False)
    meta_core: str = option("none", "the high-level network's memory of the game: none, or gru (its heads also read "
                                    "a GRU cell over its pooled features at each pick, reset at a game's start)", "hasp",
                            choices=list(ppo.CORES), keys=("hasp",), before="none")
    hasp_interval: int = option(16, "ticks each pick of a sub-policy lasts (the paper: 1, a pick every tick); the "
                                   "high-level policy trains on one decision per pick, with gamma ** interval",
                                "hasp", minimum=1, keys=("hasp",), before=1)
    hasp_opponent: str = option("pool", "whom HASP trains against: self (both seats play HASP, Algorithm 1), "
                                        "pool (seat 1 plays, each game, one of the frozen sub-policies or HASP's "
                                        "latest self) or hardest (the same pool, each game's member drawn by how "
                                        "little HASP scores against it)", "hasp", choices=["self", "pool", "hardest"],
                                keys=("hasp",), before="self")
    paper_hasp_seeds: int = option(3, "HASP runs with the paper's settings (a pick every tick, self-play, and every "
                                      "other lever at the value runs had before it), Table 4's paper row beside ours "
                                      "(0: none)", "hasp", minimum=0, before=0)
    paper_hasp_iterations: int = option(120, "PPO iterations per run of the paper's HASP (120 x 32 games x 64 "
                                              "ticks, both seats learning: 0.5M samples, as in the 1M run)", "hasp",
                                         minimum=1)
    eval_only: bool = option(False, "hasp.py: train nothing, only evaluate the run's HASP checkpoints", "hasp",
                             runtime=True)
    until: str = option("all", "csp.py: stop after this stage (bc: the warm start and its evaluation only; "
                               "csp_1: csp_0 and one generation against it, a PPO ablation)", "run",
                        choices=["bc", "csp_1", "csp", "heldout", "table3", "all"], runtime=True)
    only: str = option("", "csp.py: build the warm start (or reuse it), then only these sections, comma-separated "
                           f"({', '.join(GENERALS_SECTIONS)}; table3 and tsne need the whole chain): two commands "
                           "on one run directory may build different sections side by side", "run", runtime=True)
    ray: str = option("", "run the training stages and the evaluations' games as Ray tasks, independent stages side "
                          "by side (cluster.py): alone, on a Ray of this machine's cores (or the cluster in "
                          "RAY_ADDRESS); with an address, on the cluster there. The same results (default: in "
                          "this process)", "run", runtime=True,
                      alone=cluster.default_address)
    eval_games: int = option(200, "games per evaluated pair of csp.py (seats alternated)", "evaluation",
                             minimum=2, runtime=True)
    references: bool = option(False, "hasp.py: Table 4's reference rows too: each sub-policy alone, the best of them "
                                     "per opponent, Random-Ens with one pick per game, and the LP route (the Nash "
                                     "mixture of the sub-policies' payoff matrix, one sub-policy drawn per game); "
                                     "kept by the run once asked for", "evaluation", runtime=True)
    nash_games: int = option(200, "games per pair of sub-policies in the payoff matrix of the LP route",
                             "evaluation", minimum=2, runtime=True)
    hasp_eval_games: int = option(500, "games per agent and opponent of Table 4 (hasp.py)", "evaluation",
                                  minimum=2, runtime=True)
    probe_states: int = option(64, "probe states behind the t-SNE of the sub-policies", "figures",
                               minimum=2, runtime=True)
    tsne_points: int = option(8, "t-SNE points per sub-policy (probe states split into groups)", "figures",
                              minimum=2, runtime=True)
    gif_ticks: int = option(300, "longest game of the HASP-vs-FloBot GIF, in ticks", "figures", minimum=1, runtime=True)

    QUICK = dict(max_ticks=150, channels=8, n_head=1, demo_games=4, demo_random_games=2, bc_epochs=1, n_envs=8,
                 n_steps=16, iterations=2, n_subpolicies=3, selfplay_seeds=1, eval_games=8, threads=1,
                 seed_policy="", heldout_from="", hasp_interval=4, paper_hasp_seeds=1, paper_hasp_iterations=2,
                 hasp_seeds=1, hasp_iterations=2, hasp_eval_games=8, nash_games=8, probe_states=16, tsne_points=4, gif_ticks=40)

    def budget(self, name: str) -> int:
        """A training budget after --scale: iterations, demo_games or demo_random_games."""
        value = getattr(self, name)
        return max(1 if name != "demo_random_games" else 0, round(value * self.scale))


CONFIGS = {"rps": RPSConfig, "generals": GeneralsConfig}

def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def validate(cfg) -> None:
    """Raise ValueError naming the first flag whose value is out of the range its field declares
    (``minimum``, ``above``, ``maximum`` in the field's metadata)."""
    for f in dataclasses.fields(cfg):
        value, limits = getattr(cfg, f.name), f.metadata
        if "choices" in limits and value not in limits["choices"]:
            raise ValueError(f"{flag(f.name)} must be one of {', '.join(limits['choices'])}, got {value!r}")
        for bound, fails, text in (("minimum", lambda v, b: v < b, ">="), ("above", lambda v, b: v <= b, ">"),
                                   ("maximum", lambda v, b: v > b, "<=")):
            if bound in limits and fails(value, limits[bound]):
                why = f" ({limits['why']})" if "why" in limits else ""
                raise ValueError(f"{flag(f.name)} must be {text} {limits[bound]}{why}, got {value}")
    if isinstance(cfg, GeneralsConfig) and cfg.probe_states < cfg.tsne_points:
        raise ValueError(f"--probe-states ({cfg.probe_states}) must be at least --tsne-points ({cfg.tsne_points})")
    if isinstance(cfg, GeneralsConfig) and cfg.csp_styles:
        unknown = [style for style in cfg.csp_styles.split(",") if style not in rewards.STYLES]
        if unknown:
            raise ValueError(f"--csp-styles takes a comma-separated list of {', '.join(rewards.STYLES)}; "
                             f"got {', '.join(unknown)}")
    if isinstance(cfg, GeneralsConfig) and cfg.only:
        if any(s not in GENERALS_SECTIONS for s in cfg.only.split(",")):
            raise ValueError(f"--only takes a comma-separated list of {', '.join(GENERALS_SECTIONS)}; got {cfg.only!r}")
        if cfg.until != "all":
            raise ValueError("give --only or --until, not both")
    ppo.check_device(cfg.device)


# =========================================================================== the run directory


def read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); it is not a {what}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a {what}")
    return data


# Results are rewritten only when some number moved by more than this (absolute, or relative to its
# size): floating point differs between CPUs (AVX2 against AVX-512 kernels, about 1e-7 here), and a
# committed file must not change on a rerun that computed the same thing.
RESULTS_TOLERANCE = 1e-6


def same_within(old, new, tolerance: float) -> bool:
    """Whether two JSON values are equal, numbers within ``tolerance`` (absolute or relative)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return old.keys() == new.keys() and all(same_within(old[k], new[k], tolerance) for k in old)
    if isinstance(old, list) and isinstance(new, list):
        return len(old) == len(new) and all(same_within(a, b, tolerance) for a, b in zip(old, new))
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (old, new)):
        return type(old) is type(new) and old == new  # strings, booleans, null (true is not 1 in JSON)
    return old == new or (math.isfinite(old) and math.isfinite(new)
                          and math.isclose(old, new, rel_tol=tolerance, abs_tol=tolerance))


def write_json(path: Path, data: dict, tolerance: float = 0.0) -> bool:
    """Write ``data`` atomically unless the file already holds the same (numbers within ``tolerance``):
    then the file is left byte for byte as it was. True if written."""
    new = json.loads(json.dumps(data))
    if path.is_file():
        try:
            if same_within(json.loads(path.read_text()), new, tolerance):
                return False
        except json.JSONDecodeError:
            pass  # an unreadable file is replaced
    ppo.atomic_write(path, lambda f: f.write((json.dumps(data, indent=1) + "\n").encode()))
    return True


def snapshot(folder: Path) -> dict[str, str]:
    """{file name: SHA-256} of the files directly in ``folder`` (none if it does not exist). The temp
    files of another command's atomic writes (``.<name>.*.tmp``) come and go: they are left out."""
    digests = {}
    for p in Path(folder).glob("*") if Path(folder).is_dir() else ():
        try:
            if p.is_file() and not p.name.startswith("."):
                digests[p.name] = ppo.file_digest(p)
        except FileNotFoundError:   # replaced or removed by another command while this one looked
            pass
    return digests


def report(folder: Path, names: Sequence[str], before: dict[str, str]) -> str:
    """'wrote A, B; C unchanged in FOLDER': which of ``names`` differ from the ``snapshot`` taken before."""
    now = snapshot(folder)
    changed = [n for n in names if now.get(n) != before.get(n)]
    same = [n for n in names if n not in changed]
    parts = ([f"wrote {', '.join(changed)}"] if changed else []) + ([f"{', '.join(same)} unchanged"] if same else [])
    return f"{'; '.join(parts)} in {folder}"


class Run:
    """A run directory and its ``manifest.json``: the run's config (every non-runtime flag), each
    stage's record (the config fields it depends on, the SHA-256 of the files it read and wrote,
    its training time and samples) and the files that make up the run (``members``: sub-policies,
    self-play seeds, ...), which later stages use instead of looking for files.

    A stage is up to date when its record's key equals the current one and every file it read
    or wrote still has the recorded digest: a retrained predecessor invalidates everything after
    it, whichever command retrained it. Evaluations live in ``evaluations.json`` with the
    digests of the agents, the seed and the game settings; a stored evaluation with at least as
    many games is reused, and a smaller one never replaces it.

    Two commands may work on one run side by side when they build different stages (``csp.py
    --only``): each reads the shared files again before it checks a stage and rewrites them under
    a lock on the directory, keeping the other's records (``locked``, ``refresh``).

    With ``--ray`` a stage built with ``remote=True`` runs as a Ray task (``remote_build``: its input
    files go by content, its files come back and this process writes them), and ``side_by_side``
    runs independent parts of the pipeline in threads of this process, so that their tasks run
    at once; the thread lock in ``locked`` keeps the threads' records apart.
    """

    def __init__(self, cfg, game: str):
        self.dir, self.game, self.cfg = Path(cfg.run_dir), game, cfg
        self.manifest_path, self.evaluations_path = self.dir / "manifest.json", self.dir / "evaluations.json"
        if ppo.remove_stale_temp_files(self.dir):
            print(f"{self.dir}: removed the temp files of an interrupted write")
        self.manifest = {"game": game, "config": {}, "stages": {}, "members": {}}
        if self.manifest_path.exists():
            self.manifest = read_json(self.manifest_path, "run manifest")
            if self.manifest.get("game") != game:
                raise ValueError(f"{self.dir} holds a {self.manifest.get('game')!r} run, not {game!r}; "
                                 f"choose another --run-dir")
        recorded = self.manifest["config"]
        # a field added later, at the value the run had before it, stays out of a manifest that lacks it:
        # rerunning an old run leaves its manifest as it was
        runtime, before = ppo.runtime_fields(type(cfg)), ppo.later_values(type(cfg))
        self.manifest["config"] = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in runtime
                                   and not (recorded and k not in recorded and before.get(k, ...) == v)}
        self.evaluations = self.stored_evaluations()
        self.own_stages, self.own_members = set(), set()  # what this command wrote: kept when the disk is merged in
        self.before = snapshot(self.dir)  # what the files were when the command began, for report()
        self.thread_lock = threading.Lock()  # side_by_side's threads share the records
        self.local = threading.local()  # per thread: the open stage group, its reused stages, the stage being built

    def __getstate__(self) -> dict:
        """What a Ray task gets of the run (remote_build): no locks, this thread's stage being built."""
        state = {k: v for k, v in self.__dict__.items() if k not in ("thread_lock", "local")}
        return dict(state, building=getattr(self.local, "building", None))

    def __setstate__(self, state: dict) -> None:
        building = state.pop("building")
        self.__dict__.update(state, thread_lock=threading.Lock(), local=threading.local())
        self.building = building

    @property
    def building(self) -> dict:
        """The stage this thread is building: dict(stage, key, inputs), what its resume state is stamped with."""
        return self.local.building

    @building.setter
    def building(self, value: dict) -> None:
        self.local.building = value

    @classmethod
    def open(cls, config_cls, game: str, given: dict, existing: bool = False) -> "Run":
        """The run for the flags ``given`` on the command line: flags not given come from the run's
        manifest (then --quick, then the defaults); a given flag that differs from the manifest
        stops here, naming it, unless --force. ``existing``: the command reads a run (hasp.py,
        plots.py), so one without a manifest is refused rather than made."""
        preset = dict(config_cls.QUICK) if given.get("quick") else {}
        if given.get("quick") and "run_dir" not in given:
            preset["run_dir"] = f"runs/quick/{game}"
        asked = {**preset, **given}  # --quick's budgets count as asked for
        run_dir = Path(asked.get("run_dir", config_cls.run_dir))
        if existing and not (run_dir / "manifest.json").is_file():
            what = "no such run directory" if not run_dir.exists() else "not a run directory (no manifest.json)"
            raise FileNotFoundError(f"--run-dir {run_dir}: {what}; make the run first with python csp.py --game "
                                    f"{game} --run-dir {run_dir}")
        recorded = {}
        if (run_dir / "manifest.json").exists():
            recorded = read_json(run_dir / "manifest.json", "run manifest").get("config", {})
        differing = [k for k, v in asked.items() if k in recorded and recorded[k] != v]
        if differing and not given.get("force"):
            changes = ", ".join(f"{flag(k)} {asked[k]} (the run has {recorded[k]})" for k in differing)
            raise ValueError(f"{run_dir} was made with other flags: {changes}. Use a new --run-dir for a new run, "
                             f"or --force to retrain the stages these flags change")
        names = {f.name for f in dataclasses.fields(config_cls)}
        values = dict(ppo.later_values(config_cls)) if recorded else {}   # a run made before them
        values.update({k: v for k, v in recorded.items() if k in names and k not in ppo.runtime_fields(config_cls)})
        values.update(asked)
        cfg = config_cls(**values)
        validate(cfg)
        if hasattr(cfg, "precision"):  # what will run: auto, or bf16 where the device has no bf16 units
            cfg.precision = ppo.resolve_precision(cfg.precision, cfg.device)
        if hasattr(cfg, "compile"):  # what will run: on or off (--quick's stages are too short to repay it)
            auto_off = cfg.compile == "auto" and cfg.quick
            cfg.compile = "on" if not auto_off and ppo.resolve_compile(cfg.compile, cfg.device) else "off"
        torch.set_num_threads(cfg.threads)
        generals_env.set_threads(cfg.threads)  # the simulator's kernels too: --threads bounds the whole command
        return cls(cfg, game)

    # ---- stages

    def path(self, name: str) -> Path:
        return self.dir / name

    def digests(self, names: Sequence[str]) -> dict | None:
        """{name: SHA-256} of files in the run directory; None if one is missing."""
        if not all(self.path(n).is_file() for n in names):
            return None
        return {n: ppo.file_digest(self.path(n)) for n in names}

    def recorded_digest(self, path: str | Path) -> str | None:
        """The SHA-256 the manifest recorded for a file of this run when a stage made it, else None."""
        path = Path(path)
        if not path.is_relative_to(self.dir):
            return None
        name = str(path.relative_to(self.dir))
        return next((record["files"][name] for record in self.manifest["stages"].values()
                     if name in record.get("files", {})), None)

    @contextlib.contextmanager
    def locked(self):
        """Hold an exclusive lock on the run directory (flock on the folder itself) while the shared
        files are read and rewritten, so that two commands on one run never lose each other's records
        (and the thread lock, for side_by_side's threads in this one). Not reentrant."""
        self.dir.mkdir(parents=True, exist_ok=True)
        with self.thread_lock:
            if fcntl is None:
                yield
                return
            fd = os.open(self.dir, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)  # closing releases the lock

    def refresh(self) -> None:
        """Merge the manifest on disk into this one (call under ``locked``): the stages and members this
        command wrote keep its records, every other one takes the disk's, which another command
        working on the same run may have added since this one began."""
        if not self.manifest_path.exists():
            return
        disk = read_json(self.manifest_path, "run manifest")
        for part, own in (("stages", self.own_stages), ("members", self.own_members)):
            self.manifest[part] = {**disk.get(part, {}), **{n: self.manifest[part][n] for n in own}}

    def stage(self, name: str, key: dict, inputs: Sequence[str], build: Callable[[], dict],
              at_least: str | None = None, remote: bool = False) -> dict:
        """Run ``build`` unless stage ``name`` is up to date; return its record.

        build() writes the stage's files and returns dict(files=[names], **facts) (seconds,
        samples, metrics: plain data kept in the record). ``at_least``: a key field (a number of
        games) for which a record with a larger value is up to date too, so that a smaller
        measurement never replaces a larger one. ``remote``: build reads no file of this machine
        but the run's ``inputs`` (and its resume state), so that with --ray it runs as a Ray task."""
        with self.locked():
            self.refresh()
        record = self.manifest["stages"].get(name)

        def same_key(stored: dict) -> bool:
            if at_least is None:
                return stored == key
            return ({k: v for k, v in stored.items() if k != at_least} == {k: v for k, v in key.items() if k != at_least}
                    and stored.get(at_least, -1) >= key[at_least])
        if record is not None and same_key(record["key"]) and self.digests(list(record["inputs"])) == record["inputs"] \
                and self.digests(list(record["files"])) == record["files"] and set(record["inputs"]) == set(inputs):
            if getattr(self.local, "group", None) is None:
                print(f"  {name}: up to date (reused {', '.join(record['files']) or 'its record'})")
            else:
                self.local.reused.append(name)
            return record
        missing = [n for n in inputs if not self.path(n).is_file()]
        if missing:
            raise FileNotFoundError(f"stage {name} needs {', '.join(missing)} in {self.dir}, which it does not hold")
        self.say_reused()
        self.building = dict(stage=name, key=key, inputs=self.digests(sorted(set(inputs))))
        started = time.perf_counter()
        if remote and getattr(self.cfg, "ray", ""):
            print(f"  {name}: building as a Ray task")
            facts = self.build_remotely(build, inputs)
        else:
            facts = build()
        files = facts.pop("files")
        print(f"  {name}: made {', '.join(files) or 'its record'} in {time.perf_counter() - started:.0f} s")
        record = dict(key=key, inputs=self.digests(sorted(set(inputs))), files=self.digests(files), **facts)
        if hasattr(self.cfg, "precision"):  # how it ran (not what it is: not in the key)
            record["precision"] = self.cfg.precision
        if getattr(self.cfg, "compile", "off") == "on":
            record["compiled"] = True
        with self.locked():
            self.refresh()
            self.manifest["stages"][name] = record
            self.own_stages.add(name)
            write_json(self.manifest_path, self.manifest)
        return record

    def build_remotely(self, build: Callable[[], dict], inputs: Sequence[str]) -> dict:
        """build() as a Ray task (remote_build) on the stage's input files and resume state, sent by
        content; the files it made come back and are written here, each atomically."""
        cluster.connect(self.cfg.ray)
        resume = self.resume_path()
        sent = {n: self.path(n) for n in [*inputs, *([resume.name] if resume.is_file() else [])]}
        facts, made = cluster.call(remote_build, (self, build, cluster.ship(sent)), threads=self.cfg.threads,
                                   gpus=cluster.gpus_for(self.cfg.device))
        for name, content in made.items():
            ppo.atomic_write(self.path(name), lambda f: f.write(content))
        resume.unlink(missing_ok=True)   # the stage is built: the state it resumed from has done its job
        return facts

    def side_by_side(self, *parts: Callable[[], object]) -> list:
        """Call each part (parts of the pipeline that need nothing of each other) and return their
        results: with --ray in threads of their own, so that their stages' tasks run at once
        (Ray schedules them as CPUs free up); else one after the other."""
        if not getattr(self.cfg, "ray", "") or len(parts) < 2:
            return [part() for part in parts]
        label = getattr(self.local, "group", None)

        def in_group(part: Callable[[], object]):   # each thread says its stages under the caller's group
            if label is None:
                return part()
            with self.group(label):
                return part()
        with ThreadPoolExecutor(len(parts)) as pool:
            futures = [pool.submit(in_group, part) for part in parts]
            return [future.result() for future in futures]   # the first failure is raised here

    @contextlib.contextmanager
    def group(self, label: str):
        """Stages checked inside are said together: those up to date in one line, "LABEL: up to date
        (reused FIRST .. LAST, N stages)", rather than a line each (a rerun of a whole run stays
        short); a stage that is built says its own lines, after the reused ones before it. One
        group per thread."""
        self.local.group, self.local.reused = label, []
        yield
        self.say_reused()
        self.local.group = None

    def say_reused(self) -> None:
        """The open group's up-to-date stages not yet said, in one line (before a stage is built or
        evaluated, and when the group ends)."""
        names = getattr(self.local, "reused", [])
        if names:
            span = names[0] if len(names) == 1 else f"{names[0]} .. {names[-1]}, {len(names)} stages"
            print(f"  {self.local.group}: up to date (reused {span})")
            self.local.reused = []

    def say(self, line: str) -> None:
        """Print a result line of the open group after its up-to-date stages, which come first."""
        self.say_reused()
        print(line)

    def header(self) -> str:
        """A command's first line about this run: the game, the folder and what the command starts from."""
        recorded = len(self.manifest["stages"])
        start = f"{recorded} stages recorded, each reused while up to date" if recorded else "a new run"
        resumable = sorted(p.name for p in self.dir.glob("*.state.pt"))
        if resumable:
            start += f"; a stage killed part-way resumes from {', '.join(resumable)}"
        return f"{self.game} run in {self.dir}: {start}"

    # ---- resuming a stage part-way

    def resume_path(self) -> Path:
        """Where the stage being built keeps its resume state: ``<stage>.state.pt``."""
        return self.path(f"{self.building['stage']}.state.pt")

    def load_resume(self) -> dict | None:
        """The resume state the stage being built saved, if it was saved under the same key and
        from the same input files; a stale one (other flags, a retrained input) is removed."""
        path = self.resume_path()
        if not path.exists():
            return None
        state = ppo.load_plain(path, "resume state")
        if {k: state.get(k) for k in self.building} != self.building:
            print(f"  {self.building['stage']}: {path.name} was saved under other flags or inputs; starting afresh")
            path.unlink()
            return None
        return state

    def save_resume(self, state: dict) -> None:
        """Save the stage being built part-way (atomically), stamped with its key and inputs."""
        ppo.atomic_write(self.resume_path(), lambda f: torch.save({**state, **self.building}, f))

    def save_progress(self, log_path: Path, history: list[dict], net: torch.nn.Module,
                      optimizer: torch.optim.Optimizer, iterations: int, seconds: float,
                      extra: dict | None = None, now: bool = False) -> None:
        """After each PPO iteration of the stage being built: its log (logs/*.csv), and every
        RESUME_EVERY iterations but the last (or ``now``) its resume state, with ``extra``'s entries."""
        ppo.write_csv(log_path, history)
        if (now or len(history) % RESUME_EVERY == 0) and len(history) < iterations:
            self.save_resume(dict(net=net.state_dict(), optimizer=optimizer.state_dict(), history=history,
                                  seconds=seconds, **(extra or {})))

    def set_members(self, **members) -> None:
        with self.locked():
            self.refresh()
            self.manifest["members"].update(members)
            self.own_members.update(members)
            write_json(self.manifest_path, self.manifest)

    def members(self, name: str, made_by: str):
        with self.locked():
            self.refresh()
        if name not in self.manifest["members"]:
            raise FileNotFoundError(f"{self.dir} has no {name.replace('_', ' ')} in its manifest; run {made_by} first")
        return self.manifest["members"][name]

    def save(self) -> None:
        with self.locked():
            self.refresh()
            write_json(self.manifest_path, self.manifest)

    # ---- results and evaluations

    def results(self) -> dict:
        path = self.path("results.json")
        return read_json(path, "results file") if path.exists() else {}

    def write_results(self, section: str, data, merge: bool = False) -> bool:
        """Store ``data`` as results.json's ``section`` (``merge``: update the section's keys, keeping the
        others); the file is rewritten only if a value moved by more than RESULTS_TOLERANCE. True if written."""
        with self.locked():
            results = self.results()
            results[section] = {**results.get(section, {}), **data} if merge else data
            return write_json(self.path("results.json"), results, RESULTS_TOLERANCE)

    def stored_evaluations(self) -> dict:
        return read_json(self.evaluations_path, "evaluations file") if self.evaluations_path.exists() else {}

    def report(self, *names: str) -> str:
        """'wrote A; B unchanged in RUN_DIR': which files this command changed (see evaluate.report)."""
        return report(self.dir, names, self.before)

    def evaluate(self, name: str, a: str, b: str, games: int, seed: int, desc: str | None = None) -> dict:
        """match(a, b) with checkpoint specs relative to the run directory (``random-ens`` and
        ``random-ens-game``: over the run's sub-policies), reused from evaluations.json when the same agents (by digest), seed and game
        settings were played at least as often."""
        resolved = [str(self.path(s)) if s.endswith(".pt") else f"{s}:{self.dir}" if f"{s}:" in RANDOM_ENSEMBLES
                    else s for s in (a, b)]
        inputs = {}
        for spec in resolved:
            if spec.endswith(".pt") and not Path(spec).is_file() and self.recorded_digest(spec):
                # a checkpoint left out of the tree (an ablation arm's): its stored results still count
                inputs[str(Path(spec).relative_to(self.dir))] = self.recorded_digest(spec)
                continue
            inputs.update({str(p.relative_to(self.dir) if p.is_relative_to(self.dir) else p): ppo.file_digest(p)
                           for p in spec_files(spec)})
        settings = dict(a=a, b=b, inputs=inputs, seed=seed, max_ticks=self.cfg.max_ticks,
                        step_penalty=self.cfg.step_penalty)
        self.evaluations = self.stored_evaluations()  # with what another command on this run may have added
        stored = self.evaluations.get(name)
        if stored is not None and {k: stored.get(k) for k in settings} == settings and stored["games"] >= games:
            return stored
        self.say_reused()
        result = match(*resolved, games=games, seed=seed, max_ticks=self.cfg.max_ticks,
                       step_penalty=self.cfg.step_penalty, device=self.cfg.device,
                       progress=self.cfg.progress, desc=desc or name, precision=self.cfg.precision,
                       ray=self.cfg.ray or None)
        with self.locked():
            self.evaluations = self.stored_evaluations()
            self.evaluations[name] = {**settings, **result, "precision": self.cfg.precision}
            write_json(self.evaluations_path, self.evaluations)
        print(f"  {name}: {describe(result)}")
        return self.evaluations[name]


def remote_build(run: Run, build: Callable[[], dict], shipped: dict) -> tuple[dict, dict[str, bytes]]:
    """A stage's build() in a Ray task, in a scratch folder of the worker holding the files it was
    sent (``run`` and ``build``: the driver's, pickled; the run's folder becomes the scratch one).
    -> (build's facts, {name: bytes} of every file it wrote or changed but its resume state)."""
    with tempfile.TemporaryDirectory(prefix="hasp-stage-") as scratch:
        folder = cluster.unpack(shipped, Path(scratch))
        run.dir, run.manifest_path, run.evaluations_path = folder, folder / "manifest.json", folder / "evaluations.json"
        before = {p: ppo.file_digest(p) for p in folder.rglob("*") if p.is_file()}
        facts = build()
        made = {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
                if p.is_file() and not p.name.endswith(".state.pt") and before.get(p) != ppo.file_digest(p)}
    return facts, made


def describe(result: dict) -> str:
    """A match result in one line; each +- is a 95% interval's half-width."""
    return (f"score {result['score']:.1%} +- {result['score_ci']:.1%} "
            f"(W/D/L {result['wins']}/{result['draws']}/{result['losses']}), "
            f"reward {result['mean_reward']:+.3f} +- {result['reward_ci']:.3f}, {result['mean_ticks']:.0f} ticks "
            f"(+-: 95% intervals)")


# =========================================================================== the stage command line


def stop_on_sigterm() -> None:
    """Make SIGTERM (kill, a job scheduler) end the process the way Ctrl-C does: each command's
    KeyboardInterrupt handler prints its one line, and files already saved stay whole."""
    def interrupt(*_):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, interrupt)


def stage_main(argv: Sequence[str] | None, stages: dict[str, Callable[[Run], None]], description: str,
               help_groups: Sequence[str] = ("run", "game", "training", "hasp", "evaluation", "figures"),
               existing: bool = False, subcommands: dict[str, str] | None = None) -> int:
    """Entry point of csp.py, hasp.py and plots.py.

    ``--help`` lists the flags of ``help_groups`` (those the script reads), for the game given or each game.
    ``--game NAME`` runs that game's stage; without it every game runs in order (rps, then
    generals), each with the flags it knows (a flag that no game knows is an error), after a line
    naming the game and the run (Run.header). User mistakes print one line and return 1; Ctrl-C
    prints one line and returns 130 (every file is written atomically, so what was saved is whole
    and a rerun resumes from it).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    top = argparse.ArgumentParser(add_help=False)
    top.add_argument("--game", choices=list(stages))
    known, rest = top.parse_known_args(argv)
    games = [known.game] if known.game else list(stages)
    parsers = {g: ppo.config_parser(CONFIGS[g], f"{description} ({g})", only_given=True, help_groups=help_groups)
               for g in games}
    for g, parser in parsers.items():
        parser.prog = f"{Path(sys.argv[0]).name} --game {g}"
        parser.usage = "%(prog)s [FLAGS]"  # the flags are listed below, by group
    if any(a in ("-h", "--help") for a in rest):
        script = Path(sys.argv[0]).name
        if not known.game:   # one screen: what the script does and where each game's flags are
            print(f"usage: {script} [--game {{{','.join(stages)}}}] [FLAGS]\n\n{description}\nWithout --game, "
                  f"every game runs in turn ({', '.join(stages)}), each with the flags it knows.\n")
            for name, what in (subcommands or {}).items():
                print(f"  {script} {name:<14} {what}")
            print("\nEach game's flags: " + ", ".join(f"{script} --game {g} --help" for g in stages))
            return 0
        print(description + "\n")
        parsers[known.game].print_help()
        return 0
    parsed = {g: parsers[g].parse_known_args(rest) for g in games}
    unknown = set.intersection(*(set(a for a in extra if a.startswith("-")) for _, extra in parsed.values()))
    stray = [a for a in rest if not a.startswith("-") and all(a in extra for _, extra in parsed.values())]
    if unknown or stray or (known.game and parsed[known.game][1]):
        bad = sorted(unknown) or stray or parsed[known.game][1]
        parsers[games[0]].error(f"unrecognized arguments: {' '.join(bad)}")

    def body() -> None:
        for g in games:
            run = Run.open(CONFIGS[g], g, vars(parsed[g][0]), existing)
            print(run.header())
            stages[g](run)
    return guarded(body, "every file saved so far is complete; rerun the same command to resume")


USER_ERRORS = (FileNotFoundError, ppo.CheckpointError, ValueError, cluster.RayError)  # a user's mistake: one line


def guarded(body: Callable[[], None], after_interrupt: str) -> int:
    """Run a command's body: 0 when it ends, 1 with one line for a user's mistake (USER_ERRORS), 130
    with ``interrupted: <after_interrupt>`` on Ctrl-C or SIGTERM (every file is written atomically, so
    what was saved is whole)."""
    stop_on_sigterm()
    try:
        body()
    except USER_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"interrupted: {after_interrupt}", file=sys.stderr)
        return 130
    return 0


def benchmark_main(config_cls, argv: Sequence[str] | None, description: str, run: Callable[[object], str]) -> int:
    """Entry point of a resumable benchmark (learner.py, hasp.py bench): its flags, checked, then
    ``run(cfg)`` on --threads threads, whose summary line is printed. A user's mistake prints one
    line and returns 1; Ctrl-C one line and 130 (what was saved is whole: a rerun resumes)."""
    cfg = ppo.parse_config(config_cls, sys.argv[1:] if argv is None else argv, description)

    def body() -> None:
        validate(cfg)
        torch.set_num_threads(cfg.threads)
        generals_env.set_threads(cfg.threads)
        print(run(cfg))
    return guarded(body, "the state saved last is complete; rerun the same command to resume")


def benchmark_sweep(config_cls, argv: Sequence[str] | None, description: str, run: Callable[[object], str],
                    inputs: Callable[[object], list[Path]], seed_flag: str = "--seed") -> int:
    """Entry point of a benchmark's sweep (hasp.py sweep, learner.py sweep): the arms (``--arm
    NAME=FLAGS``, repeated) times the seeds (``--seeds``, given as ``seed_flag``), each in
    ROOT/<NAME>_s<SEED> with the flags after ``--`` shared
    by all; each arm resumes or is skipped once finished, as its own benchmark command would. With
    --ray every arm and seed is a Ray task (benchmark_task: ``inputs(cfg)`` and the arm's folder
    sent by content, its folder sent back and written here as each ends), side by side."""
    argv = list(sys.argv[1:] if argv is None else argv)
    shared = argv[argv.index("--") + 1:] if "--" in argv else []
    parser = argparse.ArgumentParser(prog=f"{Path(sys.argv[0]).name} sweep", description=description + " Flags "
                                     "after -- go to every arm (the benchmark's own flags: bench --help).")
    parser.add_argument("--root", required=True, help="folder of the arms' folders, <NAME>_s<SEED> each")
    parser.add_argument("--arm", action="append", required=True, metavar="NAME=FLAGS",
                        help="an arm: its name and its flags in one argument, e.g. 'k4=--hasp-interval 4'")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default: 0,1,2)")
    parser.add_argument("--ray", nargs="?", const=cluster.default_address(), metavar="ADDRESS",
                        help="run the arms as Ray tasks side by side: alone, on a Ray of this machine's cores (or "
                             "the cluster in RAY_ADDRESS); with ADDRESS, on the cluster there")
    args = parser.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    jobs = []
    for arm in args.arm:
        name, _, flags = arm.partition("=")
        if not name or "/" in name:
            parser.error(f"--arm {arm!r}: give NAME=FLAGS, the name a folder name")
        jobs += [ppo.parse_config(config_cls, [*shared, *flags.split(), "--run-dir",
                                               str(Path(args.root) / f"{name}_s{seed}"), seed_flag, str(seed)],
                                  description) for seed in seeds]

    def body() -> None:
        for cfg in jobs:
            validate(cfg)
        if args.ray is None:
            for cfg in jobs:
                torch.set_num_threads(cfg.threads)
                generals_env.set_threads(cfg.threads)
                print(run(cfg), flush=True)
            return
        cluster.connect(args.ray)
        for cfg in jobs:
            for path in [*inputs(cfg), Path(cfg.run_dir)]:
                if path.is_absolute() or ".." in path.parts:
                    raise ValueError(f"--ray: {path} must lie under the current folder (a task rebuilds it there)")

        def one(cfg) -> str:
            folder = Path(cfg.run_dir)
            sent = {str(p): p for p in [*inputs(cfg), *(f for f in folder.rglob("*") if f.is_file())]
                    if not p.name.startswith(".")}
            summary, files = cluster.call(benchmark_task, (run, cfg, cluster.ship(sent)), threads=cfg.threads,
                                          gpus=cluster.gpus_for(cfg.device))
            for name, content in files.items():
                ppo.atomic_write(name, lambda f: f.write(content))
            for stale in set(str(f) for f in folder.rglob("*") if f.is_file()) - set(files):
                Path(stale).unlink()   # what the arm removed when it ended (its resume state)
            print(summary, flush=True)
            return summary
        with ThreadPoolExecutor(len(jobs)) as pool:
            for future in [pool.submit(one, cfg) for cfg in jobs]:
                future.result()
    return guarded(body, "every arm's folder holds what it had saved; rerun the same command to resume")


def benchmark_task(run: Callable[[object], str], cfg, shipped: dict) -> tuple[str, dict[str, bytes]]:
    """One arm of a sweep in a Ray task: its files written in a scratch folder at their paths
    relative to the sweep's folder, run(cfg) there. -> (its summary, {path: bytes} of its folder)."""
    with tempfile.TemporaryDirectory(prefix="hasp-arm-") as scratch:
        cluster.unpack(shipped, Path(scratch))
        home = os.getcwd()
        os.chdir(scratch)   # a worker runs one task at a time: the arm's relative paths resolve here
        try:
            summary = run(cfg)
            folder = Path(cfg.run_dir)
            files = {str(f): f.read_bytes() for f in folder.rglob("*") if f.is_file() and not f.name.startswith(".")}
        finally:
            os.chdir(home)
    return summary, files


# =========================================================================== agents from a spec

SCRIPTED = ("flobot", "random", "idle")
AGENT_SPECS = ("flobot, random, idle, a generals checkpoint (a ConvPolicy or a HASP checkpoint), greedy:PATH (a "
               "ConvPolicy's most likely action), random-ens:RUN_DIR (a random sub-policy of the run every tick) "
               "or random-ens-game:RUN_DIR (one per game)")
RANDOM_ENSEMBLES = {"random-ens:": 1, "random-ens-game:": 0}  # spec prefix -> ticks a pick lasts (0: the game)
AgentFactory = Callable[[int, np.ndarray], ppo.Agent]  # (n_envs, seats) -> Agent


def random_ensemble_files(spec: str) -> list[Path]:
    run_dir = Path(spec.split(":", 1)[1])
    manifest = run_dir / "manifest.json"
    if not manifest.is_file():
        raise FileNotFoundError(f"agent {spec!r}: {manifest} does not exist")
    subs = read_json(manifest, "run manifest").get("members", {}).get("sub_policies")
    if not subs:
        raise FileNotFoundError(f"agent {spec!r}: {manifest} lists no sub-policies; run csp.py first")
    return [run_dir / name for name in subs]


def hasp_sub_policy_files(path: Path, metadata: dict) -> list[Path]:
    """The sub-policies of a HASP checkpoint (named relative to its folder), checked by digest."""
    files = [path.parent / name for name in metadata.get("sub_policies", [])]
    if not files:
        raise ppo.CheckpointError(f"checkpoint {path} is a MetaPolicy without its list of sub-policies")
    for f, digest in zip(files, metadata["sub_policy_sha256"]):
        if not f.is_file():
            raise FileNotFoundError(f"HASP checkpoint {path} needs its sub-policy {f}, which does not exist")
        if ppo.file_digest(f) != digest:
            raise ppo.CheckpointError(f"HASP checkpoint {path}: its sub-policy {f} changed after HASP was trained")
    return files


def spec_files(spec: str) -> list[Path]:
    """The checkpoint files an agent spec plays with (for the digests of an evaluation)."""
    spec = spec.removeprefix("greedy:")
    if spec in SCRIPTED:
        return []
    if spec.startswith(tuple(RANDOM_ENSEMBLES)):
        return random_ensemble_files(spec)
    net, metadata = ppo.load_checkpoint(check_spec(spec))
    return [Path(spec)] + (hasp_sub_policy_files(Path(spec), metadata) if type(net).__name__ in ppo.HIGH_LEVEL
                           else [])


def check_spec(spec: str) -> Path:
    path = Path(spec)
    if path.suffix != ".pt":
        raise ValueError(f"unknown agent {spec!r}: choose {', '.join(SCRIPTED)}, random-ens[-game]:RUN_DIR, "
                         f"a checkpoint path (.pt) or greedy:PATH (a ConvPolicy playing its most likely action)")
    return path


def agent_factory(spec: str, device: str = "cpu", seed: int = 0, precision: str = "fp32") -> AgentFactory:
    """(n_envs, seats) -> Agent for an agent spec (see the module docstring); ``seed`` seeds the
    random mover and Random-Ens, ``precision`` the networks' passes. Checkpoints are loaded once, here.
    ``.channels`` of the factory: the planes its networks read (0 for a scripted agent)."""
    greedy = spec.startswith("greedy:")
    spec = spec.removeprefix("greedy:")
    scripted = {"flobot": lambda n, seats: flobot.FloBotAgent(n, seats),
                "idle": lambda n, seats: flobot.IdleAgent(n, seats),
                "random": lambda n, seats: flobot.RandomAgent(n, seats, seed=seed)}
    if spec in scripted:
        make, nets = scripted[spec], []
    elif spec.startswith(tuple(RANDOM_ENSEMBLES)):
        bank = ppo.SubPolicyBank([ppo.load_checkpoint(f, "ConvPolicy")[0] for f in random_ensemble_files(spec)],
                                 device, precision)
        interval = RANDOM_ENSEMBLES[spec.split(":", 1)[0] + ":"]
        make, nets = (lambda n, seats: ppo.HASPAgent(None, bank, n, seats, device, seed=seed,
                                                     interval=interval)), bank.nets
    else:
        path = check_spec(spec)
        net, metadata = ppo.load_checkpoint(path, device=device)
        if type(net).__name__ in ppo.HIGH_LEVEL:
            subs = hasp_sub_policy_files(path, metadata)
            bank = ppo.SubPolicyBank([ppo.load_checkpoint(f, "ConvPolicy")[0] for f in subs], device, precision)
            interval = metadata.get("interval", 1)  # HASP checkpoints made before the interval picked every tick
            make = lambda n, seats: ppo.HASPAgent(net, bank, n, seats, device, seed=seed, interval=interval)  # noqa: E731
            nets = [*bank.nets] + ([net] if "in_channels" in net.kwargs else [])
        elif type(net).__name__ == "ConvPolicy":
            make, nets = (lambda n, seats: ppo.PolicyAgent(net, n, seats, device, greedy, precision)), [net]
        else:
            raise ppo.CheckpointError(f"checkpoint {path} holds a {type(net).__name__}, not a generals agent")
    make.channels = max((n.kwargs["in_channels"] for n in nets), default=0)  # the planes its networks read
    return make


# =========================================================================== the game loop

StepHook = Callable[[generals_env.GeneralsEnv, np.ndarray, dict, np.ndarray, np.ndarray], None]


def play(env: generals_env.GeneralsEnv, agents: Sequence[ppo.Agent], step_penalty: float = 0.005,
         on_step: StepHook | None = None, on_ended: Callable[[int], None] | None = None,
         recorder: ReplayRecorder | None = None) -> dict:
    """Play every game of ``env`` (built with autoreset=False) to its end: the one game loop of
    every evaluation, demonstration and figure.

    ``agents`` together cover every seat. ``on_step(env, obs, info, actions, active)`` sees each
    tick before its actions (n_envs, n_players) are executed; ``on_ended(k)`` hears that k more games
    ended (a progress bar); ``recorder`` keeps every game as a replay. Returns per game: winner (n,)
    (-1: a draw at the tick cap), ticks (n,), terminated (n,) bool (ended by a capture) and
    reward (n, n_players), the paper's reward summed over the game. Ctrl-C raises GamesInterrupted,
    which holds the games that had ended.
    """
    n = env.n_envs
    reward_sum = np.zeros((n, env.n_players))
    winner, ticks, terminated_at = np.full(n, -1), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
    final = np.zeros(n, dtype=bool)  # the games whose whole result (and replay) is stored: what an interrupt keeps
    obs, info = env.reset()
    try:
        while info["active"].any():
            active = info["active"]
            actions = np.full((n, env.n_players), env.pass_action, dtype=np.int64)
            for agent in agents:
                agent.place(agent.act(env, obs, info["action_mask"], active), actions)
            if on_step is not None:
                on_step(env, obs, info, actions, active)
            if recorder is not None:
                recorder.before(env)
            obs, reward, terminated, truncated, info = env.step(actions)
            if recorder is not None:
                recorder.after(env, actions, info, active)
            reward_sum += np.where(active[:, None], np.where(terminated[:, None], reward, -step_penalty), 0.0)
            ended = (terminated | truncated) & active
            winner[ended], ticks[ended], terminated_at[ended] = info["winner"][ended], info["episode_ticks"][ended], \
                terminated[ended]
            final |= ended
            for agent in agents:
                agent.games_ended(ended)
            if on_ended is not None and ended.any():
                on_ended(int(ended.sum()))
    except KeyboardInterrupt:
        raise GamesInterrupted(dict(winner=winner, ticks=ticks, terminated=terminated_at, reward=reward_sum,
                                    ended=final)) from None
    return dict(winner=winner, ticks=ticks, terminated=terminated_at, reward=reward_sum)


class GamesInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM, see stop_on_sigterm) while ``play`` ran: ``games`` is play's result so far,
    with ``ended`` (n,) bool marking the games whose result is final."""

    def __init__(self, games: dict):
        super().__init__()
        self.games = games


def maps(n: int, seed: int, first: int, max_ticks: int, preset: str | None = None,
         memory: bool = False) -> generals_env.GeneralsEnv:
    """Games first..first+n-1 of the evaluation maps of ``seed`` (12x12 as in the paper, or a
    ``generals_env`` preset such as ``1v1``): every pair evaluated with the same seed meets the
    same maps. ``memory``: observations with the memory planes too (the maps are the same)."""
    extra = {} if preset is None else dict(preset=preset)
    return generals_env.GeneralsEnv(n, max_ticks=max_ticks, seed=seed * 100003 + first, autoreset=False,
                                    memory=memory, **extra)


def needs_memory(*channels: int) -> bool:
    """Whether a network reading this many planes needs the memory planes beside the classic ones."""
    return max(channels, default=0) > generals_env.N_CHANNELS


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval for k successes out of n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, float(c - h)), min(1.0, float(c + h)))


def half_width(x: np.ndarray) -> float:
    """95% normal half-width of the mean of x."""
    return float(1.96 * x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


MATCH_SHARD = 100  # games per shard of a match: each plays from seeds of its own, wherever it runs


def match(a: str, b: str, games: int, seed: int, max_ticks: int = 400, step_penalty: float = 0.005,
          device: str = "cpu", batch: int = MATCH_SHARD, progress: bool = False, desc: str | None = None,
          gif: str | Path | None = None, preset: str | None = None, precision: str = "fp32",
          replays: str | Path | None = None, ray: str | None = None) -> dict:
    """The paper's evaluation: ``games`` games of agent spec A against B on the maps of ``seed``,
    A in seat 0 in even-numbered games (``preset``: real map sizes, e.g. ``1v1``). Returns A's
    side: games, wins, draws, losses, score = (wins + draws/2)/games with a 95% half-width, win
    rate with its 95% Wilson interval, mean reward (the paper's) with a 95% half-width, mean game
    length, and for a HASP A the share of ticks on which it picked each sub-policy. ``gif``: game
    0 as an animated GIF, captioned. ``replays``: a folder that gets every game as a server replay,
    ``<seed>_<game>.gioreplay``, with the agents' names as usernames. The games are played in
    shards of ``batch`` (play_shard); ``ray``: as Ray tasks side by side (cluster.py: ``local`` or
    a cluster's address), with the same result. Ctrl-C raises MatchInterrupted, with the result
    over the games that had ended (their replays saved)."""
    if games < 1:
        raise ValueError(f"--games must be at least 1, got {games}")
    generals_env.make_map_spec(preset, None, None, np.random.default_rng(0))  # an unknown preset fails here
    if gif is not None and not Path(gif).resolve().parent.is_dir():
        raise ValueError(f"--gif {gif}: folder {Path(gif).resolve().parent} does not exist")
    if gif is not None and ray is not None:
        raise ValueError("--gif draws game 0 in this process: leave out --ray or --gif")
    if replays is not None:  # a folder it cannot write fails here, before the first game
        try:
            Path(replays).mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ValueError(f"--replays {replays}: cannot make that folder ({error.strerror or error})") from None
        if not os.access(replays, os.W_OK):
            raise ValueError(f"--replays {replays}: that folder is not writable")
    make_a, make_b = agent_factory(a, device, seed, precision), agent_factory(b, device, seed, precision)
    shards = [(first, min(batch, games - first)) for first in range(0, games, batch)]
    game = dict(seed=seed, max_ticks=max_ticks, step_penalty=step_penalty, preset=preset,
                record=replays is not None)
    tally = MatchTally(games, replays, seed, [agent_name(a), agent_name(b)])
    bar = tqdm(total=games, desc=desc, disable=not progress, leave=False, unit="game")
    try:
        if ray is None:
            for first, n in shards:
                frames = (lambda env, agent_a: GifRecorder(env, a, b, agent_a)) if gif is not None and first == 0 \
                    else None
                shard = play_shard(make_a, make_b, first, n, **game, on_ended=bar.update, gif=frames, tally=tally)
                if shard["frames"] is not None:
                    shard["frames"].save(gif, shard["out"])
        else:
            cluster.connect(ray)
            agents = [(prefix, name, cluster.ship(files)) for prefix, name, files in map(spec_shipment, (a, b))]
            for (first, n), shard in zip(shards, cluster.ordered(play_remote_shard, [
                    (agents, device, precision, first, n, game) for first, n in shards],
                    gpus=cluster.gpus_for(device))):
                tally.add_shard(shard)
                bar.update(n)
    except KeyboardInterrupt:
        raise MatchInterrupted(tally.result(), games) from None
    finally:
        bar.close()
    return tally.result()


def play_shard(make_a: AgentFactory, make_b: AgentFactory, first: int, n: int, seed: int, max_ticks: int,
               step_penalty: float, preset: str | None, record: bool, on_ended: Callable[[int], None] | None = None,
               gif: Callable | None = None, tally: "MatchTally | None" = None) -> dict:
    """Games first..first+n-1 of a match of seed ``seed`` (see match): their maps (``maps``), A's
    seats, and torch's sampling seeded from the seed and ``first``, so a shard plays the same games
    in any process. Returns play's ``out``, ``seat_a``, the ``recorder`` (its replays, if
    ``record``), a HASP A's ``choices`` and ``frames`` (``gif(env, agent_a)``'s recorder, if given).
    ``tally``: the shard is added to it, and after Ctrl-C so are its games that had ended."""
    torch.manual_seed(seed * 100003 + first)
    env = maps(n, seed, first, max_ticks, preset, memory=needs_memory(make_a.channels, make_b.channels))
    seat_a = (first + np.arange(n)) % 2
    agent_a, agent_b = make_a(n, seat_a[:, None]), make_b(n, (1 - seat_a)[:, None])
    frames = gif(env, agent_a) if gif is not None else None
    recorder = ReplayRecorder() if record else None
    shard = dict(first=first, seat_a=seat_a, recorder=recorder, frames=frames, choices=None)
    try:
        shard["out"] = play(env, [agent_a, agent_b], step_penalty, on_step=frames, on_ended=on_ended,
                            recorder=recorder)
    except GamesInterrupted as stop:  # the shard's games that had ended count, and keep their replays
        if tally is not None:
            tally.add_shard({**shard, "out": stop.games}, ended=stop.games["ended"])
        raise
    if isinstance(agent_a, ppo.HASPAgent):
        shard["choices"] = agent_a.choices
    if tally is not None:
        tally.add_shard(shard)
    return shard


def spec_shipment(spec: str) -> tuple[str, str, dict[str, Path]]:
    """An agent spec as a Ray worker rebuilds it: (prefix, name, {file name: path}), the files being
    those the spec reads (spec_files) named relative to one folder; on the worker, the spec is
    ``prefix + str(folder / name)`` once the files are written in a folder there (cluster.unpack)."""
    bare = spec.removeprefix("greedy:")
    prefix = spec[:len(spec) - len(bare)]
    if bare in SCRIPTED:
        return spec, "", {}
    if bare.startswith(tuple(RANDOM_ENSEMBLES)):
        kind, folder = bare.split(":", 1)
        return f"{prefix}{kind}:", "", {"manifest.json": Path(folder) / "manifest.json",
                                         **{str(p.relative_to(folder)): p for p in random_ensemble_files(bare)}}
    path = Path(bare)
    return prefix, path.name, {str(f.relative_to(path.parent)): f for f in spec_files(bare)}


def play_remote_shard(agents: list[tuple[str, str, dict]], device: str, precision: str, first: int, n: int,
                      game: dict) -> dict:
    """play_shard in a Ray worker, A and B (spec_shipment's prefix, name and shipped files) built
    there from the files they were sent: plain data back."""
    specs = [prefix + str(cluster.unpack(files) / name) if files else prefix for prefix, name, files in agents]
    make_a, make_b = (agent_factory(spec, device, game["seed"], precision) for spec in specs)
    return {k: v for k, v in play_shard(make_a, make_b, first, n, **game).items() if k != "frames"}


class MatchTally:
    """A's side of each game of a match whose result is final, kept as the batches come in (with
    the games' replays, when a folder is given): what match reports, whole or after Ctrl-C."""

    def __init__(self, games: int, replays: str | Path | None, seed: int, names: list):
        self.scores, self.rewards, self.lengths = np.zeros(games), np.zeros(games), np.zeros(games, dtype=np.int64)
        self.final = np.zeros(games, dtype=bool)
        self.replays, self.seed, self.names = replays, seed, names
        self.choices = None  # a HASP A's picks per sub-policy, over its finished batches

    def add_shard(self, shard: dict, ended: np.ndarray | None = None) -> None:
        """The games of a shard (play_shard's result) marked in ``ended`` (default: all of them)."""
        first, seat_a, out, recorder = shard["first"], shard["seat_a"], shard["out"], shard["recorder"]
        ended = np.ones(len(seat_a), dtype=bool) if ended is None else ended
        if recorder is not None:
            save_replays(recorder, self.replays, self.seed, first, self.names, seat_a, ended)
        e = np.flatnonzero(ended)
        winner, seat = out["winner"][e], seat_a[e]
        self.rewards[first + e], self.lengths[first + e] = out["reward"][e, seat], out["ticks"][e]
        self.scores[first + e] = np.where(winner == seat, 1.0, np.where(winner < 0, 0.5, 0.0))
        self.final[first + e] = True
        if shard["choices"] is not None and ended.all():
            self.choices = shard["choices"] if self.choices is None else self.choices + shard["choices"]

    def result(self) -> dict | None:
        """A's side over the final games (see match); None before any has ended."""
        games = int(self.final.sum())
        if games == 0:
            return None
        scores, rewards, lengths = self.scores[self.final], self.rewards[self.final], self.lengths[self.final]
        wins, draws = int((scores == 1).sum()), int((scores == 0.5).sum())
        result = dict(games=games, wins=wins, draws=draws, losses=games - wins - draws, score=float(scores.mean()),
                      score_ci=half_width(scores), win_rate=wins / games, win_ci=list(wilson(wins, games)),
                      mean_reward=float(rewards.mean()), reward_ci=half_width(rewards),
                      mean_ticks=float(lengths.mean()))
        if self.choices is not None:
            result["choices"] = (self.choices / self.choices.sum()).tolist()
        return result


class MatchInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during match: ``result`` is A's side over the games that had ended (None if
    none had) out of the ``games`` asked for; those games' replays are saved."""

    def __init__(self, result: dict | None, games: int):
        super().__init__()
        self.result, self.games = result, games


def agent_name(spec: str) -> str:
    """An agent spec as a player's name: a checkpoint's file stem, else the spec itself."""
    return Path(spec).stem if spec.endswith(".pt") else spec


def save_replays(recorder: ReplayRecorder, folder, seed: int, first: int, names: list,
                 seat_a: np.ndarray, ended: np.ndarray) -> None:
    """The games of a match batch marked in ``ended`` as ``<seed>_<game>.gioreplay`` (A in seat 0 in even games)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    for e in np.flatnonzero(ended):
        replay_id = f"{seed}_{first + e:04d}"
        usernames = names if seat_a[e] == 0 else names[::-1]
        text = json.dumps(recorder.replay(e, usernames, replay_id)).encode()
        ppo.atomic_write(Path(folder) / f"{replay_id}.gioreplay", lambda f: f.write(text))


COLOUR_NAMES = ("red", "blue")  # generals_env.render_rgb's colours of seats 0 and 1


class GifRecorder:
    """Frames of game 0 for match --gif (A plays seat 0 there): the board every ``every`` ticks,
    captioned with which colour is which agent and, for HASP, the sub-policy acting; the last
    frame, held for a second, says who won."""

    def __init__(self, env, a: str, b: str, agent_a: ppo.Agent, every: int = 2):
        self.env, self.agent_a, self.every, self.frames = env, agent_a, every, []
        self.names = [agent_name(a), agent_name(b)]

    def caption(self) -> str:
        acting = ""
        if isinstance(self.agent_a, ppo.HASPAgent) and self.agent_a.last_choice[0] >= 0:
            acting = f" playing csp_{self.agent_a.last_choice[0]}"
        return f"{COLOUR_NAMES[0]}: {self.names[0]}{acting}\n{COLOUR_NAMES[1]}: {self.names[1]}"

    def frame(self, note: str = "playing") -> np.ndarray:
        env = self.env  # without autoreset an ended game keeps its last board
        board = dict(kind=env.kind[0], owner=env.owner[0], army=env.army[0], tick=int(env.tick[0]))
        return generals_env.render_rgb(board, caption=f"{self.caption()}\n{note}")  # same height every frame

    def __call__(self, env, obs, info, actions, active) -> None:
        if active[0] and env.tick[0] % self.every == 0:
            self.frames.append(self.frame())

    def save(self, path, out: dict) -> None:
        winner = int(out["winner"][0])
        note = "a draw at the tick cap" if winner < 0 else f"{self.names[winner]} ({COLOUR_NAMES[winner]}) won"
        generals_env.save_gif(self.frames + [self.frame(note)] * 12, str(path), fps=12)


IMITATION_OPPONENTS = ("flobot", "random")


def imitation(checkpoint: str, games: int, seed: int, max_ticks: int = 400, device: str = "cpu",
              batch: int = 100, progress: bool = False, precision: str = "fp32", against: str = "flobot") -> dict:
    """How well a checkpoint imitates FloBot: ``games`` games on the maps of ``seed``, FloBot
    against FloBot (both seats scored) or ``against="random"``, FloBot against the random mover
    (FloBot's seat scored, seats alternated); on every tick of every running game, whether the
    checkpoint's most likely legal action equals the action FloBot executed (a pass included).
    Returns accuracy, samples, and the accuracy on the ticks where FloBot moved
    (``move_accuracy``, ``moves``)."""
    if games < 1:
        raise ValueError(f"--games must be at least 1, got {games}")
    if against not in IMITATION_OPPONENTS:
        raise ValueError(f"--against must be one of {', '.join(IMITATION_OPPONENTS)}, got {against!r}")
    if Path(checkpoint).suffix != ".pt":
        raise ValueError(f"imitation scores a ConvPolicy checkpoint (.pt) against FloBot's actions, got {checkpoint!r}")
    net, _ = ppo.load_checkpoint(checkpoint, expected_class="ConvPolicy", device=device)
    net.eval()
    memory = needs_memory(net.kwargs["in_channels"])
    counts = dict(samples=0, correct=0, moves=0, correct_moves=0)

    @torch.no_grad()
    def score(env, obs, info, actions, active):
        games_now = np.flatnonzero(active)
        scored = flobot_seats[games_now]  # (g, seats scored)
        o = torch.as_tensor(obs[games_now[:, None], scored].reshape(-1, *obs.shape[2:]), device=device)
        m = torch.as_tensor(info["action_mask"][games_now[:, None], scored].reshape(len(o), -1), device=device)
        rows = torch.as_tensor((games_now[:, None] * 2 + scored).reshape(-1), device=device)  # a recurrent net's
        with ppo.autocast(precision, device):
            logits, _, after = ppo.policy_step(net, o, None if net_memory is None else net_memory[rows])
        if after is not None:
            net_memory[rows] = after.float()
        predicted = ppo.masked_log_probs(logits, m).argmax(-1).cpu().numpy()
        executed = actions[games_now[:, None], scored].reshape(-1)
        moved = executed != env.pass_action
        counts["samples"] += len(executed)
        counts["correct"] += int((predicted == executed).sum())
        counts["moves"] += int(moved.sum())
        counts["correct_moves"] += int((predicted == executed)[moved].sum())

    for first in tqdm(range(0, games, batch), desc="imitation", disable=not progress, leave=False):
        n = min(batch, games - first)
        if against == "flobot":
            flobot_seats = np.tile([0, 1], (n, 1))
            players = [flobot.FloBotAgent(n, (0, 1))]
        else:
            flobot_seats = ((first + np.arange(n)) % 2)[:, None]
            players = [flobot.FloBotAgent(n, flobot_seats), flobot.RandomAgent(n, 1 - flobot_seats, seed=seed + first)]
        # memory of each (game, seat) it follows; the games of a batch do not restart
        net_memory = torch.zeros(n * 2, ppo.memory_size(net), device=device) if ppo.memory_size(net) else None
        play(maps(n, seed, first, max_ticks, memory=memory), players, on_step=score)
    return dict(accuracy=counts["correct"] / counts["samples"], samples=counts["samples"],
                move_accuracy=counts["correct_moves"] / max(counts["moves"], 1), moves=counts["moves"])


def land_shares(spec: str, games: int, seed: int, max_ticks: int = 400, device: str = "cpu",
                batch: int = 500, precision: str = "fp32") -> dict:
    """Where an agent expands: the share of its land in each half of the board (left, right, top,
    bottom) over every tick of games it plays against itself (both seats); style_stats' land."""
    return style_stats(spec, games, seed, max_ticks, device, batch, precision)["land"]


def style_stats(spec: str, games: int, seed: int, max_ticks: int = 400, device: str = "cpu",
                batch: int = 500, precision: str = "fp32") -> dict:
    """How an agent plays, over games against itself (both seats; the maps of ``seed``):
    land: the share of its land in each half of the board (left, right, top, bottom) over every tick;
    cities: the cities a seat holds (its general excluded), mean over seats and ticks;
    first_contact: the first tick on which the two players' lands touch (4-adjacent), mean over the
    games where they did, and contact_share, the share of games where they did."""
    make = agent_factory(spec, device, seed, precision)
    totals, counts = dict.fromkeys(("left", "right", "top", "bottom"), 0.0), dict(land=0, cities=0, seat_ticks=0)
    contacts = []  # per batch: (n,) the tick of first contact, -1 while none
    torch.manual_seed(seed)

    def count(env, obs, info, actions, active):
        top = rewards.region_mask("top", env.height, env.width)
        halves = dict(left=rewards.region_mask("left", env.height, env.width),
                      right=rewards.region_mask("right", env.height, env.width), top=top, bottom=~top)
        owner = env.owner[active]
        owned = owner >= 0  # both seats are the agent: all owned land is its land
        counts["land"] += owned.sum()
        for name, mask in halves.items():
            totals[name] += (owned & mask).sum()
        counts["cities"] += (owned & (env.kind[active] == generals_env.CITY)).sum()
        counts["seat_ticks"] += env.n_players * int(active.sum())
        touching = (rewards.near(env.owner == 0) & (env.owner == 1)).any(axis=(1, 2))
        first = contacts[-1]
        first[active & touching & (first < 0)] = env.tick[active & touching & (first < 0)]

    for first in range(0, games, batch):
        n = min(batch, games - first)
        contacts.append(np.full(n, -1, dtype=np.int64))
        play(maps(n, seed, first, max_ticks, memory=needs_memory(make.channels)), [make(n, 0), make(n, 1)], on_step=count)
    contact = np.concatenate(contacts)
    met = contact[contact >= 0]
    return dict(land={name: float(total / counts["land"]) for name, total in totals.items()},
                cities=float(counts["cities"] / counts["seat_ticks"]),
                first_contact=float(met.mean()) if len(met) else float("nan"), contact_share=float(len(met) / games))


def probe_states(sub_policies: Sequence[str], n_states: int, seed: int, max_ticks: int = 400) -> np.ndarray:
    """A fixed, seeded set of game states for the t-SNE: games between uniformly random
    sub-policies (Random-Ens in both seats), seat 0's observation at a random tick in 20-149 (or
    the game's last, if it ended before). Returns (n_states, C, H, W) int16."""
    rng = np.random.default_rng(seed)
    take_at = rng.integers(20, 150, size=n_states)
    bank = ppo.SubPolicyBank([ppo.load_checkpoint(f, "ConvPolicy")[0] for f in sub_policies])
    memory = needs_memory(*(net.kwargs["in_channels"] for net in bank.nets))
    env = generals_env.GeneralsEnv(n_states, max_ticks=min(max_ticks, int(take_at.max()) + 1), seed=seed,
                                   autoreset=False, memory=memory)
    probes = np.zeros((n_states, env.n_channels, env.height, env.width), dtype=generals_env.OBS_DTYPE)

    def keep(env, obs, info, actions, active):
        now = active & (env.tick <= take_at)
        probes[now] = obs[now, 0]

    torch.manual_seed(seed)
    play(env, [ppo.HASPAgent(None, bank, n_states, seat, seed=seed + seat) for seat in (0, 1)], on_step=keep)
    return probes


@torch.no_grad()
def tsne_inputs(sub_policies: Sequence[str], probes: np.ndarray, n_points: int) -> np.ndarray:
    """(n_sub_policies, n_points, D) float32: each sub-policy's action distributions on each of
    ``n_points`` groups of probe states, flattened (the points of the t-SNE figure). A recurrent
    sub-policy sees each probe state with a fresh memory, as if the game began there."""
    groups = np.array_split(np.arange(len(probes)), n_points)
    size = min(len(g) for g in groups)  # equal lengths: t-SNE needs one dimension for all points
    points = []
    for f in sub_policies:
        net = ppo.load_checkpoint(f, "ConvPolicy")[0].eval()
        probs = torch.softmax(ppo.policy_step(net, torch.as_tensor(probes))[0], dim=-1).numpy()
        points.append([probs[g[:size]].reshape(-1) for g in groups])
    return np.asarray(points, dtype=np.float32)


# =========================================================================== the protocol's tables


def rps_scores(table: rps_env.PolicyTable) -> dict:
    """Table 2's data for one RPS agent: exact win rate against each scripted test player, exact
    exploitability, and the agent's behaviour table."""
    return {"policy_table": table.to_json(),
            "winrate": {name: rps_env.win_rate(table, rps_env.scripted_table(player))
                        for name, player in rps_env.TEST_OPPONENTS.items()},
            "exploitability": rps_env.exploitability(table)}


def nearest_scripted(table: rps_env.PolicyTable) -> tuple[str, float]:
    """The scripted RPS player whose table is closest (mean total-variation distance over the 10
    observations)."""
    def rows(t):
        return np.vstack([t.turn1, t.turn2.reshape(9, 3)])
    distances = {name: 0.5 * np.abs(rows(table) - rows(rps_env.scripted_table(name))).sum(1).mean()
                 for name in rps_env.SCRIPTED_NAMES if name != "counter"}
    best = min(distances, key=distances.get)
    return best, float(distances[best])


def table4(evaluations: dict[str, dict[str, dict]], methods: dict[str, list[str]]) -> dict:
    """Table 4's data: per method, for each opponent the mean reward over its seeds and their
    standard deviation, the win rate pooled over seeds with its Wilson interval, and the min
    over opponents (mean and spread over seeds of each seed's worst reward).

    evaluations: {agent: {opponent: match result}}; methods: {method: [its agents (seeds)]}."""
    out = {}
    for method, agents in methods.items():
        runs = [evaluations[a] for a in agents]
        opponents = list(runs[0])
        rows = {}
        for o in opponents:
            rewards = np.array([r[o]["mean_reward"] for r in runs])
            wins, games = sum(r[o]["wins"] for r in runs), sum(r[o]["games"] for r in runs)
            rows[o] = dict(reward=float(rewards.mean()), reward_spread=float(rewards.std()), win_rate=wins / games,
                           win_ci=list(wilson(wins, games)), games=games, games_per_agent=runs[0][o]["games"],
                           seeds=len(runs))
        worst = [min(r[o]["mean_reward"] for o in opponents) for r in runs]
        rows["min"] = dict(reward=float(np.mean(worst)), reward_spread=float(np.std(worst)), seeds=len(runs))
        out[method] = rows
    return out


def budget_curve(run: Run, games: int) -> list[dict]:
    """Strength against FloBot as a function of PPO samples: the BC warm start (0 samples), then
    self-play seed 0 after each of its rounds (the run's ``curve`` members), ``games`` games each
    on the maps of seed + 2. Returns one dict per point: policy, samples (cumulative), result."""
    points, samples = [], 0
    for name in run.members("curve", "python csp.py --game generals"):
        samples += run.manifest["stages"][Path(name).stem].get("samples", 0) if name != "bc.pt" else 0
        result = run.evaluate(f"curve {Path(name).stem} vs FloBot", name, "flobot", games, run.cfg.seed + 2)
        points.append(dict(policy=Path(name).stem, samples=samples, **result))
    return points


# =========================================================================== command line


def match_report(a: str, b: str, result: dict | None, asked: int | None = None) -> tuple[dict, str]:
    """match's JSON object and line for A's side. ``asked``: the match was interrupted after
    result["games"] of that many games (result None: before any had ended), and both say so."""
    keys = ("games", "wins", "draws", "losses", "score", "win_rate", "mean_reward")
    out = dict(a=a, b=b, **({k: result[k] for k in keys} if result else {"games": 0}))
    text = f"{a} vs {b}: {describe(result) if result else 'no game had ended'}"
    if asked is not None:
        out.update(interrupted=True, games_asked=asked)
        text = f"interrupted after {out['games']} of {asked} games: {text}"
    return out, text


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The paper's evaluation protocol on generals.io.")
    commands = parser.add_subparsers(dest="command", required=True)
    m = commands.add_parser("match", help="A against B, seats alternated, on seeded maps")
    m.add_argument("a", help=f"agent spec: {AGENT_SPECS}")
    m.add_argument("b", help="agent spec, as for A")
    m.add_argument("--gif", help="save game 0 as an animated GIF here")
    m.add_argument("--preset", help="map preset: 1v1 draws real 1v1 sizes and terrain (default: the paper's 12x12)")
    m.add_argument("--replays", help="save every game here as a .gioreplay file (the server's replay format)")
    m.add_argument("--ray", nargs="?", const=cluster.default_address(), metavar="ADDRESS",
                   help="play the shards of games as Ray tasks: alone, on a Ray of this machine's cores (or the "
                        "cluster in RAY_ADDRESS); with ADDRESS, on the cluster there. The same games and result")
    i = commands.add_parser("imitation", help="how often a checkpoint picks FloBot's action in FloBot's games")
    i.add_argument("checkpoint", help="a ConvPolicy checkpoint (.pt)")
    i.add_argument("--against", default="flobot", choices=IMITATION_OPPONENTS,
                   help="FloBot's opponent in the scored games: FloBot (both seats scored) or the random mover "
                        "(default: flobot)")
    c = commands.add_parser("curve", help="the FloBot budget curve of a run, into its results.json")
    c.add_argument("--run-dir", required=True, help="a generals run directory; its missing points are played and "
                   "stored in its evaluations.json and results.json (named explicitly: it may be a committed run)")
    for sub, games in ((m, 200), (i, 100), (c, 200)):
        sub.add_argument("--games", type=int, default=games, help=f"games (default: {games})")
        sub.add_argument("--json", action="store_true", help="print one JSON object")
        sub.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    for sub in (m, i):
        sub.add_argument("--precision", default="fp32", choices=["auto", *ppo.PRECISIONS],
                         help="the networks' passes: fp32, bf16 autocast, or auto (bf16 where the device has "
                              "native bf16 units) (default: fp32)")
        sub.add_argument("--seed", type=int, default=0, help="seeds the maps and the agents (default: 0)")
        sub.add_argument("--max-ticks", type=int, default=400, help="tick cap; a game still running is a draw "
                                                                    "(default: 400)")
    args = parser.parse_args(argv)
    stop_on_sigterm()
    try:
        ppo.check_device(args.device)
        if args.command != "curve" and args.max_ticks < 1:
            raise ValueError(f"--max-ticks must be at least 1, got {args.max_ticks}")
        precision = ppo.resolve_precision(getattr(args, "precision", "fp32"), args.device)
        if args.command == "match":
            result = match(args.a, args.b, args.games, args.seed, args.max_ticks, device=args.device,
                           progress=not args.json, gif=args.gif, preset=args.preset, precision=precision,
                           replays=args.replays, ray=args.ray)
            out, text = match_report(args.a, args.b, result)
        elif args.command == "imitation":
            result = imitation(args.checkpoint, args.games, args.seed, args.max_ticks, args.device,
                               progress=not args.json, precision=precision, against=args.against)
            out = {k: result[k] for k in ("accuracy", "samples")}
            text = (f"{args.checkpoint}: FloBot's action {result['accuracy']:.1%} of {result['samples']} states, "
                    f"its moves {result['move_accuracy']:.1%} of {result['moves']}")
        else:
            given = {"run_dir": args.run_dir, "device": args.device}
            run = Run.open(GeneralsConfig, "generals", given, existing=True)
            points = budget_curve(run, args.games)
            run.write_results("budget_curve", points)
            keys = ("policy", "samples", "games", "wins", "draws", "losses", "score")
            out = [{k: p[k] for k in keys} for p in points]
            text = "\n".join(f"{p['policy']:>20} ({p['samples']:>9,} samples): {describe(p)}" for p in points)
    except (FileNotFoundError, ppo.CheckpointError, ValueError, cluster.RayError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as stop:
        if isinstance(stop, MatchInterrupted) and args.command == "match":  # the games that had ended, labelled
            out, text = match_report(args.a, args.b, stop.result, stop.games)
            print(json.dumps(out) if args.json else text)
        else:
            print("interrupted", file=sys.stderr)
        return 130
    print(json.dumps(out) if args.json else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
